"""fit(): the public entry of the fitting library; it resolves its options and picks the fit to run.

One model at full resolution (:func:`fitting.single.fit_one`), a preset's coarse-to-fine schedule
(:func:`fitting.single.coarse_to_fine`), or ``model="auto"`` (:func:`fitting.selection.select_model`).
The global strategy for the rough cost in eta is described in :mod:`fitting.scan`.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp

import diffenv
from diffenv import InputError, compileopts, kernel

from .nuisance import check_names, is_nuisance, nuisance_spec
from .options import DEFAULT_ETA_RANGE, SOLVERS, FitOptions, check_loss, check_strategy, default_tolerances
from .problem import Image, Mask, Problem
from .report import FitResult
from .selection import AUTO_MODELS, auto_candidates, candidate_options, select_model
from .single import coarse_to_fine, fit_one, start_point

__all__ = ["SOLVERS", "check_start", "compile_options", "fit", "kernel_fit"]

# The geometry whose fits the kernel shades (the hits of a torus or plane found by the reference).
_KERNEL_GEOMETRY = (diffenv.Sphere, diffenv.Torus, diffenv.Plane)


def _all_floats(scenes: Sequence[diffenv.Scene]) -> set:
    """The dtypes of every floating array in ``scenes``."""
    return {x.dtype for s in scenes for x in jax.tree.leaves(s) if eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.floating)}


def kernel_fit(scenes: Sequence[diffenv.Scene], model: str, names: Sequence[str] = ()) -> bool:
    """Whether the fused CPU kernel does the per-pixel work of this fit (its renders and
    Jacobians), as :func:`diffenv.kernel.case` and :func:`fitting.normal.view_terms` decide it.

    ``names``: every parameter name the fit is given (free, init and fixed). It holds when the
    kernel is active, and for ``model`` (for ``"auto"``, each of its candidates,
    :func:`fitting.selection.auto_candidates`) every scene has no lights, a filter and model the
    kernel covers, every float array in the fit's float type (what
    :meth:`fitting.Problem.build` casts the targets to; :func:`fit` fits scenes wholly in float32
    in float32), and a sphere or no geometry, or with one interface a torus or a plane (their hits
    found by the reference, once per view). A mesh counts as not: its hit search is the
    reference's, and its cost was not measured under both options. A pose among the names (the
    nuisance parameters other than ``exposure``: they move the rays; the kernel computes their
    columns, :func:`diffenv.kernel.pose_tangents`) needs a sphere with two interfaces and a
    refracting model in every scene: the case measured under both options. Other posed fits
    compile with JAX's defaults.

    :func:`fit` compiles its programs with :data:`diffenv.compileopts.COMPILER_OPTIONS` where this
    holds (see :mod:`diffenv.compileopts` for the measurements behind the rule).
    """
    if not kernel.active():
        return False
    pose = any(is_nuisance(n) and n != "exposure" for n in names)
    dtype = jnp.result_type(float)
    runs = [(c.model, c.scenes(scenes)) for c in auto_candidates(scenes)] if model == "auto" else [(model, scenes)]
    for m, candidate_scenes in runs:
        for s in candidate_scenes:
            floats = _all_floats([s])
            # The kernel's models are the materials' classes: a dispersion is a Fresnel with an RGB eta.
            if floats != {dtype} or s.lights or not kernel.covers("fresnel" if m == "dispersion" else m, s.filter, dtype):
                return False
            if s.geometry is not None and not isinstance(s.geometry, _KERNEL_GEOMETRY):
                return False
            refracts = m in ("glass", "fresnel", "dispersion", "dielectric")
            if s.interfaces == 2 and refracts and not (s.geometry is None or isinstance(s.geometry, diffenv.Sphere)):
                return False
            if pose and not (s.interfaces == 2 and refracts and isinstance(s.geometry, diffenv.Sphere)):
                return False
    return True


def check_start(options: FitOptions) -> None:
    """Validate the parameters of ``options`` without images or rendering (what :func:`fit`
    checks before it builds anything): the names, counts, types and bounds of ``init`` and
    ``fixed``, and a start eta inside the scan's range (:func:`fitting.single.start_point`).
    With ``model="auto"`` each candidate model's share, and every name must belong to one of them.

    Raises :class:`InputError` with field ``init.NAME``, ``fixed.NAME``, ``free`` or ``model``.
    """
    if options.model != "auto":
        start_point(options)
        return
    known = set().union(*(diffenv.MODELS[m].names for m in AUTO_MODELS)) | set(options.nuisance or {})
    for what, given in (("init", options.init), ("fixed", options.fixed)):
        for k in given or {}:
            if k not in known:
                raise InputError(f"no model of 'auto' ({', '.join(AUTO_MODELS)}) has a parameter {k!r}", field=f"{what}.{k}")
    for m in AUTO_MODELS:
        start_point(candidate_options(options, m))


def compile_options(scenes: Sequence[diffenv.Scene], model: str, free=None, init=None, fixed=None):
    """The context :func:`fit` compiles its programs in: ``compileopts.applied(kernel_fit(...))``
    with every name ``free``, ``init`` and ``fixed`` give. A caller that compiles a fit's
    programs ahead of it (the command line's object masks) enters it too, so that the fit finds
    them compiled."""
    return compileopts.applied(kernel_fit(scenes, model, [*(free or ()), *(init or {}), *(fixed or {})]))


def fit(
    scenes: diffenv.Scene | Sequence[diffenv.Scene],
    targets: Image | Sequence[Image],
    model: str | None = None,
    init: dict | None = None,
    free: Sequence[str] | None = None,
    fixed: dict | None = None,
    masks: Mask | Sequence[Mask | None] | str | None = None,
    *,
    solver: str | None = None,
    strategy: str = "scan",
    ordered: bool = False,
    loss: str = "l2",
    loss_scale: float = 0.05,
    max_steps: int = 200,
    rtol: float | None = None,
    atol: float | None = None,
    sigma_tol: float = 0.01,
    eta_range: tuple[float, float] = DEFAULT_ETA_RANGE,
    n_grid: int = 60,
    progress: Callable[[int, float], object] | None = None,
    accumulate: bool | None = None,
    devices: int | None = None,
    scan_size: int = 128,
    preset: str | None = None,
    noise: float | None = None,
) -> FitResult:
    """Recover material parameters from target images.

    Args:
        scenes: one :class:`diffenv.Scene` per view, or a single scene for one (or every) view.
        targets: matching images ``(H, W, 3)`` (floats, same value convention as the cube map);
            NaN/Inf only where ``masks`` gives weight 0 (:meth:`Problem.build`).
        model: the shading model; ``None`` takes the scenes' model; ``"auto"`` fits glass,
            fresnel and dispersion and keeps the one with the lowest BIC (see ``selection``).
        init: start values by material name (defaults: eta 0.72, bias 0.1, scale 1, power 2, ...):
            a number, or one per channel for a dispersion eta. Must lie inside the bounds of
            :mod:`fitting.params`, and with ``strategy="scan"`` a start eta inside ``eta_range``
            (the scan replaces it; ``strategy="local"`` starts from it).
        free: names to fit (default: every parameter of the model not in ``fixed``); exactly
            these are fitted, the others held at their start. Besides the material's names it may
            name the nuisance parameters of :mod:`fitting.nuisance`: ``exposure`` (a gain, or
            per channel with a 3-value start) and the object's pose (``geometry.center``,
            ``geometry.radius`` of a sphere; ``geometry.center``, ``geometry.major``,
            ``geometry.minor`` of a torus; ``geometry.translation``, ``geometry.scale``,
            ``geometry.rotation`` of a mesh), which are fitted only when named; the result's
            ``nuisance`` holds their values and standard errors. ``init`` and ``fixed`` take
            them too (default start: exposure 1 and the scene's pose).
        fixed: ``{name: value}`` held fixed (a number, or 3 for eta and the Phong colours).
        masks: per view ``(H, W)``, ``(H, W, 1)`` or ``(H, W, 3)`` (averaged) weights (1 fits, 0 ignores);
            ``"object"``: only the pixels that see the object, shrunk by a margin for the pose's
            uncertainty (:mod:`fitting.masks`; for photographs, whose background is not the map).
        solver: ``"lm"`` (default, or the preset's), ``"gn"``, ``"dogleg"``, or ``"bfgs"`` (minimiser).
        strategy: ``"scan"`` (global eta scan then a joint solve; the default) or ``"local"``.
        ordered: parametrise dispersion as ``eta_r >= eta_g >= eta_b`` (base and spread).
        loss: ``"l2"``; ``"huber"`` or ``"cauchy"`` (robust, with ``solver="bfgs"``) at ``loss_scale``.
        max_steps, rtol, atol: solver controls; the tolerances default to 1e-8 and 1e-10 in
            float64 and 1e-5 and 1e-7 in float32 (where 1e-8 is below the rounding of the cost,
            so a solve would never meet it and ran to ``max_steps``). eta_range, n_grid: the scan grid.
        sigma_tol: a normal-equations solve (``accumulate``, the default) also stops once the
            predicted Gauss-Newton step is shorter than this many standard errors (the report's,
            from the residual variance): that step would move no parameter by more than
            ``sigma_tol`` times its standard error. On noisy images (photographs) the tolerances
            alone ask for digits the data do not hold, and the solve spends its steps in the
            cost's last digits (the pose-free photo fit of data/physical/sphere_photo: 37 steps
            against 7, the same values to a hundredth of their errors). 0 turns it off.
        scan_size: the global strategy's scans run on the views box-filtered down by an integer
            factor to about this many pixels across (the joint solve uses full resolution).
        preset: ``"fast"``, ``"balanced"`` or ``"accurate"`` (:mod:`diffenv.presets`): renders the
            scenes with the preset's filter, edges, samples per pixel, cube-map size and dtype,
            and fits coarse to fine by its ``schedule`` (each level starts from the previous
            one's result; levels after the first solve locally); ``solver`` defaults to its.
            Scenes wholly in float32 (the ``fast`` and ``balanced`` presets, or scenes cast so)
            are fitted in float32 even under x64: targets, parameters and the report.
        noise: the images' noise standard deviation (per channel value, the targets' units) for
            the verdict: a residual RMSE above 3 times it flags ``flags["model"]`` (the model
            does not explain the images; :mod:`fitting.verdict`). ``None`` estimates it from the
            targets (a robust high-pass estimator). The result's ``noise``, ``noise_source`` and
            ``residual_ratio`` report it.
        progress: ``callable(evaluation, cost)`` called after each residual evaluation.
        accumulate: solve on normal equations accumulated view by view (``fitting.normal``):
            memory of one view's Jacobian, time linear in the views. ``None`` (default) uses it
            whenever it applies (``solver="lm"`` with the l2 loss); ``False`` runs optimistix's
            ``LevenbergMarquardt`` on the full residual vector instead.
        devices: with ``accumulate``, split the views over this many JAX devices
            (``jax.shard_map``; default: all local devices when there are two or more views).

    Returns:
        :class:`FitResult`. Ctrl-C during the fit (or ``KeyboardInterrupt`` raised by
        ``progress``) returns the best parameter set found so far with ``interrupted=True``.

    Raises:
        InputError: bad options (field ``init.NAME``, ``fixed.NAME``, ``free``, ``model``, ``sigma_tol``,
            ``solver``, ``strategy``, ``loss``, ``eta_range``, ``n_grid``, ``noise``), checked before any
            rendering; a target or mask that does not fit its view, a mask that selects no
            pixel, or a view in which the object covers no selected pixel (``targets[i]``,
            ``masks[i]``, ``scenes[i]``; see :meth:`fitting.Problem.build`).
    """
    t0 = time.perf_counter()
    check_strategy(strategy)
    check_loss(loss)
    scene_list = [scenes] if isinstance(scenes, diffenv.Scene) else list(scenes)
    schedule = (1,)
    if preset is not None:
        p = diffenv.get_preset(preset)
        scene_list = [diffenv.apply_preset(s, p) for s in scene_list]
        solver = solver or p.solver
        schedule = p.schedule
    # The scenes' float type sets the attainable accuracy (a float32 preset under x64 included).
    wide = jnp.result_type(float) == jnp.float64 and all(s.camera.basis.dtype == jnp.float64 for s in scene_list)
    default_rtol, default_atol = default_tolerances(wide)
    model = model or scene_list[0].model
    geometry = scene_list[0].geometry
    for what, names in (("free", free or []), ("init", init or {}), ("fixed", fixed or {})):
        check_names(names, geometry, what if what == "free" else None, what)
    options = FitOptions(
        model=model,
        init=init,
        free=free,
        fixed=fixed,
        ordered=ordered,
        solver=solver or "lm",
        strategy=strategy,
        loss=loss,
        loss_scale=loss_scale,
        max_steps=max_steps,
        rtol=default_rtol if rtol is None else rtol,
        atol=default_atol if atol is None else atol,
        sigma_tol=sigma_tol,
        eta_range=eta_range,
        n_grid=n_grid,
        scan_size=scan_size,
        progress=progress,
        accumulate=accumulate,
        devices=devices,
        noise=noise,
        nuisance=nuisance_spec(geometry),
    )
    # Every parameter checked before anything is rendered (a bad start fails at once).
    check_start(options)
    # Scenes wholly in float32 (a float32 preset, or scenes cast so) under x64 are fitted in
    # float32, targets and parameters included: in float64 the kernel would refuse the mixed
    # types, and the reference would do the work in float64 (the `fast` preset's command-line fit
    # took 2.6x the default's).
    narrow = jnp.result_type(float) == jnp.float64 and _all_floats(scene_list) == {jnp.dtype(jnp.float32)}
    with (
        jax.enable_x64(False) if narrow else contextlib.nullcontext(),
        compile_options(scene_list, model, free, init, fixed),
    ):
        if model == "auto":
            return select_model(scene_list, targets, masks, options, t0)
        if len(schedule) == 1:
            # A builder, not a Problem: no frame above fit_one then holds the per-view passes,
            # which fit_one drops once it has stacked them (a many-view fit keeps one copy).
            return fit_one(lambda: Problem.build(scene_list, targets, masks, model=model), options, t0)
        return coarse_to_fine(Problem.build(scene_list, targets, masks, model=model), options, schedule, t0)
