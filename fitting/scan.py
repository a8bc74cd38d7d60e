"""The global eta scan: a start for the joint local solve when the cost is rough in eta.

Why a global strategy: the cost as a function of eta is rough (texture and cube-face seams
move under the refracted rays), so plain Levenberg-Marquardt from a random start lands in a wrong
basin about half of the time. When eta is free, ``strategy="scan"`` (:func:`fitting.fit`'s
default) runs :func:`global_scan`:

1. a *profile scan* over one common eta: for each grid value the Fresnel weight is solved for
   per pixel in closed form (the colour ``w*reflection + (1-w)*refraction`` is linear in ``w``),
   so the scan needs no guess of bias/scale/power;
2. a local solve of the Fresnel parameters with eta held at the best grid value;
3. a per-channel scan of eta with those Fresnel parameters (each channel's residual depends only
   on its own eta, so one pass over the grid scans all three channels), refined on a finer grid;

and then the fit runs

4. a joint local solve of every free parameter from there (:func:`fitting.local.local_solve`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import diffenv
from diffenv import exported

from .local import local_solve, make_solver, num_steps
from .normal import Views, stack_views, sum_over_views
from .nuisance import is_nuisance
from .options import FitOptions
from .params import ParamSpace, ordered_eta_theta
from .problem import Problem
from .progress import Recorder

__all__ = ["global_scan", "profile_batch", "sse_batch", "with_eta"]


@exported.filter_jit
def sse_batch(
    views: Views, space: ParamSpace, theta: dict, fixed: dict, etas: Float[Array, " G"] | Float[Array, "G 3"]
) -> Float[Array, "G 3"]:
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


@exported.filter_jit
def profile_batch(views: Views, grid: Float[Array, " G"]) -> Float[Array, " G"]:
    """Cost with the Fresnel weight solved per pixel, for each common eta in ``grid`` ``(G,)``.

    Per view: the mirror planes once, then for each eta the glass planes and the closed-form
    per-pixel weight ``w = clip(<d, e> / <d, d>, 0, 1)`` with ``d = mirror - glass``,
    ``e = target - glass`` (the colour is linear in ``w``; ``w = 0`` where ``d = 0``). Channel
    planes throughout.

    The mirror and glass planes are rendered with ``exit="transmit"`` (the only exit those models
    take). With ``exit="fresnel"`` the true colour is ``w A + (1 - w)(1 - v) T``, ``v`` the exit's
    Fresnel weight: no longer one weight per pixel. The scan still fits ``w A + (1 - w) T``: ``v``
    only dims the refracted picture (by ``1 - v``, near ``1 - bias`` away from grazing exits), it
    does not move it, so the eta whose refraction lines up with the target still wins, and the
    per-pixel ``w`` absorbs most of the dimming. Stages 2 and 3 and the joint solve use the real
    scene (its Fresnel exit included), so the start is refined with the exact model.
    """

    def view_cost(view):
        scene, (gp, tex, t, w) = view
        A = diffenv.render_planes(dataclasses.replace(scene, model="mirror", exit="transmit"), diffenv.Mirror(), gp, tex)
        glass = dataclasses.replace(scene, model="glass", exit="transmit")

        def one(g):
            T = diffenv.render_planes(glass, diffenv.Glass(g), gp, tex)
            d = [a - b for a, b in zip(A, T, strict=True)]
            e = [t[..., c] - T[c] for c in range(3)]
            dd = sum(x * x for x in d)
            wp = jnp.clip(diffenv.safe_div(sum(x * y for x, y in zip(d, e, strict=True)), dd), 0.0, 1.0)
            return jnp.sum(w[..., 0] * sum((y - wp * x) ** 2 for x, y in zip(d, e, strict=True)))

        return jax.lax.map(one, grid)

    return sum_over_views(view_cost, views)


def global_scan(
    problem: Problem, space: ParamSpace, theta: dict, options: FitOptions, recorder: Recorder, log: list[str], views: Views | None = None
) -> dict:
    """Stages 1-3 of the module docstring; returns natural parameters of ``space``, a start for stage 4.

    ``views`` (the fit's stacked views) selects the normal-equations path for stage 2. The eta
    grid is ``options.n_grid`` values over ``options.eta_range``. The eta scans run on the
    problem box-filtered down to about ``options.scan_size`` pixels (an integer factor) and at
    ``options.scan_spp`` samples per pixel: they only have to find the basin, which the joint
    solve at full resolution and the cameras' spp refines (measured on data/physical/sphere_glass,
    2 views of 96x96 at 4 spp: the scans' steady time 13.8 s -> 2.7 s, the same fitted eta). Appends a
    line per stage to ``log``. Raises :class:`fitting.progress.Stopped` when interrupted.
    """
    solver = make_solver("lm", options.rtol, options.atol)
    max_steps, eta_range, n_grid = options.max_steps, options.eta_range, options.n_grid
    # The Fresnel-only stage runs at full resolution: it then shares the joint solve's compiled
    # program (measured: one compile less is worth more than the cheaper coarse steps).
    full_problem = problem
    H = max(s.camera.height for s in problem.scenes)
    W = max(s.camera.width for s in problem.scenes)
    smallest = min(min(s.camera.height for s in problem.scenes), min(s.camera.width for s in problem.scenes))
    factor = max(1, min(max(H, W) // max(int(options.scan_size), 1), smallest))
    spp = max(s.camera.spp for s in problem.scenes)
    problem = problem.downsample(factor, options.scan_spp)
    if factor > 1:
        log.append(f"scans on the views downsampled {factor}x ({problem.scenes[0].camera.width}x{problem.scenes[0].camera.height})")
    if spp > options.scan_spp:
        log.append(f"scans at {options.scan_spp} spp (the cameras' {spp}: they only find the basin)")
    # Unchanged views: the fit's own stacked views serve (its per-view passes may have been dropped).
    devices = views.devices if views is not None else 1
    scan_views = views if (problem is full_problem and views is not None) else stack_views(problem, devices)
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
        prof = np.asarray(profile_batch(scan_views, jax.device_put(grid)))
        g0 = float(grid[int(np.argmin(prof))])
        log.append(f"profile scan over eta in [{grid[0]:.3f}, {grid[-1]:.3f}] ({n_grid} values): best common eta {g0:.4f}")
        # The scan's per-pixel weights are no parameters: its best parameter set is eta at g0
        # with the Fresnel start (what an interrupt from here on can keep).
        eta0 = np.full(3, g0) if rgb else np.asarray(g0)
        at_g0 = with_eta(space, theta, eta0)
        recorder.offer("profile scan", at_g0)
        # Stage 2: Fresnel parameters with eta held there.
        if views is not None:
            # One compiled solve for both stages: the joint space with eta frozen at g0.
            theta, sol = local_solve(
                full_problem,
                space,
                at_g0,
                solver,
                max_steps,
                "l2",
                1.0,
                recorder,
                views,
                fresnel_free,
                *tol,
                options.sigma_tol,
                label="Fresnel solve",
            )
            sub_theta = {n: theta[n] for n in fresnel_free}
        else:
            material_fixed = {k: v for k, v in space.fixed.items() if not is_nuisance(k)}
            sub = ParamSpace.build(space.model, free=fresnel_free, fixed={**material_fixed, "eta": eta0})
            sub_theta = {n: theta[n] for n in fresnel_free}
            sub_theta, sol = local_solve(problem, sub, sub_theta, solver, max_steps, "l2", 1.0, recorder, label="Fresnel solve")
            theta = {**at_g0, **sub_theta}
        recorder.offer("Fresnel solve", theta)
        log.append(
            "Fresnel parameters at that eta: "
            + ", ".join(f"{k} {float(v):.4g}" for k, v in sub_theta.items())
            + f" ({num_steps(sol)} steps)"
        )
    # Stage 3: per-channel (or scalar) eta scan with the other parameters fixed, then refine.
    recorder.check()  # interrupted between stages
    # The scans render the material alone, at the scene's pose and exposure 1 (fitting.nuisance):
    # the nuisance parameters keep their values through them.
    nuis = {k: v for k, v in theta.items() if is_nuisance(k)}
    base = {k: v for k, v in theta.items() if k not in ("eta", "eta_base", "eta_spread") and not is_nuisance(k)}
    scan_space = ParamSpace.build(
        space.model, free=[n for n in space.free if n in base], fixed={k: v for k, v in space.fixed.items() if not is_nuisance(k)}
    )
    etas = np.repeat(grid[:, None], 3, axis=1) if rgb else grid
    sse = _sse_grid(scan_views, scan_space, base, fixed, etas, recorder)
    done = grid[: len(sse)]  # all of it unless interrupted
    if rgb:
        best = done[np.argmin(sse, axis=0)]
    else:
        best = done[int(np.argmin(sse.sum(axis=-1)))]
    recorder.offer("eta scan", with_eta(space, {**nuis, **base}, best))
    recorder.check()  # interrupted during the coarse scan
    fine = np.linspace(-1.5 * h, 1.5 * h, SCAN_BATCH)
    etas2 = best[None, :] + fine[:, None] if rgb else best + fine
    sse2 = _sse_grid(scan_views, scan_space, base, fixed, etas2, recorder)
    if rgb:
        best = etas2[np.argmin(sse2, axis=0), np.arange(3)]
    else:
        best = float(etas2[int(np.argmin(sse2.sum(axis=-1)))])
    log.append(f"eta scan with the other parameters fixed: eta {np.round(best, 5).tolist()}")
    out = with_eta(space, {**nuis, **base}, best)
    recorder.offer("refined eta scan", out)
    return out


# The eta scans evaluate their grids SCAN_BATCH values per call of one compiled sse_batch: the
# fine grid is one batch, the coarse grid (n_grid values) a few (the last one padded).
SCAN_BATCH = 13


def _sse_grid(views: Views, space: ParamSpace, theta: dict, fixed: dict, etas: np.ndarray, recorder: Recorder) -> np.ndarray:
    """:func:`sse_batch` over ``etas`` ``(G,)`` or ``(G, 3)``, in batches of :data:`SCAN_BATCH` values.

    Every batch has the same shape (the last is padded by repeating its last value, and the
    padding is dropped), so all of them, the fine grid's included, share one compiled program;
    each value's SSE is computed on its own, so the result equals one call over the whole grid.
    Interrupted (``recorder.stopped``), it returns the SSEs of the batches done so far (at least
    one): the caller keeps that part's best and stops at its next check.
    """
    out = []
    for i in range(0, len(etas), SCAN_BATCH):
        chunk = etas[i : i + SCAN_BATCH]
        pad = SCAN_BATCH - len(chunk)
        if pad:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, axis=0)])
        out.append(np.asarray(sse_batch(views, space, theta, fixed, jax.device_put(chunk)))[: SCAN_BATCH - pad])
        if recorder.stopped:
            break
    return np.concatenate(out)


def with_eta(space: ParamSpace, theta: dict, eta) -> dict:
    """``theta`` (natural parameters of ``space``) with its eta replaced by ``eta`` (a number, or
    per channel ``(3,)``): ``eta_base``/``eta_spread`` for ordered dispersion (nearest ordered
    values, :func:`fitting.params.ordered_eta_theta`), ``eta`` broadcast to its shape otherwise,
    nothing where eta is not free."""
    out = dict(theta)
    if space.ordered:
        out.update(ordered_eta_theta(eta))
    elif "eta" in space.free:
        out["eta"] = np.array(np.broadcast_to(np.asarray(eta, dtype=float), space.shapes["eta"]))
    return out
