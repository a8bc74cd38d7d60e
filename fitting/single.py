"""One model fitted: at one resolution (:func:`fit_one`) or coarse to fine (:func:`coarse_to_fine`).

:func:`fit_one` builds the parameter space, runs the strategy (the global eta scan of
:mod:`fitting.scan` when eta is free and ``strategy="scan"``, then the joint local solve of
:mod:`fitting.local`) in an interruptible worker (:mod:`fitting.progress`), and reports the
result with its uncertainty (:mod:`fitting.report`).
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

from .local import local_solve, make_solver, normal_at, normal_in_flat, num_steps
from .normal import check_solver_for_normal, stack_views
from .options import FitOptions
from .params import DEFAULT_INIT, ParamSpace, check_in_bounds
from .problem import Problem
from .progress import Recorder, interruptible, recording
from .report import FitResult, uncertainty
from .scan import global_scan

__all__ = ["coarse_to_fine", "device_count", "fit_one"]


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
    """The parameter space of ``options``; parameters neither free nor fixed are held at their start."""
    fixed, free, init = options.fixed, options.free, options.init
    if free is not None and options.model in diffenv.MODELS:
        # Fix (fitting tests): parameters neither free nor fixed are held at their start values
        # (``init``, else DEFAULT_INIT). They were left out of the material, which then took the
        # class defaults (e.g. Fresnel scale 0.9, not the given init), silently ignoring ``init``.
        fixed = dict(fixed or {})
        held = [n for n in diffenv.MODELS[options.model].names if n not in free and n not in fixed]
        for n in held:
            v = (init or {}).get(n, DEFAULT_INIT[n])
            check_in_bounds(n, v, "init")
            fixed[n] = v
    return ParamSpace.build(options.model, free=free, fixed=fixed, ordered=options.ordered)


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

    Raises :class:`InputError` for parameters the model lacks, start values out of bounds, a
    robust loss without ``solver="bfgs"``, or ``accumulate=True`` with another solver or loss.
    Ctrl-C returns the best parameters evaluated so far with ``interrupted=True``.
    """
    if callable(problem):
        problem = problem()
    o = options
    space = _space(o)
    theta = space.init_theta(o.init)
    solver = make_solver(o.solver, o.rtol, o.atol)
    if o.loss != "l2" and o.solver != "bfgs":
        raise InputError(f"loss {o.loss!r} needs a minimiser: use solver 'bfgs'", field="loss")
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
    # The start of the joint solve, for an interrupt before anything finite was evaluated.
    stage_state = {"theta": theta}

    def run():
        th = theta
        eta_free = "eta" in space.free or space.ordered
        if o.strategy == "scan" and eta_free:
            th = global_scan(problem, space, th, o, recorder, log, views)
            stage_state["theta"] = th
        if space.size == 0:
            return th, None
        th, sol = local_solve(
            problem, space, th, solver, o.max_steps, o.loss, o.loss_scale, recorder, views, None, jnp.asarray(o.rtol), jnp.asarray(o.atol)
        )
        converged = sol.result == optx.RESULTS.successful
        log.append(f"joint {o.solver} solve of {list(space.free)}: {num_steps(sol)} steps, {'converged' if converged else 'stopped'}")
        return th, sol

    def stop():
        recorder.stopped = True

    with recording(recorder):
        value, interrupted = interruptible(run, stop)
    if interrupted:
        best = recorder.best_theta(space)
        theta = best if best is not None else stage_state["theta"]
        sol = None
        log.append("interrupted: keeping the best parameters evaluated so far")
    else:
        theta, sol = value
    normal = None
    if accumulate and space.size:
        z = space.theta_to_z(theta)
        if sol is not None and not interrupted:
            rss, H_u = 2.0 * float(sol.aux[2]), sol.aux[1]
        else:
            c, _, H_u = normal_at(views, z, space.fixed_arrays(), space)
            rss = 2.0 * float(c)
        normal = (rss, normal_in_flat(space, z, H_u))
    stderr, corr, flags, cond, rank, rss = uncertainty(problem, space, theta, normal=normal)
    n = problem.num_residuals
    return FitResult(
        model=o.model,
        params=space.material(theta),
        stderr=stderr,
        correlation=corr,
        labels=space.labels(),
        cost=0.5 * rss,
        rmse=math.sqrt(rss / max(n, 1)),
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
            level_options = options.replace(init=start, strategy="local")
        level = problem.downsample(factor)
        res = fit_one(level, level_options, t0)
        H, W = level.scenes[0].camera.height, level.scenes[0].camera.width
        log.append(f"level {i + 1}/{len(schedule)}: {W}x{H} (1/{factor}), {res.steps} steps, rmse {res.rmse:.3g}")
        if res.interrupted:
            break
    res.strategy[:0] = log[:-1]
    res.strategy.append(log[-1])
    return res
