"""Gradient checks for diffenv.render: every model, against per-pixel central finite differences.

Scene: a unit sphere seen by an 11x11 camera (the centre pixel looks at normal incidence) in a
smooth cube map (a low-order polynomial of the direction, ``CubeMap.from_faces`` at 8x8) with
seamless bilinear filtering. A render is still only piecewise smooth in its parameters: kinks at
texel centres (bilinear weights), seams, the TIR onset, the Fresnel clamp, and value jumps at
silhouettes. Pixels whose one-sided FDs disagree (a kink or jump within one FD step) are
excluded and counted; at most 5% may be excluded, so a systematic error cannot hide there.

Compilation dominates the cost: each model has one render function of
``(params, faces, center, radius, eye)``, and every check of that model uses one compiled
JVP/VJP/FD computation with the same number of tangents.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    _FAST_COMPILE,
    FD64_RENDER,
    _derivs,
    _out_dtype,
    _out_size,
    _stack_tangents,
    assert_close,
    assert_finite,
    assert_zero,
    cast_tree,
    check_f32_against_f64,
    smooth_cubemap,
)
from jax.flatten_util import ravel_pytree

import diffenv as de

SIZE = 11
# Not (0, 0.4, 3.2): its dyadic ratio 0.4/3.2 puts the centre pixel's reflection exactly on a
# texel-centre row (a kink at the base point itself).
EYE = np.array([0.013, 0.37, 3.2])
CAMERA = de.Camera.look_at(EYE, (0.0, 0.0, 0.0), fov_y=45.0, width=SIZE, height=SIZE)
ENV = smooth_cubemap(8)
SPHERE = de.Sphere((0.0, 0.0, 0.0), 1.0)
LIGHTS = (de.Light((0.3, 1.0, 0.5), (1.0, 0.9, 0.8)), de.Light((2.0, 3.0, 4.0), (0.5, 0.5, 0.6), "point"))
CENTER = np.zeros(3)
RADIUS = np.asarray(1.0)

PARAMS = {
    "skybox": de.Skybox(),
    "mirror": de.Mirror(),
    "glossy": de.Glossy(0.6, (0.05, 0.04, 0.03), (0.5, 0.4, 0.3), (0.3, 0.35, 0.4), 20.0),
    "glass": de.Glass(0.667),
    "fresnel": de.Fresnel(0.667, 0.1, 0.8, 2.0),
    "dispersion": de.Dispersion((0.65, 0.667, 0.69), 0.1, 0.8, 2.0),
}
# Inputs checked one axis at a time: the model's parameters (mirror: the sphere centre and radius).
BASIS = {"skybox": (), "mirror": (2, 3), "glossy": (0,), "glass": (0,), "fresnel": (0, 3), "dispersion": (0,)}
N_RANDOM = 3  # random directions over params, texels, centre and radius


BACK_CAMERA = de.Camera.look_at(EYE * [1, 1, -1], (0.0, 0.0, 0.0), fov_y=45.0, width=SIZE, height=SIZE)  # looks along +z


@functools.lru_cache(maxsize=None)
def render_fn(model, interfaces=1, filter="bilinear", lod=None, tir="reflect", exit="transmit", edges="seamless", back=False):
    """``render`` as a function of ``(params, faces, center, radius, eye)``; one object per variant.

    The geometry pass runs inside (so the sphere parameters are differentiable). The scene is
    cast to the dtype of ``faces`` (float32 checks).
    """
    scene = de.Scene(
        BACK_CAMERA if back else CAMERA,
        SPHERE,
        ENV,
        model=model,
        filter=filter,
        edges=edges,
        tir=tir,
        interfaces=interfaces,
        exit=exit,
        lod=lod,
        lights=LIGHTS,
    )

    def f(params, faces, center, radius, eye):
        s = cast_tree(scene, faces.dtype)
        s = eqx.tree_at(lambda s: (s.camera.eye, s.envmap.faces, s.geometry.center, s.geometry.radius), s, (eye, faces, center, radius))
        return de.render(s, params)

    return f


def default_args(model, params=None, dtype=jnp.float64):
    p = PARAMS[model] if params is None else params
    return (cast_tree(p, dtype), ENV.faces.astype(dtype), jnp.asarray(CENTER, dtype), jnp.asarray(RADIUS, dtype), jnp.asarray(EYE, dtype))


def tangents_for(args, basis, seed=0, n_random=N_RANDOM, argnums=(0, 1, 2, 3), length_scale=1.0):
    """Unit axes of the inputs ``basis`` plus random unit directions over ``argnums`` (flattened).

    The entries of lengths (sphere centre and radius, inputs 2 and 3) are multiplied by
    ``length_scale``, so that FD steps stay relative to the scene's size."""
    flat, unravel = ravel_pytree(args)

    def coords(nums):
        m = ravel_pytree(
            tuple(jax.tree_util.tree_map(lambda a, i=i: jnp.full(jnp.shape(a), float(i in nums)), x) for i, x in enumerate(args))
        )[0]
        return np.flatnonzero(np.asarray(m) > 0)

    dirs, labels = [], []
    for j, i in enumerate(coords(basis)):
        v = np.zeros(flat.size)
        v[i] = 1.0
        dirs.append(v)
        labels.append(f"axis {j}")
    rng = np.random.default_rng(seed)
    idx = coords(argnums)
    for k in range(n_random):
        v = np.zeros(flat.size)
        v[idx] = rng.standard_normal(idx.size)
        dirs.append(v / np.linalg.norm(v))
        labels.append(f"random direction {k}")
    lengths = coords((2, 3))
    for v in dirs:
        v[lengths] *= length_scale
    return dirs, labels, unravel, flat.dtype


def run_derivs(f, args, basis, seed=0, argnums=(0, 1, 2, 3), eps=FD64_RENDER["eps"], length_scale=1.0, u=None):
    """One compiled call: value, VJP of a cotangent ``u`` (default: random normal), and
    JVP/central/forward/backward FDs along every tangent of :func:`tangents_for`."""
    dirs, labels, unravel, dtype = tangents_for(args, basis, seed, argnums=argnums, length_scale=length_scale)
    if u is None:
        u = np.random.default_rng(seed + 100).standard_normal(_out_size(f, args))
    y, pulled, (jv, fd, fwd, bwd) = _derivs(f, args, _stack_tangents(unravel, dirs, dtype), jnp.asarray(u, _out_dtype(f, args)), eps, True)
    return dict(
        y=y,
        pulled=pulled,
        jv=np.asarray(jv, np.float64),
        fd=np.asarray(fd, np.float64),
        fwd=np.asarray(fwd, np.float64),
        bwd=np.asarray(bwd, np.float64),
        u=u,
        dirs=dirs,
        labels=labels,
    )


def check_render_grads(
    f,
    args,
    *,
    basis,
    name,
    seed=0,
    kink=1e-4,
    max_excluded=0.05,
    rtol=FD64_RENDER["rtol"],
    atol=FD64_RENDER["atol"],
    eps=FD64_RENDER["eps"],
    length_scale=1.0,
):
    """Per-pixel JVP vs central FD, excluding pixels whose one-sided FDs disagree by more than
    ``kink*(1 + |FD|)`` (a kink or jump within one step: a smooth pixel's one-sided FDs differ by
    eps*|f''| <~ 5e-5 here, a texel-centre kink by the jump of the slope, 1e-3 .. 1); the VJP
    against the JVP by duality (``u . Jv == (u^T J) . v``, exact up to rounding) and against
    ``u . FD``, with ``u`` zero on the pixel channels excluded for any tangent."""
    r = run_derivs(f, args, basis, seed=seed, eps=eps, length_scale=length_scale)
    assert_finite((r["y"], r["pulled"], r["jv"]), f"{name}: value/VJP/JVP")
    excluded, smooth_all = [], np.ones(r["u"].shape, bool)
    for k, label in enumerate(r["labels"]):
        jv, fd, fwd, bwd = r["jv"][k], r["fd"][k], r["fwd"][k], r["bwd"][k]
        smooth = np.abs(fwd - bwd) <= kink * (1 + np.abs(fd))
        frac = 1 - smooth.mean()
        excluded.append(frac)
        assert frac <= max_excluded, (
            f"{name} ({label}): {int((~smooth).sum())} of {smooth.size} pixel channels ({frac:.1%}) have disagreeing one-sided FDs; "
            f"threshold {max_excluded:.0%} (max |fwd - bwd| = {np.max(np.abs(fwd - bwd)):.3e})"
        )
        assert_close(
            jv[smooth], fd[smooth], rtol=rtol, atol=atol, what=f"{name}: JVP vs central FD per pixel ({label}, {frac:.1%} excluded)"
        )
        smooth_all &= smooth
    # The reverse-mode checks use a cotangent that is zero on every excluded pixel channel: there
    # the render jumps or kinks within one FD step, and its derivative can be dominated by
    # rounding (pow(x, 1e-4) at a base x ~ 1e-16 left by the rounding of 1 + dot(N, I) at
    # normal incidence has x-derivative ~1e12), so neither duality, exact only up to rounding
    # times the condition number, nor the FD can be held to a tight tolerance there. One more
    # run of the same compiled computation (only the cotangent changes).
    if not smooth_all.all():
        r = dict(
            r,
            u=r["u"] * smooth_all,
            pulled=run_derivs(f, args, basis, seed=seed, eps=eps, length_scale=length_scale, u=r["u"] * smooth_all)["pulled"],
        )
    ct = np.asarray(ravel_pytree(r["pulled"])[0], np.float64)
    for k, (v, label) in enumerate(zip(r["dirs"], r["labels"], strict=True)):
        jv, fd = r["jv"][k], r["fd"][k]
        rev, dual = float(ct @ v), float(r["u"] @ jv)
        scale = float(np.linalg.norm(r["u"]) * np.linalg.norm(jv))
        assert_close(rev, dual, rtol=1e-9, atol=1e-12 * max(scale, 1.0), what=f"{name}: VJP vs JVP duality ({label})")
        ref = float(r["u"] @ fd)
        assert_close(
            rev,
            ref,
            rtol=rtol,
            atol=atol + rtol * float(np.linalg.norm(r["u"]) * np.linalg.norm(fd)),
            what=f"{name}: VJP vs central FD over the smooth pixels ({label})",
        )
    return r, excluded


def derivs_finite(f, args, basis, name, seed=0):
    """Value, JVPs and the VJP are finite (shares the compiled computation of the FD checks)."""
    r = run_derivs(f, args, basis, seed=seed)
    assert_finite((r["y"], r["pulled"], r["jv"]), f"{name}: value/VJP/JVP")
    return r


# -- every model, FD-checked -------------------------------------------------------------------
# The default run keeps fresnel (the reflection and the refraction blended: the mirror's and the
# glass's derivatives are its two terms) and glossy (Phong); dispersion compiles the three
# per-channel refractions (~15 s on 2 cores), and skybox, mirror and glass repeat parts of fresnel:
# they run with -m slow.
_DEFAULT_FD_MODELS = ("fresnel", "glossy")


@pytest.mark.parametrize("model", [m if m in _DEFAULT_FD_MODELS else pytest.param(m, marks=pytest.mark.slow) for m in PARAMS])
def test_render_grads_match_fd(model):
    """Each model: each parameter on its own (eta, each RGB eta, bias, scale, power, w, the Phong
    terms; mirror: sphere centre and radius) plus random directions over parameters, texels,
    sphere centre and radius."""
    check_render_grads(render_fn(model), default_args(model), basis=BASIS[model], name=f"render[{model}]")


# fresnel blends glass's TIR colour into its weight: glass and dispersion run with -m slow.
_SLOW = pytest.mark.slow


@pytest.mark.parametrize("model", [pytest.param("glass", marks=_SLOW), "fresnel", pytest.param("dispersion", marks=_SLOW)])
def test_render_tir_onset_each_side(model):
    """eta = 1.35 from outside (a denser outer medium): pixels past the critical angle undergo
    TIR and take the reflected colour. TIR onset pixels are the only ones excluded; on both sides
    the derivative matches the FD."""
    params = {
        "glass": de.Glass(1.35),
        "fresnel": de.Fresnel(1.35, 0.1, 0.8, 2.0),
        "dispersion": de.Dispersion((1.3, 1.35, 1.4), 0.1, 0.8, 2.0),
    }[model]
    f = render_fn(model)
    args = default_args(model, params)
    # TIR really happens on part of the sphere (else this would test nothing new): the unit
    # sphere's hits in numpy, k = 1 - eta^2 (1 - d^2) < 0.
    o, d = (np.asarray(x).reshape(-1, 3) for x in CAMERA.rays())
    b = np.sum(o * d, -1)
    disc = b * b - (np.sum(o * o, -1) - 1.0)
    hit = disc > 0
    p = o + (-b - np.sqrt(np.maximum(disc, 0)))[:, None] * d
    cos = np.sum(p * d, -1)
    tir = hit & (1 - 1.35**2 * (1 - cos**2) < 0)
    assert 0.05 < tir[hit].mean() < 0.95, f"TIR fraction {tir[hit].mean():.2f}"
    check_render_grads(f, args, basis=BASIS[model], name=f"render[{model}] with TIR")


def test_render_fresnel_clamp_saturated_pixels():
    """bias + scale*pow(...) above 1 near the silhouette: those pixels have zero derivative in
    bias/scale/power (the clamp), the rest the FD one; kink pixels are the only ones excluded."""
    f = render_fn("fresnel")
    args = default_args("fresnel", de.Fresnel(0.667, 0.3, 2.5, 2.0))
    r, _ = check_render_grads(f, args, basis=BASIS["fresnel"], name="render[fresnel] with a saturated clamp")
    # Fully saturated (w = 1 everywhere on the sphere): d/d(bias, scale, power) is exactly 0.
    r = derivs_finite(f, default_args("fresnel", de.Fresnel(0.667, 2.0, 1.0, 2.0)), BASIS["fresnel"], "saturated fresnel")
    assert_zero(r["jv"][1:4], "render[fresnel] d/d(bias, scale, power) with w clamped to 1 everywhere")


@pytest.mark.parametrize("power", [1e-4, 200.0])
def test_render_fresnel_extreme_power(power):
    """power 1e-4 and 200, with the centre pixel at (near) normal incidence: finite and FD-correct."""
    f = render_fn("fresnel")
    check_render_grads(
        f, default_args("fresnel", de.Fresnel(0.667, 0.1, 0.8, power)), basis=BASIS["fresnel"], name=f"render[fresnel] power={power}"
    )


@pytest.mark.parametrize("eta", [1e-3, 1.0, 10.0])
def test_render_glass_extreme_eta_is_finite(eta):
    """eta 1e-3 (rays bend onto the normal), exactly 1 (no bending) and 10 (TIR almost everywhere)."""
    f = render_fn("glass")
    r = derivs_finite(f, default_args("glass", de.Glass(eta)), BASIS["glass"], f"render[glass] eta={eta}")
    if eta == 1.0:
        # eta = 1: the refracted ray is the view ray, so glass shows exactly the background.
        sky = derivs_finite(render_fn("skybox"), default_args("skybox"), BASIS["skybox"], "skybox")["y"]
        assert_close(r["y"], sky, rtol=0, atol=1e-12, what="glass with eta = 1 equals the skybox")


@pytest.mark.parametrize("scale", [1e-3, 1e3])
def test_render_scene_scale(scale):
    """The same scene at 1e-3 and 1e3 units: the same image, FD-correct derivatives in the material
    and (scaled by 1/scale) in the sphere radius."""
    f = render_fn("fresnel")
    p, faces, c, rad, eye = default_args("fresnel")
    args = (p, faces, c * scale, rad * scale, eye * scale)
    y0 = f(*default_args("fresnel"))
    # Steps in the centre and radius are relative to the scene (length_scale): 1e-6 of it.
    r, _ = check_render_grads(f, args, basis=BASIS["fresnel"], name=f"render[fresnel] at scale {scale}", length_scale=scale)
    assert_close(r["y"], y0, rtol=0, atol=1e-9, what=f"render at scale {scale} vs scale 1")
    # d/dradius at scale s is (d/dradius at scale 1) / s: along the scaled radius axis, equal.
    r1 = run_derivs(f, default_args("fresnel"), BASIS["fresnel"])
    k = 4  # the radius axis follows the 4 Fresnel parameters
    assert_close(r["jv"][k], r1["jv"][k], rtol=1e-6, atol=1e-8, what=f"d render/d radius at scale {scale}, times the scale")


@pytest.mark.slow  # jacfwd == jacrev, 3 channels; dispersion eta derivatives stay in the default run (test_fast_path)
def test_render_dispersion_jacobian_forward_equals_reverse():
    """The full Jacobian with respect to the 6 dispersion parameters (eta RGB, bias, scale, power):
    jax.jacfwd == the stacked JVPs along the 6 axes == jax.jacrev, and all finite."""
    f = render_fn("dispersion")
    _, faces, c, rad, eye = default_args("dispersion")

    def g(theta):
        p = de.Dispersion(theta[:3], theta[3], theta[4], theta[5])
        return f(p, faces, c, rad, eye)

    theta = jnp.asarray([0.65, 0.667, 0.69, 0.1, 0.8, 2.0])
    jf, jr = jax.jit(lambda th: (jax.jacfwd(g)(th), jax.jacrev(g)(th)), compiler_options=_FAST_COMPILE)(theta)
    assert jf.shape == (SIZE, SIZE, 3, 6)
    assert_finite((jf, jr), "dispersion Jacobians")
    # The stacked JVPs come from the FD check's compiled computation: axis i of the params.
    r = run_derivs(f, default_args("dispersion"), BASIS["dispersion"])
    stacked = np.stack([r["jv"][i].reshape(SIZE, SIZE, 3) for i in range(6)], axis=-1)
    assert_close(jf, stacked, rtol=1e-12, atol=1e-14, what="jacfwd vs stacked JVPs")
    assert_close(jr, jf, rtol=1e-10, atol=1e-13, what="jacrev vs jacfwd")
    # Each channel's eta moves only its own channel of the refraction.
    for c_ in range(3):
        other = [i for i in range(3) if i != c_]
        assert_zero(np.asarray(jf)[..., other, c_], f"d (other channels) / d eta[{c_}]")


# -- variants: two interfaces, trilinear, TIR policy, float32 ----------------------------------
VARIANTS = [
    # Each variant is one more compilation (the two-interface trace ~ 30 s): under the slow marker.
    pytest.param("fresnel", dict(interfaces=2, exit="fresnel"), id="fresnel-2-interfaces", marks=pytest.mark.slow),
    pytest.param("glass", dict(filter="trilinear", lod=0.7), id="glass-trilinear-lod", marks=pytest.mark.slow),
    pytest.param("glass", dict(interfaces=2), id="glass-2-interfaces", marks=pytest.mark.slow),
    pytest.param("dispersion", dict(interfaces=2), id="dispersion-2-interfaces", marks=pytest.mark.slow),
    pytest.param("fresnel", dict(filter="trilinear", lod=1.3, edges="clamp"), id="fresnel-trilinear-clamp", marks=pytest.mark.slow),
    pytest.param("glass", dict(tir="black"), id="glass-tir-black", marks=pytest.mark.slow),
    pytest.param("mirror", dict(edges="clamp"), id="mirror-clamp", marks=pytest.mark.slow),
]


@pytest.mark.parametrize("model,options", VARIANTS)
def test_render_variant_grads_match_fd(model, options):
    params = de.Glass(1.3) if options.get("tir") == "black" else None
    check_render_grads(render_fn(model, **options), default_args(model, params), basis=BASIS[model], name=f"render[{model}, {options}]")


@pytest.mark.parametrize(
    "model",
    [
        "fresnel",
        pytest.param("glossy", marks=pytest.mark.slow),
        pytest.param("dispersion", marks=pytest.mark.slow),
        pytest.param("mirror", marks=pytest.mark.slow),
    ],
)
def test_render_float32_matches_float64(model):
    """float32 renders and their JVP/VJP agree with float64 ones (and are finite)."""
    f = render_fn(model)
    k = len(tangents_for(default_args(model), BASIS[model])[0])  # share the float64 compilation
    check_f32_against_f64(f, default_args(model), name=f"render[{model}] float32", rtol=2e-3, atol=2e-3, k=k)


@pytest.mark.parametrize("power", [200.0, 1e4])
def test_render_fresnel_float32_large_power_vjp_is_finite(power):
    """Regression (found by benchmarks/stability.py): in float32, power 200 made the VJP NaN on
    missed pixels of a camera looking along +z: their placeholder normal +z gives 1 + dot(N, I)
    near 2 and pow = inf (0 * inf behind the final where). Value, JVPs and VJP must be finite."""
    f = render_fn("fresnel", back=True)
    args = default_args("fresnel", de.Fresnel(0.667, 0.1, 0.8, power), dtype=jnp.float32)
    args = args[:4] + (jnp.asarray(EYE * [1, 1, -1], jnp.float32),)
    dirs, _, unravel, _ = tangents_for(default_args("fresnel"), BASIS["fresnel"])
    t = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), _stack_tangents(unravel, dirs, jnp.float64))
    u = jnp.asarray(np.random.default_rng(0).standard_normal(_out_size(f, args)), jnp.float32)
    y, pulled, (jv, *_) = _derivs(f, args, t, u, 1e-6, False)
    assert y.dtype == jnp.float32
    assert_finite((y, jv, pulled), f"render[fresnel] float32, power {power}")


def test_render_trilinear_footprint_lod_is_constant_in_derivatives(monkeypatch):
    """Documented (sampling.footprint_lod): the footprint level of detail is held constant in
    derivatives, like a GPU. So the derivative of a footprint-lod render is the FD of the render
    with each lookup's lod frozen at its value at the base point, not the FD of the render
    itself (which also sees the lod move)."""
    scene = de.Scene(CAMERA, SPHERE, ENV, model="glass", filter="trilinear", lights=LIGHTS)
    gp = de.geometry_pass(scene)
    eta0, h = 0.667, 1e-6
    _, jv = jax.jvp(lambda e: de.render(scene, de.Glass(e), gp), (jnp.asarray(eta0),), (jnp.asarray(1.0),))
    assert_finite(jv, "footprint-lod derivative")
    plain = lambda e: np.asarray(de.render(scene, de.Glass(e), gp))  # noqa: E731
    fd_moving = (plain(eta0 + h) - plain(eta0 - h)) / (2 * h)
    # Record each lookup's footprint lod at eta0, then replay it (in order) at eta0 +- h.
    original = de.sampling.footprint_lod
    recorded = []
    monkeypatch.setattr(de.sampling, "footprint_lod", lambda d, size: recorded.append(original(d, size)) or recorded[-1])
    plain(eta0)
    replay = list(recorded)

    def frozen(e):
        it = iter(replay)
        monkeypatch.setattr(de.sampling, "footprint_lod", lambda d, size: next(it))
        return plain(e)

    fd_frozen = (frozen(eta0 + h) - frozen(eta0 - h)) / (2 * h)
    assert len(replay) >= 2, "the glass model looks the cube map up at least twice (reflection, refraction)"
    assert_close(jv, fd_frozen, rtol=1e-5, atol=1e-7, what="footprint-lod JVP vs the FD with the lod frozen")
    gap = np.max(np.abs(np.asarray(jv) - fd_moving)) / np.max(np.abs(fd_moving))
    assert gap > 1e-3, f"expected the lod's own variation to show in the plain FD (relative gap {gap:.2e})"


# -- the stability sweep ----------------------------------------------------------------------
def _stability_module():
    import importlib.util
    import pathlib
    import sys

    path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "stability.py"
    spec = importlib.util.spec_from_file_location("diffenv_benchmarks_stability", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses (equinox modules) look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_stability_sweep_tiny_has_no_nan_or_inf():
    """benchmarks/stability.py at a tiny size, float32 (where NaN/Inf are likeliest): one row per
    stage (each row is one more compilation): no NaN/Inf in values, JVPs or VJPs."""
    mod = _stability_module()
    rows = mod.sweep(n=512, models=("fresnel",), modes=(("bilinear", "seamless"),), dtypes=("float32",), fd_samples=0, image=5, seed=0)
    from diffenv import kernel

    assert [r["stage"] for r in rows] == ["optics", "sampling", "render"] + (["kernel"] if kernel.active() else [])
    bad = [r for r in rows if r["nonfinite"] != 0]
    assert not bad, f"non-finite values in the sweep: {bad}"
    assert all(r["configs"] > 0 for r in rows)


@pytest.mark.slow
def test_stability_sweep_all_rows_tiny():
    """Every stage, model, mode and dtype at a tiny size, with a few FD checks."""
    mod = _stability_module()
    rows = mod.sweep(n=400, fd_samples=4, image=5, seed=1)
    bad = [r for r in rows if r["nonfinite"] != 0]
    assert not bad, f"non-finite values in the sweep: {bad}"
    for r in rows:
        if r["fd_max_rel_err"] is not None:
            assert r["fd_max_rel_err"] < 1e-4, f"AD vs FD in the sweep: {r}"
