"""Model selection for ``model="auto"``: fit each candidate model and keep the lowest BIC.

``BIC = n log(RSS / n) + k log(n)`` with ``n`` the weighted residual entries and ``k`` the free
parameter entries: an extra parameter pays for itself only if it lowers the RSS by a factor of
more than ``n^(1/n)`` (about ``1 + log(n) / n``).

The candidates (:func:`auto_candidates`): glass, fresnel and dispersion as the scenes are set up
(their ``interfaces``), and where every view's object is closed (sphere, torus, watertight mesh)
also the two physical light paths through it: dispersion with ``interfaces=2`` (unless the
scenes already have it) and the ``dielectric`` with ``interfaces=2`` (the exact Fresnel
reflectance at every interface) with one eta and with one eta per channel (dispersive glass).
A real glass object is fitted much better by a
two-interface model than by the lecture's single refraction, and the BIC says by how much.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence

import numpy as np

import diffenv

from .options import FitOptions
from .params import DEFAULT_INIT, as_value, material_shapes
from .problem import Problem
from .report import FitResult
from .single import fit_one

__all__ = ["AUTO_MODELS", "Candidate", "auto_candidates", "bic", "candidate_options", "select_model"]

AUTO_MODELS = ("glass", "fresnel", "dispersion")


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One model ``model="auto"`` fits: its ``label`` (the key of the BIC table), the shading
    ``model``, and ``interfaces`` (``None``: the scenes' own; ``2``: every scene traced through)."""

    label: str
    model: str
    interfaces: int | None = None
    rgb: bool = False  # eta per channel (the dielectric; dispersion always has it)

    def scenes(self, scenes: Sequence[diffenv.Scene]) -> list[diffenv.Scene]:
        """``scenes`` with this candidate's interfaces (the model is set by :meth:`Problem.build`)."""
        if self.interfaces is None:
            return list(scenes)
        return [dataclasses.replace(s, interfaces=self.interfaces) for s in scenes]


def auto_candidates(scenes: Sequence[diffenv.Scene]) -> list[Candidate]:
    """The candidates of ``model="auto"`` for ``scenes`` (module docstring): :data:`AUTO_MODELS`,
    plus ``"dispersion, 2 interfaces"`` (when some scene has one interface) and
    ``"dielectric, 2 interfaces"`` and ``"dielectric (RGB), 2 interfaces"`` when every scene's
    geometry is closed."""
    out = [Candidate(m, m) for m in AUTO_MODELS]
    if scenes and all(getattr(s.geometry, "closed", False) for s in scenes):
        if any(s.interfaces != 2 for s in scenes):
            out.append(Candidate("dispersion, 2 interfaces", "dispersion", 2))
        out.append(Candidate("dielectric, 2 interfaces", "dielectric", 2))
        out.append(Candidate("dielectric (RGB), 2 interfaces", "dielectric", 2, rgb=True))
    return out


def bic(cost: float, num_residuals: int, num_params: int) -> float:
    """The Bayesian information criterion of a least-squares fit with ``cost = 0.5 * RSS``.

    The RSS is floored at a float64 round-off level (``1e-16`` per entry) so that noise-free data
    does not give ``-inf``.
    """
    n = num_residuals
    rss = max(2 * cost, n * 1e-16)
    return n * math.log(rss / n) + num_params * math.log(n)


def candidate_options(options: FitOptions, model: str, rgb: bool = False) -> FitOptions:
    """The options of ``model=auto``'s candidate ``model`` (see :func:`select_model`); ``rgb``:
    a dielectric with one eta per channel (its start: the given eta, or the default, per channel).

    Raises :class:`InputError` (field ``init.eta``) for a start eta that is not one or three numbers.
    """
    names = diffenv.MODELS[model].names
    nuisance = set(options.nuisance or {})
    mi = {k: v for k, v in (options.init or {}).items() if k in names or k in nuisance}
    mf = {k: v for k, v in (options.fixed or {}).items() if k in names or k in nuisance}
    if rgb and "eta" not in mf:  # one start per channel: an RGB start as given, a number copied
        given = as_value("eta", mi.get("eta", DEFAULT_INIT["eta"]), material_shapes("eta"), "init")
        mi["eta"] = np.broadcast_to(given, (3,)).tolist()
    elif model != "dispersion" and "eta" in mi:
        mi["eta"] = float(np.mean(as_value("eta", mi["eta"], material_shapes("eta"), "init")))
    # Every material parameter free, plus the nuisance parameters ``free`` names.
    extra = [n for n in (options.free or []) if n in nuisance and n not in mf]
    free = [n for n in names if n not in mf] + extra if extra else None
    return options.replace(model=model, init=mi, free=free, fixed=mf, ordered=options.ordered and model == "dispersion")


def select_model(scenes: Sequence[diffenv.Scene], targets, masks, options: FitOptions, t0: float) -> FitResult:
    """Fit every candidate of :func:`auto_candidates` and return the one with the lowest BIC.

    Each candidate takes the parts of ``options.init`` and ``options.fixed`` its model uses (a
    scalar-eta model starts from the mean of an RGB ``eta``), frees everything else, and is
    ordered only for dispersion. The result carries ``selection``: ``chosen`` (the label),
    ``model`` and ``interfaces`` (the chosen candidate's; ``interfaces`` ``None`` for the scenes'
    own), ``reason`` (one line: why, with every candidate's BIC) and ``candidates`` (the BIC table:
    per label the model, interfaces, cost, rmse, parameter count and BIC), a last ``strategy`` line,
    and ``seconds`` of the whole selection from ``t0``.
    """
    results, table = {}, {}
    candidates = auto_candidates(scenes)
    for c in candidates:
        problem = Problem.build(c.scenes(scenes), targets, masks, model=c.model)
        res = fit_one(problem, candidate_options(options, c.model, c.rgb), t0)
        k = len(res.labels)
        results[c.label] = res
        table[c.label] = {
            "model": c.model,
            "interfaces": c.interfaces,
            "cost": res.cost,
            "rmse": res.rmse,
            "num_params": k,
            "bic": bic(res.cost, res.num_residuals, k),
        }
    best = min(table, key=lambda m: table[m]["bic"])
    order = sorted(table, key=lambda m: table[m]["bic"])
    reason = f"{best} has the lowest BIC ({table[best]['bic']:.1f}, rmse {table[best]['rmse']:.3g}); " + ", ".join(
        f"{m}: {table[m]['bic']:.1f} (rmse {table[m]['rmse']:.3g}, {table[m]['num_params']} parameters)" for m in order if m != best
    )
    chosen = next(c for c in candidates if c.label == best)
    selection = {"chosen": best, "model": chosen.model, "interfaces": chosen.interfaces, "reason": reason, "candidates": table}
    out = dataclasses.replace(results[best], selection=selection, seconds=time.perf_counter() - t0)
    out.strategy.append("model selection: " + reason)
    return out
