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
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import diffenv
from diffenv import InputError

from .params import DEFAULT_INIT, ParamSpace, _check_in_bounds, ordered_eta_theta
from .problem import Problem, with_model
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
        cost = 0.5 * sum(jnp.sum(r * r) for r in res)
        jax.debug.callback(_record, cost, z)
        return res

    if isinstance(solver, optx.AbstractMinimiser):

        def scalar(z, args):
            res = residuals(z, args)
            return 0.5 * sum(jnp.sum(_robust(loss, r * r, delta)) for r in res)

        return optx.minimise(scalar, solver, z0, (problem, fixed), max_steps=max_steps, throw=False)
    return optx.least_squares(residuals, solver, z0, (problem, fixed), max_steps=max_steps, throw=False)


@eqx.filter_jit
def _sse_batch(problem, space, theta, fixed, etas):
    """Per-channel SSE for each eta in ``etas`` ``(G, 3)`` or ``(G,)``; other parameters from ``theta``."""

    def one(e):
        m = space.material_dict(theta, fixed)
        m["eta"] = e
        return problem.channel_sse(diffenv.make_params(space.model, m))

    return jax.lax.map(one, etas, batch_size=4)


@eqx.filter_jit
def _profile_batch(mirror_imgs, problem_glass, grid):
    """Cost with the Fresnel weight solved per pixel, for each common eta in ``grid``."""

    def one(g):
        total = 0.0
        for A, s, gp, t, w in zip(mirror_imgs, problem_glass.scenes, problem_glass.passes, problem_glass.targets, problem_glass.weights):
            T = diffenv.render(s, diffenv.Glass(g), gp)
            d = A - T
            e = t - T
            dd = jnp.sum(d * d, axis=-1, keepdims=True)
            wp = jnp.clip(diffenv.safe_div(jnp.sum(d * e, axis=-1, keepdims=True), dd), 0.0, 1.0)
            res = e - wp * d
            total = total + jnp.sum(w * res * res)
        return total

    return jax.lax.map(one, grid, batch_size=4)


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


def _local(problem, space, theta, solver, max_steps, loss, delta, recorder):
    if recorder.stopped:  # interrupted between stages
        raise _Stopped("fit interrupted")
    z0 = space.theta_to_z(theta)
    _CURRENT[0] = recorder
    recorder.stage = space
    sol = _solve(problem, z0, space.fixed_arrays(), space, solver, max_steps, loss, delta)
    theta = {k: np.asarray(v) for k, v in space.z_to_theta(sol.value).items()}
    return theta, sol


def _global_scan(problem, space, theta, solver, max_steps, recorder, log, eta_range, n_grid):
    """Stages 1-3 of the module docstring; returns a start for the joint local solve."""
    has_fresnel = space.model in ("fresnel", "dispersion")
    rgb = space.model == "dispersion" or np.shape(theta.get("eta", 0.0)) == (3,)
    grid = np.linspace(eta_range[0], eta_range[1], n_grid)
    h = grid[1] - grid[0]
    fixed = space.fixed_arrays()
    fresnel_free = [n for n in ("bias", "scale", "power") if n in space.free]
    # Stage 1: profile scan over a common eta (Fresnel weight solved per pixel).
    if has_fresnel and fresnel_free:
        glass = Problem(tuple(with_model(s, "glass") for s in problem.scenes), problem.passes, problem.targets, problem.weights)
        mirror_imgs = tuple(
            _render_jit(with_model(s, "mirror"), diffenv.Mirror(), gp) for s, gp in zip(problem.scenes, problem.passes)
        )
        prof = np.asarray(_profile_batch(mirror_imgs, glass, jnp.asarray(grid)))
        g0 = float(grid[int(np.argmin(prof))])
        log.append(f"profile scan over eta in [{grid[0]:.3f}, {grid[-1]:.3f}] ({n_grid} values): best common eta {g0:.4f}")
        # Stage 2: Fresnel parameters with eta held there.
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
    sse = np.asarray(_sse_batch(problem, scan_space, base, fixed, jnp.asarray(etas)))
    if rgb:
        best = grid[np.argmin(sse, axis=0)]
    else:
        best = grid[int(np.argmin(sse.sum(axis=-1)))]
    fine = np.linspace(-1.5 * h, 1.5 * h, 13)
    etas2 = best[None, :] + fine[:, None] if rgb else best + fine
    sse2 = np.asarray(_sse_batch(problem, scan_space, base, fixed, jnp.asarray(etas2)))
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


_render_jit = eqx.filter_jit(diffenv.render)


def _fit_one(problem, model, init, free, fixed, solver_name, strategy, max_steps, rtol, atol, loss, delta, ordered, eta_range, n_grid, progress, t0):
    if free is not None and model in diffenv.MODELS:
        # Fix (fitting tests): parameters neither free nor fixed are held at their start values
        # (``init``, else DEFAULT_INIT). They were left out of the material, which then took the
        # class defaults (e.g. Fresnel scale 0.9, not the given init), silently ignoring ``init``.
        fixed = dict(fixed or {})
        held = [n for n in diffenv.MODELS[model].names if n not in free and n not in fixed]
        for n in held:
            v = (init or {}).get(n, DEFAULT_INIT[n])
            _check_in_bounds(n, v, "init")
            fixed[n] = v
    space = ParamSpace.build(model, free=free, fixed=fixed, ordered=ordered)
    theta = space.init_theta(init)
    solver = make_solver(solver_name, rtol, atol)
    if loss != "l2" and solver_name != "bfgs":
        raise InputError(f"loss {loss!r} needs a minimiser: use solver 'bfgs'", field="loss")
    recorder = _Recorder(space, progress)
    log: list[str] = []
    stage_state = {"theta": theta}

    def run():
        th = theta
        eta_free = "eta" in space.free or space.ordered
        if strategy == "scan" and eta_free:
            th = _global_scan(problem, space, th, make_solver("lm", rtol, atol), max_steps, recorder, log, eta_range, n_grid)
            stage_state["theta"] = th
        if space.size == 0:
            return th, None
        th, sol = _local(problem, space, th, solver, max_steps, loss, delta, recorder)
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
    stderr, corr, flags, cond, rank, rss = uncertainty(problem, space, theta)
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


def fit(
    scenes,
    targets,
    model: str | None = None,
    init: dict | None = None,
    free=None,
    fixed: dict | None = None,
    masks=None,
    *,
    solver: str = "lm",
    strategy: str = "scan",
    ordered: bool = False,
    loss: str = "l2",
    loss_scale: float = 0.05,
    max_steps: int = 200,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    eta_range: tuple[float, float] = (0.4, 0.99),
    n_grid: int = 60,
    progress=None,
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
        solver: ``"lm"`` (default), ``"gn"``, ``"dogleg"``, or ``"bfgs"`` (minimiser).
        strategy: ``"scan"`` (global eta scan then a joint solve; the default) or ``"local"``.
        ordered: parametrise dispersion as ``eta_r >= eta_g >= eta_b`` (base and spread).
        loss: ``"l2"``; ``"huber"`` or ``"cauchy"`` (robust, with ``solver="bfgs"``) at ``loss_scale``.
        max_steps, rtol, atol: solver controls. eta_range, n_grid: the scan grid.
        progress: ``callable(evaluation, cost)`` called after each residual evaluation.

    Returns:
        :class:`FitResult`. Ctrl-C during the fit returns the best parameters evaluated so far with
        ``interrupted=True``.
    """
    t0 = time.perf_counter()
    if strategy not in ("scan", "local"):
        raise InputError(f"expected 'scan' or 'local', got {strategy!r}", field="strategy")
    if loss not in LOSSES:
        raise InputError(f"expected one of {list(LOSSES)}, got {loss!r}", field="loss")
    if solver not in SOLVERS:
        raise InputError(f"unknown solver {solver!r}; expected one of {list(SOLVERS)}", field="solver")
    scene_list = [scenes] if isinstance(scenes, diffenv.Scene) else list(scenes)
    model = model or scene_list[0].model
    common = dict(
        init=init, free=free, solver_name=solver, strategy=strategy, max_steps=max_steps, rtol=rtol, atol=atol,
        loss=loss, delta=loss_scale, eta_range=eta_range, n_grid=n_grid, progress=progress, t0=t0,
    )
    if model != "auto":
        problem = Problem.build(scene_list, targets, masks, model=model)
        return _fit_one(problem, model, fixed=fixed, ordered=ordered, **common)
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
