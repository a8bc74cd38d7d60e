"""Model selection for ``model="auto"``: fit each candidate model and keep the lowest BIC.

``BIC = n log(RSS / n) + k log(n)`` with ``n`` the weighted residual entries and ``k`` the free
parameter entries: an extra parameter pays for itself only if it lowers the RSS by a factor of
more than ``n^(1/n)`` (about ``1 + log(n) / n``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence

import numpy as np

import diffenv

from .options import FitOptions
from .params import as_value, material_shapes
from .problem import Problem
from .report import FitResult
from .single import fit_one

__all__ = ["AUTO_MODELS", "bic", "candidate_options", "select_model"]

AUTO_MODELS = ("glass", "fresnel", "dispersion")


def bic(cost: float, num_residuals: int, num_params: int) -> float:
    """The Bayesian information criterion of a least-squares fit with ``cost = 0.5 * RSS``.

    The RSS is floored at a float64 round-off level (``1e-16`` per entry) so that noise-free data
    does not give ``-inf``.
    """
    n = num_residuals
    rss = max(2 * cost, n * 1e-16)
    return n * math.log(rss / n) + num_params * math.log(n)


def candidate_options(options: FitOptions, model: str) -> FitOptions:
    """The options of ``model=auto``'s candidate ``model`` (see :func:`select_model`).

    Raises :class:`InputError` (field ``init.eta``) for a start eta that is not one or three numbers.
    """
    names = diffenv.MODELS[model].names
    mi = {k: v for k, v in (options.init or {}).items() if k in names}
    if model != "dispersion" and "eta" in mi:
        mi["eta"] = float(np.mean(as_value("eta", mi["eta"], material_shapes("eta"), "init")))
    mf = {k: v for k, v in (options.fixed or {}).items() if k in names}
    return options.replace(model=model, init=mi, free=None, fixed=mf, ordered=options.ordered and model == "dispersion")


def select_model(scenes: Sequence[diffenv.Scene], targets, masks, options: FitOptions, t0: float) -> FitResult:
    """Fit every model of :data:`AUTO_MODELS` and return the one with the lowest BIC.

    Each candidate takes the parts of ``options.init`` and ``options.fixed`` its model uses (a
    scalar-eta model starts from the mean of an RGB ``eta``), frees everything else, and is
    ordered only for dispersion. The result carries ``selection`` (``chosen``, ``reason`` and
    every candidate's cost, rmse, parameter count and BIC), a last ``strategy`` line, and
    ``seconds`` of the whole selection from ``t0``.
    """
    results, table = {}, {}
    for m in AUTO_MODELS:
        candidate = candidate_options(options, m)
        problem = Problem.build(scenes, targets, masks, model=m)
        res = fit_one(problem, candidate, t0)
        k = len(res.labels)
        results[m] = res
        table[m] = {"cost": res.cost, "rmse": res.rmse, "num_params": k, "bic": bic(res.cost, res.num_residuals, k)}
    best = min(table, key=lambda m: table[m]["bic"])
    order = sorted(table, key=lambda m: table[m]["bic"])
    reason = f"{best} has the lowest BIC ({table[best]['bic']:.1f}); " + ", ".join(
        f"{m}: {table[m]['bic']:.1f} (rmse {table[m]['rmse']:.3g}, {table[m]['num_params']} parameters)" for m in order if m != best
    )
    out = dataclasses.replace(
        results[best], selection={"chosen": best, "reason": reason, "candidates": table}, seconds=time.perf_counter() - t0
    )
    out.strategy.append("model selection: " + reason)
    return out
