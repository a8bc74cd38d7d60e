"""One model fitted: at one resolution (:func:`fit_one`) or coarse to fine (:func:`coarse_to_fine`).

:func:`fit_one` builds the parameter space, runs the strategy (the global eta scan of
:mod:`fitting.scan` when eta is free and ``strategy="scan"``, then the joint local solve of
:mod:`fitting.local`) in an interruptible worker (:mod:`fitting.progress`), and reports the
result with its uncertainty (:mod:`fitting.report`) and its verdict (:mod:`fitting.verdict`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import diffenv
from diffenv import InputError

from .local import cost_at, local_solve, make_solver, normal_at, normal_in_flat, num_steps
from .normal import check_solver_for_normal, stack_views
from .nuisance import is_nuisance
from .options import FitOptions, check_scan_start
from .params import DEFAULT_INIT, ParamSpace, as_value, check_in_bounds, material_shapes
from .problem import Problem
from .progress import Recorder, interruptible, recording
from .report import FitResult, uncertainty
from .scan import global_scan
from .verdict import estimate_noise, model_verdict

__all__ = ["coarse_to_fine", "device_count", "dielectric_rgb", "fit_one", "start_point"]


def device_count(devices: int | None, n_views: int) -> int:
    """Devices to split the views over: ``devices`` if given, else every local device when
    there are at least two views (one view is not split).

    Raises :class:`InputError` (field ``devices``) outside ``1..len(jax.devices())``.
    """
    if devices is not None:
        n = int(devices)
        if not 1 <= n <= len(jax.devices()):
            raise InputError(f"expected 1..{len(jax.devices())} devices, got {devices!r}", field="devices")
        return n
    return len(jax.devices()) if n_views > 1 else 1


def _space(options: FitOptions) -> ParamSpace:
    """The parameter space of ``options``; parameters neither free nor fixed are held at their start.

    A nuisance parameter (:mod:`fitting.nuisance`) is free only where ``free`` names it; one that
    ``init`` names but ``free`` does not is held at that value. ``exposure`` is per channel when
    its start or fixed value has three entries.
    """
    fixed, free, init = dict(options.fixed or {}), options.free, dict(options.init or {})
    nuisance = {}
    for n, (shapes, start) in (options.nuisance or {}).items():
        given = fixed.get(n, init.get(n))
        shape = as_value(n, given, shapes, "fixed" if n in fixed else "init").shape if given is not None else shapes[0]
        nuisance[n] = (shape, start)
        if n in init and n not in fixed and (free is None or n not in free):
            fixed[n] = init[n]
    if free is not None and options.model in diffenv.MODELS:
        # Fix (fitting tests): parameters neither free nor fixed are held at their start values
        # (``init``, else DEFAULT_INIT). They were left out of the material, which then took the
        # class defaults (e.g. Fresnel scale 0.9, not the given init), silently ignoring ``init``.
        held = [n for n in diffenv.MODELS[options.model].names if n not in free and n not in fixed]
        for n in held:
            v = as_value(n, init.get(n, DEFAULT_INIT[n]), material_shapes(n), "init")
            check_in_bounds(n, v, "init")
            fixed[n] = v
    # A dielectric's eta is per channel when its start names three values (dielectric_rgb).
    return ParamSpace.build(options.model, free=free, fixed=fixed, ordered=options.ordered, rgb=dielectric_rgb(options), nuisance=nuisance)


def dielectric_rgb(options: FitOptions) -> bool:
    """Whether ``options`` fits a per-channel (RGB) dielectric eta: model ``dielectric`` with a
    start ``init["eta"]`` of three values (one value, or none, fits a scalar eta). Each channel's
    light then depends only on its own eta, which the global scan uses (:mod:`fitting.scan`)."""
    if options.model != "dielectric" or "eta" not in (options.init or {}):
        return False
    try:
        return np.size(np.asarray(options.init["eta"], dtype=float)) == 3
    except (TypeError, ValueError):  # not numbers: init_theta names the field
        return False


def start_point(options: FitOptions) -> tuple[ParamSpace, dict]:
    """The parameter space of ``options`` and its start (natural parameters); nothing is rendered.

    Raises :class:`InputError` for a parameter the model lacks (``fixed.NAME``, ``init.NAME``,
    ``free``), a value of the wrong count or type or outside :data:`fitting.params.BOUNDS`
    (``fixed.NAME``, ``init.NAME``), a start eta outside the range the global scan covers when it
    would run (``init.eta``: the scan would replace it), or a robust loss without ``bfgs``.
    """
    o = options
    space = _space(o)
    theta = space.init_theta(o.init)
    if o.strategy == "scan" and ("eta" in space.free or space.ordered) and "eta" in (o.init or {}):
        check_scan_start(o.init["eta"], o.eta_range)
    if o.loss != "l2" and o.solver != "bfgs":
        raise InputError(f"loss {o.loss!r} needs a minimiser: use solver 'bfgs'", field="loss")
    return space, theta


def _best_so_far(problem: Problem, views, space: ParamSpace, candidates: list[tuple[str, dict]]):
    """The candidate parameter set with the lowest cost on the whole problem: ``(theta, label, normal)``.

    Each stage's best is re-evaluated here because the stages' own costs are not comparable
    (the scans run on downsampled views, the profile scan's per-pixel weights are no
    parameters). ``normal`` is ``(rss, H_u)`` of the chosen point on the normal-equations path
    (``None`` otherwise). With nothing free, or no finite cost, the first candidate (the start).
    """
    theta, label = candidates[0][1], candidates[0][0]
    if space.size == 0:
        return theta, label, None
    fixed = space.fixed_arrays()
    best, normal = math.inf, None
    for lab, th in candidates:
        z = space.theta_to_z(th)
        if views is not None:
            c, _, H_u = normal_at(views, z, fixed, space)
            c = float(c)
        else:
            c, H_u = float(cost_at(problem, z, fixed, space)), None
        if math.isfinite(c) and c < best:
            best, theta, label = c, th, lab
            normal = (2.0 * c, H_u) if H_u is not None else None
    return theta, label, normal


def _result_message(sol, interrupted: bool) -> str:
    if sol is None:
        return "interrupted" if interrupted else "nothing to fit"
    if sol.result == optx.RESULTS.successful:
        return "successful"
    return str(optx.RESULTS[sol.result] if hasattr(optx.RESULTS, "__getitem__") else sol.result)


def fit_one(problem: Problem | Callable[[], Problem], options: FitOptions, t0: float) -> FitResult:
    """Fit ``options.model`` to ``problem`` (or to what the builder ``problem()`` returns).

    A builder lets the caller hold no reference to the per-view geometry passes, which this
    function drops once the normal-equations path has stacked its own copy of them (a many-view
    fit then keeps one copy). ``t0`` is the ``time.perf_counter()`` at which the whole fit
    started (``FitResult.seconds`` counts from it).

    Raises :class:`InputError` for the options :func:`start_point` rejects (before building the
    problem), or ``accumulate=True`` with another solver or loss. Ctrl-C (or SIGTERM turned into
    ``KeyboardInterrupt``, or a progress callback raising it) returns the best parameter set so
    far with ``interrupted=True``: the lowest cost, on the whole problem, among the start and
    each stage's best (the scans' best grid points and every solve's best evaluated point).
    """
    o = options
    space, theta = start_point(o)
    solver = make_solver(o.solver, o.rtol, o.atol)
    if callable(problem):
        problem = problem()
    accumulate = o.accumulate
    if accumulate is None:
        accumulate = o.solver == "lm" and o.loss == "l2"
    elif accumulate:
        check_solver_for_normal(o.solver, o.loss)
    ndev = device_count(o.devices, len(problem.scenes)) if accumulate else 1
    views = stack_views(problem, ndev) if accumulate else None
    if accumulate and space.size:
        # The stacked views hold their own copy of every geometry pass; drop the per-view ones
        # (nothing below needs them) so that a many-view fit does not keep both. (With nothing
        # to fit, the report's residual evaluation still uses them.)
        problem = dataclasses.replace(problem, passes=None)
    recorder = Recorder(space, o.progress)
    log: list[str] = []
    if accumulate:
        log.append(f"normal equations accumulated per view ({len(problem.scenes)} view(s), {len(views.groups)} group(s), {ndev} device(s))")

    def run():
        th = theta
        eta_free = "eta" in space.free or space.ordered
        if o.strategy == "scan" and eta_free:
            th = global_scan(problem, space, th, o, recorder, log, views)
        if space.size == 0:
            return th, None
        th, sol = local_solve(
            problem,
            space,
            th,
            solver,
            o.max_steps,
            o.loss,
            o.loss_scale,
            recorder,
            views,
            None,
            jnp.asarray(o.rtol),
            jnp.asarray(o.atol),
            o.sigma_tol,
        )
        converged = sol.result == optx.RESULTS.successful
        how = "converged" if converged else "stopped"
        if converged and sol.stats.get("statistical"):
            how += f" (its predicted Gauss-Newton step within {o.sigma_tol:g} standard errors)"
        log.append(f"joint {o.solver} solve of {list(space.free)}: {num_steps(sol)} steps, {how}")
        return th, sol

    def stop():
        recorder.stopped = True

    with recording(recorder):
        value, interrupted = interruptible(run, stop, lambda: recorder.stopped)
    normal_u = None
    if interrupted:
        sol = None
        theta, label, normal_u = _best_so_far(problem, views, space, [("start", theta), *recorder.so_far()])
        log.append(f"interrupted: keeping the best parameters so far (from the {label})")
    else:
        theta, sol = value
    normal = None
    if accumulate and space.size:
        z = space.theta_to_z(theta)
        if sol is not None and not interrupted:
            rss, H_u = 2.0 * float(sol.aux[2]), sol.aux[1]
        elif normal_u is not None:
            rss, H_u = normal_u
        else:
            c, _, H_u = normal_at(views, z, space.fixed_arrays(), space)
            rss = 2.0 * float(c)
        normal = (rss, normal_in_flat(space, z, H_u))
    stderr, corr, flags, cond, rank, rss = uncertainty(problem, space, theta, normal=normal)
    n = problem.num_residuals
    rmse = math.sqrt(rss / max(n, 1))
    noise, source = (o.noise, "given") if o.noise is not None else (estimate_noise(problem.targets, problem.weights), "estimated")
    ratio, verdict = model_verdict(rmse, noise, problem.scenes)
    if verdict is not None:
        flags = {**flags, "model": verdict}
    return FitResult(
        model=o.model,
        params=space.material(theta),
        stderr={k: v for k, v in stderr.items() if not is_nuisance(k)},
        correlation=corr,
        labels=space.labels(),
        cost=0.5 * rss,
        rmse=rmse,
        steps=num_steps(sol) if sol is not None else 0,
        seconds=time.perf_counter() - t0,
        result=_result_message(sol, interrupted),
        solution=sol,
        flags=flags,
        condition_number=cond,
        rank=rank,
        history=list(recorder.history),
        strategy=log,
        interrupted=interrupted,
        fixed={k: np.asarray(v).tolist() for k, v in space.fixed.items()},
        num_residuals=n,
        noise=noise,
        noise_source=source if noise is not None else None,
        residual_ratio=ratio,
        nuisance={
            k: {"value": np.asarray(v).tolist(), "stderr": stderr.get(k), "fixed": k not in space.free}
            for k, v in space.nuisance({n: theta[n] for n in space.free}, space.fixed).items()
        },
    )


def coarse_to_fine(problem: Problem, options: FitOptions, schedule: tuple[int, ...], t0: float) -> FitResult:
    """Fit at each downsampling factor of ``schedule`` in turn (:meth:`Problem.downsample`).

    The first level runs ``options`` as given; each later level starts from the previous level's
    result (every parameter not in ``options.fixed``) and solves locally. An interrupted level
    ends the schedule. The result is the last level's, its ``strategy`` log prefixed by one line
    per level.
    """
    log, res = [], None
    for i, factor in enumerate(schedule):
        level_options = options
        if res is not None:
            start = {k: v for k, v in res.params_dict.items() if k not in (options.fixed or {})}
            start.update({k: d["value"] for k, d in res.nuisance.items() if not d["fixed"]})
            level_options = options.replace(init=start, strategy="local")
        if options.noise is not None:
            # The box filter averages factor^2 independent pixels: the noise of a level is sigma / factor.
            level_options = level_options.replace(noise=options.noise / factor)
        level = problem.downsample(factor)
        res = fit_one(level, level_options, t0)
        H, W = level.scenes[0].camera.height, level.scenes[0].camera.width
        log.append(f"level {i + 1}/{len(schedule)}: {W}x{H} (1/{factor}), {res.steps} steps, rmse {res.rmse:.3g}")
        if res.interrupted:
            break
    res.strategy[:0] = log[:-1]
    res.strategy.append(log[-1])
    return res
