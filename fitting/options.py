"""FitOptions: the resolved settings of one fit (model, parameters, solver, strategy, loss, scan grid).

:func:`fitting.fit` resolves its keyword arguments (a preset's solver, the float type's default
tolerances) into one frozen :class:`FitOptions`; the stages of a fit read it, and the variants a
fit runs (a coarse-to-fine level from the previous result, one candidate of ``model="auto"``)
are ``dataclasses.replace`` copies of it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from diffenv import InputError

__all__ = [
    "DEFAULT_ETA_RANGE",
    "LOSSES",
    "SOLVERS",
    "STRATEGIES",
    "FitOptions",
    "check_loss",
    "check_noise",
    "check_sigma_tol",
    "check_scan_grid",
    "check_scan_start",
    "check_solver",
    "check_strategy",
    "default_tolerances",
]

SOLVERS = ("lm", "gn", "dogleg", "bfgs")
LOSSES = ("l2", "huber", "cauchy")
STRATEGIES = ("scan", "local")
# The eta values the global scan covers (fitting.scan), unless a fit names its own.
DEFAULT_ETA_RANGE = (0.4, 0.99)


def check_strategy(strategy: str) -> None:
    """Raise :class:`InputError` (field ``strategy``) unless it is one of :data:`STRATEGIES`."""
    if strategy not in STRATEGIES:
        raise InputError(f"expected 'scan' or 'local', got {strategy!r}", field="strategy")


def check_loss(loss: str) -> None:
    """Raise :class:`InputError` (field ``loss``) unless it is one of :data:`LOSSES`."""
    if loss not in LOSSES:
        raise InputError(f"expected one of {list(LOSSES)}, got {loss!r}", field="loss")


def check_solver(solver: str) -> None:
    """Raise :class:`InputError` (field ``solver``) unless it is one of :data:`SOLVERS`."""
    if solver not in SOLVERS:
        raise InputError(f"unknown solver {solver!r}; expected one of {list(SOLVERS)}", field="solver")


def check_scan_grid(eta_range, n_grid) -> None:
    """Raise :class:`InputError` (field ``eta_range`` or ``n_grid``) unless ``eta_range`` is two
    finite numbers ``0 < lo < hi`` and ``n_grid`` an integer >= 2 (the scan's step is a grid spacing)."""
    try:
        lo, hi = (float(v) for v in eta_range)
    except (TypeError, ValueError):
        raise InputError(f"expected two numbers (lo, hi), got {eta_range!r}", field="eta_range") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 < lo < hi):
        raise InputError(f"expected finite 0 < lo < hi, got {[lo, hi]}", field="eta_range")
    if isinstance(n_grid, bool) or not isinstance(n_grid, (int, np.integer)) or n_grid < 2:
        raise InputError(f"expected an integer >= 2, got {n_grid!r}", field="n_grid")


def check_scan_start(eta, eta_range, *, field: str = "init.eta", hint: str = "strategy='local'") -> None:
    """Raise :class:`InputError` (``field``) when a start ``eta`` (a number or per-channel list) lies
    outside ``eta_range``.

    The global scan replaces the start's eta by the best value on its grid over ``eta_range``,
    so a start outside the grid would be silently ignored; the message names the range and
    suggests ``hint`` (the local strategy, which starts from the given values).
    """
    v = np.atleast_1d(np.asarray(eta, dtype=np.float64))
    lo, hi = (float(e) for e in eta_range)
    if np.any(v < lo) or np.any(v > hi):
        shown = v.tolist() if v.size > 1 else float(v[0])
        raise InputError(
            f"{shown} is outside the eta range the global scan covers [{lo:g}, {hi:g}] (the scan would replace it); "
            f"use {hint} to start from it",
            field=field,
        )


def _finite_number(x) -> bool:
    """A real number (not a bool) whose value is finite."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and bool(np.isfinite(float(x)))


def check_noise(noise) -> None:
    """Raise :class:`InputError` (field ``noise``) unless ``noise`` is ``None`` or a finite number > 0."""
    if noise is None:
        return
    if not (_finite_number(noise) and float(noise) > 0):
        raise InputError(f"expected a finite number > 0 (the images' noise standard deviation), got {noise!r}", field="noise")


def check_sigma_tol(sigma_tol) -> None:
    """Raise :class:`InputError` (field ``sigma_tol``) unless ``sigma_tol`` is a finite number >= 0."""
    if not (_finite_number(sigma_tol) and float(sigma_tol) >= 0):
        raise InputError(f"expected a finite number >= 0 (standard errors), got {sigma_tol!r}", field="sigma_tol")


def default_tolerances(wide: bool) -> tuple[float, float]:
    """``(rtol, atol)`` for a float64 (``wide``) or float32 fit.

    In float32 1e-8 lies below the rounding of the cost, so a solve would never meet it and
    would run to ``max_steps``.
    """
    return (1e-8, 1e-10) if wide else (1e-5, 1e-7)


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """Everything one fit of one model needs besides the data (see :func:`fitting.fit` for each).

    Attributes:
        model: the shading model, a name of ``diffenv.MODELS`` (or ``"auto"``, which only
            :func:`fitting.selection.select_model` takes: it fits each candidate model instead).
        init: start values by material name (``None``: the defaults of ``fitting.params``).
        free: names to fit (``None``: every parameter of the model not in ``fixed``).
        fixed: ``{name: value}`` held fixed (``None``: none).
        ordered: ordered dispersion (``eta_r >= eta_g >= eta_b``).
        solver: one of :data:`SOLVERS`.
        strategy: one of :data:`STRATEGIES`.
        loss: one of :data:`LOSSES`; loss_scale: the robust loss's scale ``delta``.
        max_steps, rtol, atol: solver controls (resolved: no ``None``).
        sigma_tol: the normal-equations solves also stop where the predicted Gauss-Newton step is
            shorter than this many standard errors (:func:`fitting.normal.gauss_newton_within`;
            0: only the tolerances stop them).
        eta_range, n_grid: the global strategy's eta grid; scan_size: its scans' resolution;
            scan_spp: their samples per pixel (cameras with more are scanned at this many: the
            scans only find the basin, which the joint solve at the cameras' own spp refines).
        progress: ``callable(evaluation, cost)`` after each residual evaluation, or ``None``.
        accumulate: per-view normal equations (``None``: whenever they apply).
        devices: devices to split the views over with ``accumulate`` (``None``: all, for 2+ views).
        noise: the images' noise standard deviation for the verdict (:mod:`fitting.verdict`);
            ``None`` estimates it from the targets.
        nuisance: the nuisance parameters the scenes have, ``{name: (shapes, start)}``
            (:func:`fitting.nuisance.nuisance_spec`; ``None``: none may be named).

    Raises :class:`InputError` on construction for an unknown strategy, loss or solver, or a
    bad scan grid (:func:`check_scan_grid`), a bad ``noise`` (:func:`check_noise`) or ``sigma_tol``.
    """

    model: str
    init: dict | None = None
    free: Sequence[str] | None = None
    fixed: dict | None = None
    ordered: bool = False
    solver: str = "lm"
    strategy: str = "scan"
    loss: str = "l2"
    loss_scale: float = 0.05
    max_steps: int = 200
    rtol: float = 1e-8
    atol: float = 1e-10
    sigma_tol: float = 0.01
    eta_range: tuple[float, float] = DEFAULT_ETA_RANGE
    n_grid: int = 60
    scan_size: int = 128
    scan_spp: int = 1
    progress: Callable[[int, float], Any] | None = None
    accumulate: bool | None = None
    devices: int | None = None
    noise: float | None = None
    nuisance: dict | None = None

    def __post_init__(self):
        check_noise(self.noise)
        check_sigma_tol(self.sigma_tol)
        check_strategy(self.strategy)
        check_loss(self.loss)
        check_solver(self.solver)
        check_scan_grid(self.eta_range, self.n_grid)

    def replace(self, **changes) -> "FitOptions":
        """A copy with ``changes`` (validated again)."""
        return dataclasses.replace(self, **changes)
