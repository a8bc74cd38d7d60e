"""fit(): optimistix least squares behind a global strategy for the rough cost in eta.

Why a global strategy: the cost as a function of eta is rough (texture and cube-face seams
move under the refracted rays), so plain Levenberg-Marquardt from a random start lands in a wrong
basin about half of the time. When eta is free, ``strategy="scan"`` (the default) does:

1. a *profile scan* over one common eta: for each grid value the Fresnel weight is solved for
   per pixel in closed form (the colour ``w*reflection + (1-w)*refraction`` is linear in ``w``),
   so the scan needs no guess of bias/scale/power;
2. a local solve of the Fresnel parameters with eta held at the best grid value;
3. a per-channel scan of eta with those Fresnel parameters (each channel's residual depends only
   on its own eta, so one pass over the grid scans all three channels), refined on a finer grid;
4. a joint local solve of every free parameter from there.

``strategy="local"`` runs only the final local solve from ``init``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import diffenv
from diffenv import InputError

from .params import DEFAULT_INIT, ParamSpace, check_in_bounds, ordered_eta_theta
from .normal import NormalLM, check_solver_for_normal, masked, normal_equations, stack_views, sum_over_views
from .problem import Problem
from .report import FitResult, uncertainty

__all__ = ["SOLVERS", "fit", "make_solver"]

SOLVERS = ("lm", "gn", "dogleg", "bfgs")
LOSSES = ("l2", "huber", "cauchy")
AUTO_MODELS = ("glass", "fresnel", "dispersion")


def make_solver(name: str, rtol: float, atol: float):
    """The optimistix solver for a name: ``lm`` Levenberg-Marquardt (default), ``gn``
    Gauss-Newton, ``dogleg``, or ``bfgs`` (a minimiser, for robust losses)."""
    if name == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    if name == "gn":
        return optx.GaussNewton(rtol=rtol, atol=atol)
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    raise InputError(f"unknown solver {name!r}; expected one of {list(SOLVERS)}", field="solver")


class _Recorder:
    """Collects the cost of every residual evaluation (through jax.debug.callback).

    ``best`` keeps the lowest cost and its unconstrained point per parameter space (stages of
    the global strategy solve over different spaces).
    """

    def __init__(self, space, progress):
        self.space = space
        self.progress = progress
        self.history: list[float] = []
        self.best = (math.inf, None)
        # Fix (fitting tests): remember which space each best point belongs to, so an interrupt
        # during an earlier stage (e.g. the Fresnel sub-solve at a fixed eta) can still return
        # the best parameters evaluated, instead of falling back to the start values.
        self.stage = space
        self.best_stage = None
        # Fix (fitting tests): set on interrupt; the next evaluation then raises inside the
        # callback, which aborts the XLA computation so the worker thread ends (a worker left
        # running in XLA aborted the process at exit, and kept recording into later fits).
        self.stopped = False
        self.lock = threading.Lock()

    def __call__(self, cost, z):
        if self.stopped:
            raise _Stopped("fit interrupted")
        cost = float(cost)
        with self.lock:
            self.history.append(cost)
            if math.isfinite(cost) and cost < self.best[0]:
                self.best = (cost, jax.tree_util.tree_map(np.asarray, z))
                self.best_stage = self.stage
        if self.progress is not None:
            self.progress(len(self.history), cost)

    def best_theta(self, space):
        """The best point evaluated so far as natural parameters of ``space`` (``None`` if none)."""
        cost, z = self.best
        stage = self.best_stage
        if z is None or stage is None:
            return None
        if stage is space:
            return {k: np.asarray(v) for k, v in space.z_to_theta(z).items()}
        m = {k: np.asarray(v) for k, v in stage.material_dict(stage.z_to_theta(z)).items()}
        th = {}
        for n in space.free:
            if n in ("eta_base", "eta_spread"):
                continue
            if n not in m:
                return None
            th[n] = np.array(np.broadcast_to(m[n], space.shapes[n]))
        if space.ordered:
            if "eta" not in m:
                return None
            th.update(ordered_eta_theta(m["eta"]))
        return th


class _Stopped(Exception):
    """Raised inside the residual callback after an interrupt, to end the worker's computation."""


class _QuietStop(logging.Filter):
    """Drop jax's "jax.debug.callback failed" traceback when the failure is our own stop request."""

    def filter(self, record):
        return not (record.exc_info and isinstance(record.exc_info[1], _Stopped))


logging.getLogger("jax._src.debugging").addFilter(_QuietStop())


# The recorder of the fit in progress. Jitted code calls ``_record`` (a fixed function, so the
# compiled solve is reused across fits) and it forwards to whichever recorder is current.
_CURRENT: list = [None]


def _record(cost, z):
    rec = _CURRENT[0]
    if rec is not None:
        rec(cost, z)


def _robust(loss, r2, delta):
    if loss == "l2":
        return r2
    if loss == "huber":
        a = jnp.sqrt(r2 + 1e-300)
        return jnp.where(a <= delta, r2, 2 * delta * a - delta * delta)
    return delta * delta * jnp.log1p(r2 / (delta * delta))


@eqx.filter_jit
def _solve(problem, z0, fixed, space, solver, max_steps, loss, delta):
    def residuals(z, args):
        prob, fx = args
        res = prob.residuals(space.material(space.z_to_theta(z), fx))
        cost = 0.5 * sum(jnp.sum(r * r) for r in jax.tree.leaves(res))
        jax.debug.callback(_record, cost, z)
        return res

    if isinstance(solver, optx.AbstractMinimiser):

        def scalar(z, args):
            res = residuals(z, args)
            return 0.5 * sum(jnp.sum(_robust(loss, r * r, delta)) for r in jax.tree.leaves(res))

        return optx.minimise(scalar, solver, z0, (problem, fixed), max_steps=max_steps, throw=False)
    return optx.least_squares(residuals, solver, z0, (problem, fixed), max_steps=max_steps, throw=False)


@eqx.filter_jit
def _sse_batch(views, space, theta, fixed, etas):
    """Per-channel SSE ``(G, 3)`` for each eta in ``etas`` ``(G, 3)`` or ``(G,)``; other parameters from ``theta``.

    One view at a time (:func:`fitting.normal.sum_over_views`), the grid mapped inside a view.
    """

    def view_sse(view):
        scene, (gp, tex, t, w) = view
        sw = jnp.sqrt(w[..., 0])

        def one(e):
            m = space.material_dict(theta, fixed)
            m["eta"] = e
            planes = diffenv.render_planes(scene, diffenv.make_params(space.model, m), gp, tex)
            return jnp.stack([jnp.sum((sw * (pl - t[..., c])) ** 2) for c, pl in enumerate(planes)])

        return jax.lax.map(one, etas)

    return sum_over_views(view_sse, views)


@eqx.filter_jit
def _profile_batch(views, grid):
    """Cost with the Fresnel weight solved per pixel, for each common eta in ``grid`` ``(G,)``.

    Per view: the mirror planes once, then for each eta the glass planes and the closed-form
    per-pixel weight ``w = clip(<d, e> / <d, d>, 0, 1)`` with ``d = mirror - glass``,
    ``e = target - glass`` (the colour is linear in ``w``). Channel planes throughout.
    """

    def view_cost(view):
        scene, (gp, tex, t, w) = view
        A = diffenv.render_planes(dataclasses.replace(scene, model="mirror"), diffenv.Mirror(), gp, tex)
        glass = dataclasses.replace(scene, model="glass")

        def one(g):
            T = diffenv.render_planes(glass, diffenv.Glass(g), gp, tex)
            d = [a - b for a, b in zip(A, T)]
            e = [t[..., c] - T[c] for c in range(3)]
            dd = sum(x * x for x in d)
            wp = jnp.clip(diffenv.safe_div(sum(x * y for x, y in zip(d, e)), dd), 0.0, 1.0)
            return jnp.sum(w[..., 0] * sum((y - wp * x) ** 2 for x, y in zip(d, e)))

        return jax.lax.map(one, grid)

    return sum_over_views(view_cost, views)


@eqx.filter_jit
def _solve_normal(views, z0, fixed, space, mask, max_steps, rtol, atol):
    """Levenberg-Marquardt on per-view normal equations (``fitting.normal``); ``mask`` freezes entries."""
    u0, unravel = jax.flatten_util.ravel_pytree(z0)

    def fn(u, args):
        views_, fx, mask_ = args
        c, g, H = normal_equations(lambda z: space.material(space.z_to_theta(z), fx), unravel(u), views_, _per_channel_eta(space))
        jax.debug.callback(_record, c, unravel(u))
        g, H = masked(g, H, mask_)
        return c, (g, H, c)

    return optx.minimise(fn, NormalLM(rtol=rtol, atol=atol), u0, (views, fixed, mask), has_aux=True, max_steps=max_steps, throw=False)


@eqx.filter_jit
def _normal_at(views, z, fixed, space):
    return normal_equations(lambda z_: space.material(space.z_to_theta(z_), fixed), z, views, _per_channel_eta(space))


def _per_channel_eta(space) -> bool:
    """Dispersion with a free RGB eta: channel c depends on eta[c] only (the Jacobian's blocks)."""
    return space.model == "dispersion" and not space.ordered and space.shapes.get("eta") == (3,)


def _normal_in_flat(space, z, H_u):
    """``J^T J`` in the natural parameters (the report's units) from ``H`` in the solver's ``u``.

    ``J_flat = J_u A^-1`` with ``A = d flat / d u`` (the reparametrisation, invertible), so
    ``H_flat = A^-T H_u A^-1``.
    """
    u, unravel = jax.flatten_util.ravel_pytree(z)
    A = np.asarray(jax.jacfwd(lambda v: space.theta_to_flat(space.z_to_theta(unravel(v))))(u))
    Ainv = np.linalg.inv(A)
    return Ainv.T @ np.asarray(H_u) @ Ainv


def _free_mask(space, names) -> jnp.ndarray:
    """Boolean mask over the solver's flat ``u`` (ravel order) that is True for ``names``."""
    marks = {n: jnp.full(space.shapes[n], n in names) for n in space.free}
    return jax.flatten_util.ravel_pytree(marks)[0].astype(bool)


def _device_count(devices, n_views) -> int:
    """Devices to split the views over: ``devices`` if given, else every local device when
    there are at least two views (one view is not split)."""
    if devices is not None:
        n = int(devices)
        if not 1 <= n <= len(jax.devices()):
            raise InputError(f"expected 1..{len(jax.devices())} devices, got {devices!r}", field="devices")
        return n
    return len(jax.devices()) if n_views > 1 else 1


def _interruptible(fn, on_interrupt=None):
    """Run ``fn`` in a worker thread so Ctrl-C reaches Python while XLA computes.

    Returns ``(value, interrupted)``. On interrupt ``on_interrupt()`` is called (it makes the
    worker's computation stop at its next residual evaluation) and the worker is waited for; a
    second Ctrl-C stops waiting and leaves it to finish in the background.
    """
    box = {}
    # Fix (fitting tests): wait on an Event, not Thread.join: on Python 3.11 a KeyboardInterrupt
    # inside Thread.join can leave the thread marked as stopped while it still runs, so a join
    # loop after the interrupt returned at once.
    done = threading.Event()

    def work():
        try:
            box["value"] = fn()
        except BaseException as e:  # re-raised in the caller's thread
            box["error"] = e
        finally:
            done.set()

    t = threading.Thread(target=work, daemon=True)
    t.start()
    try:
        while not done.wait(0.05):
            pass
    except KeyboardInterrupt:
        # Fix (fitting tests): stop the worker and wait for it instead of abandoning it inside XLA
        # (a daemon thread still in XLA at interpreter exit aborted the process: "FATAL: exception
        # not rethrown", exit status -6).
        if on_interrupt is not None:
            on_interrupt()
        try:
            while not done.wait(0.05):
                pass
        except KeyboardInterrupt:
            pass
        return None, True
    if "error" in box:
        raise box["error"]
    return box["value"], False


def _num_steps(sol) -> int:
    try:
        return int(sol.stats["num_steps"])
    except Exception:
        return 0


def _local(problem, space, theta, solver, max_steps, loss, delta, recorder, views=None, names=None, rtol=1e-8, atol=1e-10):
    """One local solve from ``theta``. With ``views`` (the normal-equations path) ``names``
    restricts the solve to those parameters (the others stay at ``theta``)."""
    if recorder.stopped:  # interrupted between stages
        raise _Stopped("fit interrupted")
    z0 = space.theta_to_z(theta)
    _CURRENT[0] = recorder
    recorder.stage = space
    if views is not None:
        mask = _free_mask(space, space.free if names is None else names)
        sol = _solve_normal(views, z0, space.fixed_arrays(), space, mask, max_steps, rtol, atol)
        z = jax.flatten_util.ravel_pytree(z0)[1](sol.value)
    else:
        sol = _solve(problem, z0, space.fixed_arrays(), space, solver, max_steps, loss, delta)
        z = sol.value
    theta = {k: np.asarray(v) for k, v in space.z_to_theta(z).items()}
    return theta, sol


def _global_scan(problem, space, theta, solver, max_steps, recorder, log, eta_range, n_grid, views=None, scan_size=128):
    """Stages 1-3 of the module docstring; returns a start for the joint local solve.

    The eta scans run on the problem box-filtered down to about ``scan_size`` pixels (an integer
    factor): they only have to find the basin, which the joint solve at full resolution refines.
    """
    # The Fresnel-only stage runs at full resolution: it then shares the joint solve's compiled
    # program (measured: one compile less is worth more than the cheaper coarse steps).
    full = (problem, views)
    H = max(s.camera.height for s in problem.scenes)
    W = max(s.camera.width for s in problem.scenes)
    factor = max(1, min(max(H, W) // max(int(scan_size), 1), min(s.camera.height for s in problem.scenes), min(s.camera.width for s in problem.scenes)))
    if factor > 1:
        problem = problem.downsample(factor)
        log.append(f"scans on the views downsampled {factor}x ({problem.scenes[0].camera.width}x{problem.scenes[0].camera.height})")
    # At factor 1 the fit's own stacked views serve (its per-view passes may have been dropped).
    scan_views = views if (factor == 1 and views is not None) else stack_views(problem, views.devices if views is not None else 1)
    # The Fresnel-only stage only seeds the eta scan: looser tolerances than the joint solve.
    tol = (jnp.asarray(1e-5), jnp.asarray(1e-7))
    has_fresnel = space.model in ("fresnel", "dispersion")
    rgb = space.model == "dispersion" or np.shape(theta.get("eta", 0.0)) == (3,)
    grid = np.linspace(eta_range[0], eta_range[1], n_grid)
    h = grid[1] - grid[0]
    fixed = space.fixed_arrays()
    fresnel_free = [n for n in ("bias", "scale", "power") if n in space.free]
    # Stage 1: profile scan over a common eta (Fresnel weight solved per pixel).
    if has_fresnel and fresnel_free:
        prof = np.asarray(_profile_batch(scan_views, jnp.asarray(grid)))
        g0 = float(grid[int(np.argmin(prof))])
        log.append(f"profile scan over eta in [{grid[0]:.3f}, {grid[-1]:.3f}] ({n_grid} values): best common eta {g0:.4f}")
        # Stage 2: Fresnel parameters with eta held there.
        if views is not None:
            # One compiled solve for both stages: the joint space with eta frozen at g0.
            at_g0 = dict(theta)
            if space.ordered:
                at_g0.update(ordered_eta_theta(np.full(3, g0)))
            elif "eta" in space.free:
                at_g0["eta"] = np.full(space.shapes["eta"], g0)
            theta, sol = _local(full[0], space, at_g0, solver, max_steps, "l2", 1.0, recorder, full[1], fresnel_free, *tol)
            sub_theta = {n: theta[n] for n in fresnel_free}
        else:
            sub = ParamSpace.build(space.model, free=fresnel_free, fixed={**space.fixed, **_fixed_eta(space, g0, rgb)})
            sub_theta = {n: theta[n] for n in fresnel_free}
            sub_theta, sol = _local(problem, sub, sub_theta, solver, max_steps, "l2", 1.0, recorder)
            theta = {**theta, **sub_theta}
        log.append("Fresnel parameters at that eta: " + ", ".join(f"{k} {float(v):.4g}" for k, v in sub_theta.items()) + f" ({_num_steps(sol)} steps)")
    # Stage 3: per-channel (or scalar) eta scan with the other parameters fixed, then refine.
    if recorder.stopped:  # interrupted between stages
        raise _Stopped("fit interrupted")
    base = {k: v for k, v in theta.items() if k not in ("eta", "eta_base", "eta_spread")}
    scan_space = ParamSpace.build(space.model, free=[n for n in space.free if n in base], fixed=space.fixed)
    etas = np.repeat(grid[:, None], 3, axis=1) if rgb else grid
    sse = np.asarray(_sse_batch(scan_views, scan_space, base, fixed, jnp.asarray(etas)))
    if rgb:
        best = grid[np.argmin(sse, axis=0)]
    else:
        best = grid[int(np.argmin(sse.sum(axis=-1)))]
    # The fine grid is padded to the coarse grid's length (repeating its last value) so that
    # both scans share one compiled function; the padding never wins the argmin (ties go first).
    fine = np.linspace(-1.5 * h, 1.5 * h, 13)
    fine = np.concatenate([fine, np.full(max(len(grid) - len(fine), 0), fine[-1])])
    etas2 = best[None, :] + fine[:, None] if rgb else best + fine
    sse2 = np.asarray(_sse_batch(scan_views, scan_space, base, fixed, jnp.asarray(etas2)))
    if rgb:
        best = etas2[np.argmin(sse2, axis=0), np.arange(3)]
    else:
        best = float(etas2[int(np.argmin(sse2.sum(axis=-1)))])
    log.append(f"eta scan with the other parameters fixed: eta {np.round(best, 5).tolist()}")
    out = dict(base)
    if space.ordered:
        out.update(ordered_eta_theta(best))
    else:
        out["eta"] = np.asarray(best)
    return out


def _fixed_eta(space, g, rgb):
    return {"eta": np.full(3, g) if rgb else np.asarray(g)}


def _fit_one(problem, model, init, free, fixed, solver_name, strategy, max_steps, rtol, atol, loss, delta, ordered, eta_range, n_grid, progress, t0, accumulate=None, devices=None, scan_size=128):
    if callable(problem):  # a builder (see fit)
        problem = problem()
    if free is not None and model in diffenv.MODELS:
        # Fix (fitting tests): parameters neither free nor fixed are held at their start values
        # (``init``, else DEFAULT_INIT). They were left out of the material, which then took the
        # class defaults (e.g. Fresnel scale 0.9, not the given init), silently ignoring ``init``.
        fixed = dict(fixed or {})
        held = [n for n in diffenv.MODELS[model].names if n not in free and n not in fixed]
        for n in held:
            v = (init or {}).get(n, DEFAULT_INIT[n])
            check_in_bounds(n, v, "init")
            fixed[n] = v
    space = ParamSpace.build(model, free=free, fixed=fixed, ordered=ordered)
    theta = space.init_theta(init)
    solver = make_solver(solver_name, rtol, atol)
    if loss != "l2" and solver_name != "bfgs":
        raise InputError(f"loss {loss!r} needs a minimiser: use solver 'bfgs'", field="loss")
    if accumulate is None:
        accumulate = solver_name == "lm" and loss == "l2"
    elif accumulate:
        check_solver_for_normal(solver_name, loss)
    ndev = _device_count(devices, len(problem.scenes)) if accumulate else 1
    views = stack_views(problem, ndev) if accumulate else None
    if accumulate and space.size:
        # The stacked views hold their own copy of every geometry pass; drop the per-view ones
        # (nothing below needs them) so that a many-view fit does not keep both. (With nothing
        # to fit, the report's residual evaluation still uses them.)
        problem = dataclasses.replace(problem, passes=None)
    recorder = _Recorder(space, progress)
    log: list[str] = []
    if accumulate:
        log.append(f"normal equations accumulated per view ({len(problem.scenes)} view(s), {len(views.groups)} group(s), {ndev} device(s))")
    stage_state = {"theta": theta}

    def run():
        th = theta
        eta_free = "eta" in space.free or space.ordered
        if strategy == "scan" and eta_free:
            th = _global_scan(problem, space, th, make_solver("lm", rtol, atol), max_steps, recorder, log, eta_range, n_grid, views, scan_size)
            stage_state["theta"] = th
        if space.size == 0:
            return th, None
        th, sol = _local(problem, space, th, solver, max_steps, loss, delta, recorder, views, None, jnp.asarray(rtol), jnp.asarray(atol))
        log.append(f"joint {solver_name} solve of {list(space.free)}: {_num_steps(sol)} steps, {sol.result == optx.RESULTS.successful and 'converged' or 'stopped'}")
        return th, sol

    def stop():
        recorder.stopped = True

    value, interrupted = _interruptible(run, stop)
    if _CURRENT[0] is recorder:
        _CURRENT[0] = None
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
            c, _, H_u = _normal_at(views, z, space.fixed_arrays(), space)
            rss = 2.0 * float(c)
        normal = (rss, _normal_in_flat(space, z, H_u))
    stderr, corr, flags, cond, rank, rss = uncertainty(problem, space, theta, normal=normal)
    n = problem.num_residuals
    if sol is None:
        result_msg = "interrupted" if interrupted else "nothing to fit"
    else:
        result_msg = "successful" if sol.result == optx.RESULTS.successful else optx.RESULTS[sol.result] if hasattr(optx.RESULTS, "__getitem__") else str(sol.result)
    return FitResult(
        model=model,
        params=space.material(theta),
        stderr=stderr,
        correlation=corr,
        labels=space.labels(),
        cost=0.5 * rss,
        rmse=math.sqrt(rss / max(n, 1)),
        steps=_num_steps(sol) if sol is not None else 0,
        seconds=time.perf_counter() - t0,
        result=str(result_msg),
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


def _coarse_to_fine(problem, model, schedule, fixed, ordered, common):
    """Fit at each downsampling factor of ``schedule`` in turn, each from the previous result."""
    log, res = [], None
    for i, factor in enumerate(schedule):
        kw = dict(common)
        if res is not None:
            kw["init"] = {k: v for k, v in res.params_dict.items() if k not in (fixed or {})}
            kw["strategy"] = "local"
        level = problem.downsample(factor)
        res = _fit_one(level, model, fixed=fixed, ordered=ordered, **kw)
        H, W = level.scenes[0].camera.height, level.scenes[0].camera.width
        log.append(f"level {i + 1}/{len(schedule)}: {W}x{H} (1/{factor}), {res.steps} steps, rmse {res.rmse:.3g}")
        if res.interrupted:
            break
    res.strategy[:0] = log[:-1]
    res.strategy.append(log[-1])
    return res


def fit(
    scenes,
    targets,
    model: str | None = None,
    init: dict | None = None,
    free=None,
    fixed: dict | None = None,
    masks=None,
    *,
    solver: str | None = None,
    strategy: str = "scan",
    ordered: bool = False,
    loss: str = "l2",
    loss_scale: float = 0.05,
    max_steps: int = 200,
    rtol: float | None = None,
    atol: float | None = None,
    eta_range: tuple[float, float] = (0.4, 0.99),
    n_grid: int = 60,
    progress=None,
    accumulate: bool | None = None,
    devices: int | None = None,
    scan_size: int = 128,
    preset: str | None = None,
) -> FitResult:
    """Recover material parameters from target images.

    Args:
        scenes: one :class:`diffenv.Scene` per view, or a single scene for one (or every) view.
        targets: matching images ``(H, W, 3)`` (floats, same value convention as the cube map).
        model: the shading model; ``None`` takes the scenes' model; ``"auto"`` fits glass,
            fresnel and dispersion and keeps the one with the lowest BIC (see ``selection``).
        init: start values by material name (defaults: eta 0.72, bias 0.1, scale 1, power 2, ...).
            Must lie inside the bounds of :mod:`fitting.params`.
        free: names to fit (default: every parameter of the model not in ``fixed``).
        fixed: ``{name: value}`` held fixed.
        masks: per view ``(H, W)`` or ``(H, W, 1)`` weights (1 fits, 0 ignores).
        solver: ``"lm"`` (default, or the preset's), ``"gn"``, ``"dogleg"``, or ``"bfgs"`` (minimiser).
        strategy: ``"scan"`` (global eta scan then a joint solve; the default) or ``"local"``.
        ordered: parametrise dispersion as ``eta_r >= eta_g >= eta_b`` (base and spread).
        loss: ``"l2"``; ``"huber"`` or ``"cauchy"`` (robust, with ``solver="bfgs"``) at ``loss_scale``.
        max_steps, rtol, atol: solver controls; the tolerances default to 1e-8 and 1e-10 in
            float64 and 1e-5 and 1e-7 in float32 (where 1e-8 is below the rounding of the cost,
            so a solve would never meet it and ran to ``max_steps``). eta_range, n_grid: the scan grid.
        scan_size: the global strategy's scans run on the views box-filtered down by an integer
            factor to about this many pixels across (the joint solve uses full resolution).
        preset: ``"fast"``, ``"balanced"`` or ``"accurate"`` (:mod:`diffenv.presets`): renders the
            scenes with the preset's filter, edges, samples per pixel, cube-map size and dtype,
            and fits coarse to fine by its ``schedule`` (each level starts from the previous
            one's result; levels after the first solve locally); ``solver`` defaults to its.
        progress: ``callable(evaluation, cost)`` called after each residual evaluation.
        accumulate: solve on normal equations accumulated view by view (``fitting.normal``):
            memory of one view's Jacobian, time linear in the views. ``None`` (default) uses it
            whenever it applies (``solver="lm"`` with the l2 loss); ``False`` runs optimistix's
            ``LevenbergMarquardt`` on the full residual vector instead.
        devices: with ``accumulate``, split the views over this many JAX devices
            (``jax.shard_map``; default: all local devices when there are two or more views).

    Returns:
        :class:`FitResult`. Ctrl-C during the fit returns the best parameters evaluated so far with
        ``interrupted=True``.
    """
    t0 = time.perf_counter()
    if strategy not in ("scan", "local"):
        raise InputError(f"expected 'scan' or 'local', got {strategy!r}", field="strategy")
    if loss not in LOSSES:
        raise InputError(f"expected one of {list(LOSSES)}, got {loss!r}", field="loss")
    scene_list = [scenes] if isinstance(scenes, diffenv.Scene) else list(scenes)
    schedule = (1,)
    wide = jnp.result_type(float) == jnp.float64
    if preset is not None:
        p = diffenv.get_preset(preset)
        scene_list = [diffenv.apply_preset(s, p) for s in scene_list]
        solver = solver or p.solver
        schedule = p.schedule
    solver = solver or "lm"
    # The scenes' float type sets the attainable accuracy (a float32 preset under x64 included).
    wide = wide and all(s.camera.basis.dtype == jnp.float64 for s in scene_list)
    rtol = (1e-8 if wide else 1e-5) if rtol is None else rtol
    atol = (1e-10 if wide else 1e-7) if atol is None else atol
    if solver not in SOLVERS:
        raise InputError(f"unknown solver {solver!r}; expected one of {list(SOLVERS)}", field="solver")
    model = model or scene_list[0].model
    common = dict(
        init=init, free=free, solver_name=solver, strategy=strategy, max_steps=max_steps, rtol=rtol, atol=atol,
        loss=loss, delta=loss_scale, eta_range=eta_range, n_grid=n_grid, progress=progress, t0=t0,
        accumulate=accumulate, devices=devices, scan_size=scan_size,
    )
    if model != "auto":
        if len(schedule) == 1:
            # A builder, not a Problem: no frame above _fit_one then holds the per-view passes,
            # which _fit_one drops once it has stacked them (a many-view fit keeps one copy).
            build = lambda: Problem.build(scene_list, targets, masks, model=model)  # noqa: E731
            return _fit_one(build, model, fixed=fixed, ordered=ordered, **common)
        return _coarse_to_fine(Problem.build(scene_list, targets, masks, model=model), model, schedule, fixed, ordered, common)
    results, table = {}, {}
    for m in AUTO_MODELS:
        names = diffenv.MODELS[m].names
        problem = Problem.build(scene_list, targets, masks, model=m)
        mi = {k: v for k, v in (init or {}).items() if k in names}
        if m != "dispersion" and "eta" in mi:
            mi["eta"] = float(np.mean(mi["eta"]))
        mf = {k: v for k, v in (fixed or {}).items() if k in names}
        res = _fit_one(problem, m, fixed=mf, ordered=ordered and m == "dispersion", **{**common, "init": mi, "free": None})
        n = res.num_residuals
        k = len(res.labels)
        # Floor the RSS at a float64 round-off level so noise-free data does not give -inf.
        rss = max(2 * res.cost, n * 1e-16)
        bic = n * math.log(rss / n) + k * math.log(n)
        results[m] = res
        table[m] = {"cost": res.cost, "rmse": res.rmse, "num_params": k, "bic": bic}
    best = min(table, key=lambda m: table[m]["bic"])
    order = sorted(table, key=lambda m: table[m]["bic"])
    reason = f"{best} has the lowest BIC ({table[best]['bic']:.1f}); " + ", ".join(
        f"{m}: {table[m]['bic']:.1f} (rmse {table[m]['rmse']:.3g}, {table[m]['num_params']} parameters)" for m in order if m != best
    )
    out = results[best]
    out = dataclasses.replace(out, selection={"chosen": best, "reason": reason, "candidates": table}, seconds=time.perf_counter() - t0)
    out.strategy.append("model selection: " + reason)
    return out
