"""The fused CPU shading kernel (diffenv.kernel, csrc/shade.cc) against the pure-JAX reference.

The kernel performs the reference's operations in the reference's order, so in float64 the two
agree to rounding: 1e-12 on values of order 1. In float32 they can round a direction component
differently by an ulp (XLA may contract ``a*b + c`` into a fused multiply-add where the C++
compiler does not, or the other way round; the tests compile XLA with its cheap pipeline). A
lookup turns a direction error ``delta`` into a face-coordinate error of about ``delta`` and a value
error of ``delta * S * J``, with ``S`` the face size and ``J`` the largest difference between
neighbouring texels; the float32 tolerance is that bound for a few ulps.

Derivatives are the reference's by construction (the kernel's JVP rule runs the reference), so
they must agree with the reference's derivatives to rounding in both modes: that checks the
wiring (which inputs carry tangents), and the finite-difference checks of tests/test_gradients_*
then check them against the kernel's own values.
"""

import dataclasses

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import grid

import diffenv
from diffenv import kernel
from diffenv.errors import InputError
from diffenv.geometry import Hits
from diffenv.sampling import prepare

MODELS = {
    "skybox": ("skybox", lambda: diffenv.Skybox()),
    "mirror": ("mirror", lambda: diffenv.Mirror()),
    "glass": ("glass", lambda: diffenv.Glass(0.7)),
    "fresnel": ("fresnel", lambda: diffenv.Fresnel(0.7, 0.1, 0.9, 2.0)),
    "dispersion": ("fresnel", lambda: diffenv.Dispersion(jnp.array([0.64, 0.67, 0.7]), 0.05, 1.2, 3.0)),
    "dielectric": ("dielectric", lambda: diffenv.Dielectric(jnp.array([0.64, 0.67, 0.7]))),
}


def _rays(dtype, spp=2, h=24, w=37, seed=3):
    """Random unit rays ``(spp, h, w)`` with random outward normals; about half the hits arrive
    from inside (``Hits.build``), a fifth of the rays miss, and a few directions are zero."""
    r = np.random.default_rng(seed)
    d = r.standard_normal((spp, h, w, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    d[0, 0, :3] = 0.0  # zero directions: the lookups give 0
    nrm = r.standard_normal((spp, h, w, 3))
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    mask = r.uniform(size=(spp, h, w)) < 0.8
    d, nrm = jnp.asarray(d, dtype), jnp.asarray(nrm, dtype)
    hits = Hits.build(jnp.asarray(mask), jnp.ones(mask.shape, dtype), jnp.zeros_like(d), d, nrm)
    return d, hits


def _args(name, filt, edges, dtype, env):
    model, make = MODELS[name]
    p = make()
    tex = prepare(env, filt, edges)
    tex = type(tex)(tex.table.astype(dtype), tex.sizes, tex.offsets, tex.filter)
    eta = getattr(p, "eta", 1.0)
    return model, tex, (eta, getattr(p, "bias", 0.0), getattr(p, "scale", 0.0), getattr(p, "power", 1.0))


_reference = jax.jit(kernel._reference, static_argnums=0)
_kernel = jax.jit(kernel.shade_image, static_argnums=(0, 1, 2))


def _both(name, filt, edges, tir, dtype, env):
    model, tex, (eta, bias, scale, power) = _args(name, filt, edges, dtype, env)
    d, hits = _rays(dtype)
    got = _kernel(model, filt, tir, tex, d, hits, eta, bias, scale, power)
    prm = jnp.concatenate([jnp.broadcast_to(jnp.asarray(eta, dtype), (3,)), jnp.asarray([bias, scale, power], dtype)])
    cfg = (model, filt, tir, tex.sizes[0])
    ref = _reference(cfg, d, hits.normal, hits.mask, hits.inside, tex.table, (), prm)
    return np.asarray(got), np.asarray(ref), tex


def test_library_is_built_and_active():
    """``pip install`` builds the kernel; on the CPU it is what render uses by default."""
    assert kernel.library_path() is not None and kernel.available()
    assert kernel.active()


def test_mode_from_environment(monkeypatch):
    monkeypatch.delenv(kernel.ENV, raising=False)
    assert kernel.mode() == "auto" and kernel.active()
    monkeypatch.setenv(kernel.ENV, " JAX ")
    assert kernel.mode() == "jax" and not kernel.active()
    monkeypatch.setenv(kernel.ENV, "fast")
    with pytest.raises(InputError, match=r"^DIFFENV_KERNEL: expected one of \['auto', 'jax'\], got 'fast'$"):
        kernel.mode()


@grid(
    {(m, "bilinear", "reflect") for m in MODELS}
    | {("dispersion", "nearest", "reflect"), ("glass", "nearest", "black"), ("dispersion", "bilinear", "black")},
    name=list(MODELS),
    filt=["nearest", "bilinear"],
    tir=["reflect", "black"],
)
def test_float64_agrees_with_reference(name, filt, tir):
    env = diffenv.procedural_envmap(16, "checker")
    for edges in ("clamp", "seamless"):
        got, ref, _ = _both(name, filt, edges, tir, jnp.float64, env)
        assert got.shape == ref.shape == (24, 37, 3)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


@grid(
    {("dispersion", "bilinear", "checker"), ("glass", "bilinear", "ramp"), ("mirror", "nearest", "checker")},
    name=["mirror", "glass", "dispersion"],
    filt=["nearest", "bilinear"],
    kind=["ramp", "checker"],
)
def test_float32_agrees_with_reference(name, filt, kind):
    env = diffenv.procedural_envmap(16, kind)
    got, ref, tex = _both(name, filt, "seamless", "reflect", jnp.float32, env)
    assert got.dtype == ref.dtype == np.float32
    faces = np.asarray(tex.table).reshape(6, 18, 18, -1)
    jump = max(np.abs(np.diff(faces, axis=1)).max(), np.abs(np.diff(faces, axis=2)).max())
    eps = np.finfo(np.float32).eps
    err = np.abs(got - ref)
    if filt == "bilinear":
        # A few ulps of the value, plus a few ulps of direction error through the texel slope.
        assert err.max() <= 8 * eps * np.abs(ref).max() + 8 * eps * 16 * jump, err.max()
    else:
        # Nearest: equal to rounding except where a rounding moves s across a texel edge (a whole
        # texel's jump), which these rays meet at most a few times.
        assert (err > 8 * eps * np.abs(ref).max()).sum() <= 3, np.sort(err.ravel())[-5:]
    # The issue's 1e-6 holds for all but a sliver of the elements. Which ones is luck: the tests'
    # XLA pipeline does not contract a*b + c into FMAs, the kernel does, and where the compiler
    # contracts depends on its inlining (measured: 0-3 of these 2664 elements, the largest 1.2e-6).
    assert (err > 1e-6).mean() <= 2e-3


def _edge_rays(dtype, n=4000, size=16, seed=5):
    """Unit directions within two texels of the cube's edges and corners (most bilinear taps then
    read a face's border), with random hits as :func:`_rays`."""
    r = np.random.default_rng(seed)
    d = r.choice([-1.0, 1.0], size=(n, 3)) * (1.0 - r.uniform(0, 2.0 / size, size=(n, 3)))
    free = r.integers(0, 4, n)  # 0-2: that component anywhere (an edge); 3: none (a corner)
    d[free < 3, free[free < 3]] = r.uniform(-1, 1, (free < 3).sum())
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    d = d.reshape(2, 40, 50, 3)
    _, hits = _rays(dtype, spp=2, h=40, w=50, seed=seed)
    hits = dataclasses.replace(hits, normal=jnp.asarray(-d, dtype))  # hits facing the ray: reflection and refraction taps near edges too
    return jnp.asarray(d, dtype), hits


@grid(
    # The default run: each edge mode with each filter, both dtypes (the README's seamless
    # bilinear float32 among them).
    {
        ("seamless", "bilinear", "float32"),
        ("clamp", "nearest", "float64"),
        ("clamp", "bilinear", "float64"),
        ("seamless", "nearest", "float64"),
    },
    edges=["clamp", "seamless"],
    filt=["nearest", "bilinear"],
    dtype=["float32", "float64"],
)
def test_unpadded_faces_with_their_border_give_the_padded_tables_image(edges, filt, dtype):
    """The kernel reads the cube map unpadded when no texture is prepared (each texel of a tap in
    the face, or in the gathered border where the tap crosses the face's edge): the same texels,
    the same arithmetic, so the same image bit for bit as from the padded table, on rays at the
    cube's edges and corners; and the reference's JVP in the texels through either form agrees."""
    dt = jnp.dtype(dtype)
    env = diffenv.procedural_envmap(16, "checker", dtype=dt)
    d, hits = _edge_rays(dt)
    tex = prepare(env, filt, edges)
    faces = env.faces.reshape(-1, 3)
    border = diffenv.sampling.border_texels(env.faces, edges).reshape(-1, 3)
    prm = jnp.asarray([0.64, 0.67, 0.7, 0.05, 1.2, 3.0], dt)
    cfg = ("fresnel", filt, "reflect", 16)
    args = (d, hits.normal, hits.mask, hits.inside)
    padded = np.asarray(kernel._call(cfg, *args, tex.table, (), prm))
    unpadded = np.asarray(kernel._call(cfg, *args, (faces, border), (), prm))
    np.testing.assert_array_equal(unpadded, padded)
    skybox = ("skybox", filt, "reflect", 16)
    np.testing.assert_array_equal(
        np.asarray(kernel._call(skybox, *args, (faces, border), (), prm)), np.asarray(kernel._call(skybox, *args, tex.table, (), prm))
    )
    # Texel tangents take the reference's JVP, through the padded table assembled from the border.
    t_faces = jnp.asarray(np.random.default_rng(1).normal(size=env.faces.shape), dt)
    _, jv_unpadded = jax.jvp(
        lambda f: kernel._fused(cfg, *args, (f.reshape(-1, 3), diffenv.sampling.border_texels(f, edges).reshape(-1, 3)), (), prm),
        (env.faces,),
        (t_faces,),
    )
    _, jv_padded = jax.jvp(
        lambda f: kernel._fused(cfg, *args, prepare(diffenv.CubeMap(f), filt, edges).table, (), prm), (env.faces,), (t_faces,)
    )
    # The same operations in two programs: equal up to XLA's rounding of the border's weighted sums.
    tol = 1e-12 if dt == jnp.float64 else 1e-5
    np.testing.assert_allclose(np.asarray(jv_unpadded), np.asarray(jv_padded), rtol=0, atol=tol * float(np.abs(jv_padded).max()))
    assert float(np.abs(jv_padded).max()) > 0


@pytest.mark.parametrize("dtype", ["float32", pytest.param("float64", marks=pytest.mark.slow)])
def test_tiny_directions_and_one_texel_faces_take_the_per_ray_locate(dtype):
    """The tile's vectorized locate hands two cases to the per-ray one, into the tile's slots:
    directions below 1e-18 (::locate's exact power-of-two rescaling) and faces of one texel (every
    bilinear tap reads the border; a 4-texel face for comparison). Both give the reference's image (to the rounding of a bilinear
    weight: the two locates may contract a*b + c differently), from the unpadded texture (what
    render() passes) and the padded one alike. (Subnormal directions cannot be told apart here:
    XLA's CPU threads flush them to zero.)"""
    dt = jnp.dtype(dtype)
    eps = float(jnp.finfo(dt).eps)
    d, hits = _rays(dt, spp=1, h=6, w=16)
    scale = np.ones(d.shape[:-1])
    scale[0, 0, ::2] = 2.0**-70  # every other ray of the first row: tiny, in one tile row with unit ones
    tiny = d * jnp.asarray(scale[..., None], dt)
    prm = jnp.asarray([0.64, 0.67, 0.7, 0.05, 1.2, 3.0], dt)
    args = (hits.normal, hits.mask, hits.inside)
    for size in (1, 4):
        env = diffenv.procedural_envmap(size, "checker", dtype=dt)
        faces, border = env.faces.reshape(-1, 3), diffenv.sampling.border_texels(env.faces, "clamp").reshape(-1, 3)
        for filt in ("nearest", "bilinear"):
            tex = prepare(env, filt, "clamp")
            cfg = ("skybox", filt, "reflect", size)
            got = np.asarray(kernel._call(cfg, tiny, *args, (faces, border), (), prm))
            np.testing.assert_array_equal(np.asarray(kernel._call(cfg, tiny, *args, tex.table, (), prm)), got)
            ref = np.asarray(_reference(cfg, tiny, *args, tex.table, (), prm))
            np.testing.assert_array_equal(ref, np.asarray(_reference(cfg, d, *args, tex.table, (), prm)))  # the rescaling is exact
            np.testing.assert_allclose(got, ref, rtol=0, atol=8 * eps)
            fres = ("fresnel", filt, "reflect", size)  # the other models' tile path, one-texel faces included
            np.testing.assert_allclose(
                np.asarray(kernel._call(fres, d, *args, (faces, border), (), prm)),
                np.asarray(_reference(fres, d, *args, tex.table, (), prm)),
                rtol=0,
                atol=1e-6 if dt == jnp.float32 else 1e-12,
            )


@pytest.mark.parametrize("dtype", ["float32", pytest.param("float64", marks=pytest.mark.slow)])
@pytest.mark.parametrize("model", ["glass", "fresnel"])
def test_tiny_refractions_take_the_exact_rescaling_in_the_jacobian(model, dtype):
    """Rays whose direction and normal are both scaled below 1e-18 (2^-70 in float32, 2^-600 in
    float64) refract to a direction as tiny: without the power-of-two rescaling of d(s, t)/dr,
    1 / |r|^2 overflows. The tile's vectorized Jacobian hands those rays to the exact rescaling,
    and the colours and derivatives equal the reference's (jacfwd), to float32's rounding of a
    bilinear weight and slope (the tolerance, relative to the largest entry)."""
    dt = jnp.dtype(dtype)
    d, hits = _rays(dt, spp=1, h=6, w=16)
    scale = np.ones(d.shape[:-1])
    scale[0, :, ::2] = 2.0**-70 if dt == jnp.float32 else 2.0**-600  # every other ray of each row
    s = jnp.asarray(scale[..., None], dt)
    args = (d * s, hits.normal * s, hits.mask, hits.inside)
    env = diffenv.procedural_envmap(8, "studio", dtype=dt)
    tex = prepare(env, "bilinear", "clamp")
    prm = jnp.asarray([0.64, 0.67, 0.7, 0.05, 0.5, 3.0], dt)  # w = 0.55 at 1 + d = 1: both terms seen
    cfg = (model, "bilinear", "reflect", 8)
    img, J = jax.jit(lambda p: kernel._call(cfg, *args, tex.table, (), p, jacobian=True))(prm)
    R = jax.jit(jax.jacfwd(lambda p: kernel._reference(cfg, *args, tex.table, (), p)))(prm)
    ref = kernel._reference(cfg, *args, tex.table, (), prm)
    tol = 1e-5 if dt == jnp.float32 else 1e-12
    assert np.all(np.isfinite(J))
    np.testing.assert_allclose(img, ref, rtol=0, atol=tol)
    np.testing.assert_allclose(J, R, rtol=0, atol=tol * float(np.abs(R).max()))
    tiny_eta = np.asarray(J)[:, ::2][..., [0, 1, 2], [0, 1, 2]]  # d colour_c / d eta_c of the tiny rays (J: (H, W, 3, 6))
    assert np.count_nonzero(tiny_eta) > 10  # the tiny rays refract (not all in TIR or missed)


def test_the_kernel_refuses_texture_buffers_of_the_wrong_size():
    """A table or border that does not match the face size is an error from the kernel itself
    (no read out of bounds), naming what it expected."""
    env = diffenv.procedural_envmap(4, "checker")
    d, hits = _rays(jnp.float64, spp=1, h=2, w=3)
    args = (d, hits.normal, hits.mask, hits.inside)
    cfg, prm = ("mirror", "bilinear", "reflect", 4), jnp.ones(6)
    faces, border = env.faces.reshape(-1, 3), diffenv.sampling.border_texels(env.faces, "clamp").reshape(-1, 3)
    for table, want in [
        (prepare(env).table[:-1], "the table is smaller than six padded faces"),
        ((faces, border[:-1]), r"the border must be \(6 \(4 S \+ 4\), C\)"),
        ((faces[:-1], border), "with a border, the table must be the six S\\^2 faces"),
    ]:
        with pytest.raises(Exception, match=want):
            jax.block_until_ready(kernel._call(cfg, *args, table, (), prm))


def _scene(model="dispersion", spp=1, filt="bilinear", **kw):
    cam = diffenv.Camera.look_at((0.0, 0.5, 4.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 40.0, 20, 16, spp=spp)
    return diffenv.Scene(cam, diffenv.Sphere(), diffenv.procedural_envmap(8, "studio"), model, filter=filt, edges="seamless", **kw)


def _uses_kernel(fn, *args) -> bool:
    # A new function each time: JAX caches traces by function, and the mode is read while tracing.
    return any(t in str(jax.make_jaxpr(lambda *a: fn(*a))(*args)) for t in kernel.ALL_TARGETS)


def test_render_takes_the_kernel_where_it_covers_the_case(monkeypatch):
    p = diffenv.Dispersion()
    assert _uses_kernel(diffenv.render, _scene(), p)
    assert _uses_kernel(lambda s: diffenv.render_planes(s, p)[0], _scene())

    def covered(scene, params):  # shapes and dtypes are all case() looks at: no rendering
        gp, tex = jax.eval_shape(diffenv.geometry_pass, scene), jax.eval_shape(diffenv.prepare_texture, scene)
        return kernel.case(scene, diffenv.make_params(scene.model, params), gp, tex) is not None

    assert covered(_scene(), p) and covered(_scene("mirror"), diffenv.Mirror()) and covered(_scene(filt="nearest"), p)
    # Not covered: the reference runs.
    assert not covered(_scene(filt="trilinear"), p)
    assert covered(_scene(interfaces=2), p)  # two interfaces through a sphere (tests/test_kernel_interfaces.py)
    assert not covered(dataclasses.replace(_scene(interfaces=2), geometry=diffenv.Torus()), p)
    assert not covered(_scene("glossy"), diffenv.Glossy())
    monkeypatch.setenv(kernel.ENV, "jax")
    assert not covered(_scene(), p)
    assert not _uses_kernel(diffenv.render, _scene(), p)


def _render(mode, monkeypatch, scene, params):
    monkeypatch.setenv(kernel.ENV, mode)
    return np.asarray(jax.jit(lambda s, p: diffenv.render(s, p))(scene, params))


@pytest.mark.parametrize("spp", [1, 4])
def test_render_equals_reference_render(monkeypatch, spp):
    scene, p = _scene(spp=spp, tir="black"), diffenv.Dispersion()
    a, b = _render("auto", monkeypatch, scene, p), _render("jax", monkeypatch, scene, p)
    assert a.shape == (16, 20, 3)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def _derivatives(mode, monkeypatch, scene, p, w):
    """Forward and reverse derivatives of ``sum(w * render)`` in the material, the texels and the sphere."""
    monkeypatch.setenv(kernel.ENV, mode)

    def f(p, faces, centre):  # a new function per call: traces are cached by function
        s = dataclasses.replace(scene, envmap=diffenv.CubeMap(faces), geometry=diffenv.Sphere(centre, 1.0))
        return jnp.sum(w * diffenv.render(s, p))

    args = (p, scene.envmap.faces, jnp.array([0.05, -0.02, 0.1]))
    rev = jax.jit(jax.grad(f, argnums=(0, 1, 2)))(*args)
    tangents = jax.tree.map(lambda x: jnp.full_like(x, 0.3), args)
    fwd = jax.jit(lambda *a: jax.jvp(f, a, tangents)[1])(*args) if mode == "auto" else None
    return jax.tree.leaves(rev), fwd, jax.tree.leaves(tangents)


@pytest.mark.slow  # the default run keeps test_parameter_tangents_* and the FD checks of tests/test_gradients_render.py
def test_derivatives_equal_the_reference(monkeypatch):
    """Reverse mode through the kernel equals the reference's; forward mode through the kernel
    equals the reference's directional derivative <grad, t> (one compile fewer than its JVP)."""
    scene, p = _scene(spp=2), diffenv.Dispersion()
    w = jnp.asarray(np.random.default_rng(0).uniform(size=(16, 20, 3)))
    (ra, fa, tangents), (rb, _, _) = _derivatives("auto", monkeypatch, scene, p, w), _derivatives("jax", monkeypatch, scene, p, w)
    for x, y in zip(ra, rb, strict=True):
        assert np.all(np.isfinite(x))
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)
    assert any(np.abs(np.asarray(x)).max() > 1e-3 for x in ra)  # not trivially zero
    directional = sum(float(jnp.sum(g * t)) for g, t in zip(rb, tangents, strict=True))
    np.testing.assert_allclose(float(fa), directional, rtol=1e-11)


def test_vmap_over_cameras_equals_single_renders(monkeypatch):
    scene, p = _scene(), diffenv.Dispersion()
    cams = [diffenv.Camera.look_at(eye, (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 40.0, 20, 16) for eye in ((0.0, 0.5, 4.0), (0.3, 0.2, 3.5))]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *cams)

    def one(cam):
        return diffenv.render(dataclasses.replace(scene, camera=cam), p)

    monkeypatch.setenv(kernel.ENV, "auto")
    assert _uses_kernel(jax.vmap(one), stacked)
    batched = jax.jit(jax.vmap(one))(stacked)
    for i, cam in enumerate(cams):
        np.testing.assert_allclose(batched[i], jax.jit(one)(cam), rtol=0, atol=1e-12)


PARAM_SETS = {
    "random": None,
    "power near 0": (0.2, 0.6, 1e-6),
    "large power": (0.0, 1.0, 400.0),
    "scale 0": (0.3, 0.0, 2.0),
    "clamped high": (0.9, 2.0, 0.5),
}


@grid(
    {
        ("dispersion", "bilinear", "reflect"),
        ("glass", "bilinear", "black"),
        ("fresnel", "nearest", "reflect"),
        ("dielectric", "bilinear", "reflect"),
    },
    name=["glass", "fresnel", "dispersion", "dielectric"],
    filt=["nearest", "bilinear"],
    tir=["reflect", "black"],
)
def test_jacobian_equals_reference_derivatives(name, filt, tir):
    """The kernel's d colour / d params against jacfwd of the reference (float64), at random rays
    (inside and outside hits, TIR, misses, zero directions) and at the Fresnel weight's extremes;
    eta near 1 too. The tolerance is relative to the largest entry (near grazing refraction
    d T / d eta grows like 1/sqrt(k))."""
    env = diffenv.procedural_envmap(16, "checker")
    model, tex, (eta, bias, scale, power) = _args(name, filt, "seamless", jnp.float64, env)
    d, hits = _rays(jnp.float64)
    args = (d, hits.normal, hits.mask, hits.inside, tex.table)
    cfg = (model, filt, tir, tex.sizes[0])
    ref_jac = jax.jit(jax.jacfwd(lambda p: kernel._reference(cfg, *args, (), p)))
    ker_jac = jax.jit(lambda p: kernel._call(cfg, *args, (), p, jacobian=True))
    etas = [jnp.broadcast_to(jnp.asarray(eta, jnp.float64), (3,)), jnp.array([0.999, 1.0, 1.001])]
    for e in etas:
        for fresnel in PARAM_SETS.values():
            prm = jnp.concatenate([e, jnp.asarray(fresnel or (bias, scale, power), jnp.float64)])
            img, J = ker_jac(prm)
            R = ref_jac(prm)
            assert J.shape == (24, 37, 3, 6) and np.all(np.isfinite(J))
            np.testing.assert_allclose(img, kernel._reference(cfg, *args, (), prm), rtol=0, atol=1e-12)
            # The dielectric's dF/deta holds 1/sqrt(cos_t^2): next to the TIR onset a rounding of
            # cos_t^2 (eps relative to 1) is amplified to eps / cos_t^2 (measured 1e-9 at 5.7e3).
            rtol = 1e-8 if name == "dielectric" else 1e-10
            np.testing.assert_allclose(J, R, rtol=rtol, atol=1e-12 * max(1.0, float(np.abs(R).max())))


def test_parameter_tangents_take_the_kernel_jacobian(monkeypatch):
    """With a given pass and texture (as in the fits) derivatives in the parameters come from the
    kernel's Jacobian (the reference is not traced), and equal the reference's in both modes."""
    monkeypatch.setenv(kernel.ENV, "auto")
    scene, p = _scene(spp=2), diffenv.Dispersion()
    gp, tex = diffenv.geometry_pass(scene), diffenv.prepare_texture(scene)
    w = jnp.asarray(np.random.default_rng(1).uniform(size=(16, 20, 3)))

    def loss(p):
        return jnp.sum(w * diffenv.render(scene, p, gp, tex) ** 2)

    def fwd(p):
        return jax.jvp(lambda q: diffenv.render(scene, q, gp, tex), (p,), (jax.tree.map(jnp.ones_like, p),))[1]

    jaxpr = str(jax.make_jaxpr(fwd)(p))
    assert "diffenv_shade_jac" in jaxpr and "gather" not in jaxpr
    got = (jax.jit(jax.grad(loss))(p), jax.jit(fwd)(p))
    monkeypatch.setenv(kernel.ENV, "jax")
    want = (jax.jit(jax.grad(lambda q: loss(q)))(p), jax.jit(lambda q: fwd(q))(p))
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("texture", ["prepared", "none"])
def test_normal_terms_equal_the_reference_view_terms(monkeypatch, texture):
    """The fit's per-view ``(cost, g, H)`` from the kernel's one pass (float64 sums) against the
    reference's forward tangents and einsums, through a reparametrisation (``eta = 0.5 + u^2``);
    with a prepared texture, or none (``Problem`` may leave it to each render: the kernel reads
    the cube map unpadded)."""
    from fitting.normal import view_terms

    scene = _scene(spp=2)
    gp, tex = diffenv.geometry_pass(scene), diffenv.prepare_texture(scene) if texture == "prepared" else None
    target = jnp.asarray(np.random.default_rng(2).uniform(size=(16, 20, 3)))
    w = jnp.asarray(np.random.default_rng(3).uniform(0.5, 1.0, size=(16, 20, 1)))
    z = {"eta": jnp.array([0.4, 0.41, 0.42]), "bias": jnp.asarray(0.1), "scale": jnp.asarray(0.9), "power": jnp.asarray(2.0)}
    u, unravel = jax.flatten_util.ravel_pytree(z)

    def material_fn(z):
        return diffenv.Dispersion(0.5 + z["eta"] ** 2, z["bias"], z["scale"], z["power"])

    def terms(u, per_channel):
        return view_terms(material_fn, u, (scene, (gp, tex, target, w), unravel), per_channel)

    monkeypatch.setenv(kernel.ENV, "auto")
    assert "diffenv_normal" in str(jax.make_jaxpr(lambda v: terms(v, True))(u))
    got = jax.jit(lambda v: terms(v, True))(u)
    monkeypatch.setenv(kernel.ENV, "jax")
    for per_channel in (True, False):
        want = jax.jit(lambda v, pc=per_channel: terms(v, pc))(u)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13 * float(np.abs(b).max()))


def test_normal_terms_of_partial_tiles_keep_their_structure(monkeypatch):
    """A 19 x 13 view at 1 spp: tiles of 16 x 13 and 3 x 13 pixels (so the kernel's per-tile sums
    pad their four lanes with zeros), and tile rows that miss the sphere. The kernel's
    ``(cost, g, H)`` against the reference's; ``H`` exactly symmetric; and no eta-eta cross term:
    a channel's colour depends on its own eta alone, so those entries of ``J^T J`` are sums of
    exact zeros in the reference and the kernel does not form them."""
    from fitting.normal import view_terms

    cam = diffenv.Camera.look_at((0.0, 0.5, 4.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 40.0, 19, 13)
    scene = diffenv.Scene(cam, diffenv.Sphere(), diffenv.procedural_envmap(8, "studio"), "dispersion", edges="seamless")
    gp = diffenv.geometry_pass(scene)
    hit = np.asarray(gp.hits.mask)[0]
    assert hit.any() and not hit[:, 16:].any()  # the 3-wide tiles miss the sphere
    target = jnp.asarray(np.random.default_rng(7).uniform(size=(13, 19, 3)))
    w = jnp.asarray(np.random.default_rng(8).uniform(0.5, 1.0, size=(13, 19, 1)))
    z = {"eta": jnp.array([0.64, 0.66, 0.68]), "bias": jnp.asarray(0.1), "scale": jnp.asarray(0.9), "power": jnp.asarray(2.0)}
    u, unravel = jax.flatten_util.ravel_pytree(z)
    marks = {k: jnp.full_like(v, 1.0 if k == "eta" else 0.0) for k, v in z.items()}
    eta = np.flatnonzero(np.asarray(jax.flatten_util.ravel_pytree(marks)[0]))

    def terms(u, per_channel):
        return view_terms(lambda zz: diffenv.Dispersion(**zz), u, (scene, (gp, None, target, w), unravel), per_channel)

    monkeypatch.setenv(kernel.ENV, "auto")
    assert "diffenv_normal" in str(jax.make_jaxpr(lambda v: terms(v, True))(u))
    got = jax.jit(lambda v: terms(v, True))(u)
    H = np.asarray(got[2])
    np.testing.assert_array_equal(H, H.T)
    for i, j in ((0, 1), (0, 2), (1, 2)):
        assert H[eta[i], eta[j]] == 0.0
    assert np.all(np.diag(H) > 0)
    monkeypatch.setenv(kernel.ENV, "jax")
    for per_channel in (True, False):
        want = jax.jit(lambda v, pc=per_channel: terms(v, pc))(u)
        if not per_channel:  # the dense reference's cross terms: sums of exact zeros
            for i, j in ((0, 1), (0, 2), (1, 2)):
                assert np.asarray(want[2])[eta[i], eta[j]] == 0.0
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13 * float(np.abs(b).max()))


@pytest.mark.slow
def test_second_derivatives_in_the_parameters_equal_the_reference(monkeypatch):
    """``jax.hessian`` through the kernel's Jacobian (its JVP is the reference's) equals the reference's."""
    scene, p = _scene(), diffenv.Dispersion()
    gp, tex = diffenv.geometry_pass(scene), diffenv.prepare_texture(scene)
    w = jnp.asarray(np.random.default_rng(4).uniform(size=(16, 20, 3)))
    x = kernel.param_vector(p, jnp.float64)

    def hess(mode):
        monkeypatch.setenv(kernel.ENV, mode)

        def loss(v):  # a new function per mode: traces are cached by function
            q = diffenv.Dispersion(v[:3], v[3], v[4], v[5])
            return jnp.sum(w * diffenv.render(scene, q, gp, tex) ** 2)

        return np.asarray(jax.jit(jax.hessian(loss))(x))

    a, b = hess("auto"), hess("jax")
    assert a.shape == (6, 6) and np.all(np.isfinite(a)) and np.abs(a).max() > 1e-3
    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * np.abs(b).max())


def test_a_library_that_cannot_be_loaded_warns_and_leaves_the_reference(monkeypatch, tmp_path):
    """A broken or foreign library (another CPU's build, an FFI API newer than this jaxlib's) must
    not break ``import diffenv``: one warning, and the reference runs."""
    bad = tmp_path / "libdiffenv_kernels.so"
    bad.write_bytes(b"not a shared library")
    monkeypatch.setattr(kernel, "library_path", lambda: bad)
    with pytest.warns(RuntimeWarning, match=r"fused CPU kernel .* is not used"):
        assert kernel._register.__wrapped__() is None


def test_kernel_cases_and_targets_of_matching_dtypes(monkeypatch):
    """Without a geometry pass the kernel computes the rays from the view (without a texture it
    reads the cube map unpadded); targets of another dtype than the scene's take the reference
    (it promotes)."""
    from fitting.normal import _kernel_terms

    monkeypatch.setenv(kernel.ENV, "auto")
    scene = _scene()
    gp, tex = jax.eval_shape(diffenv.geometry_pass, scene), jax.eval_shape(diffenv.prepare_texture, scene)
    c = kernel.case(scene, diffenv.Dispersion(), gp, None)
    assert c is not None and isinstance(c.table, tuple) and c.table[0].shape == (6 * 8 * 8, 3) and c.table[1].shape == (6 * 36, 3)
    assert kernel.case(scene, diffenv.Dispersion(), None, tex).view  # tests/test_kernel_view.py
    z = {"eta": jnp.array([0.66, 0.67, 0.68])}
    u, unravel = jax.flatten_util.ravel_pytree(z)
    t, sw = jnp.zeros((16, 20, 3)), jnp.ones((16, 20))
    material = lambda z: diffenv.Dispersion(z["eta"], 0.1, 0.9, 2.0)  # noqa: E731
    assert _kernel_terms(material, u, scene, gp, tex, t.astype(jnp.float32), sw, unravel) is None


def test_normal_terms_with_an_exposure_equal_the_reference_view_terms(monkeypatch):
    """An exposure nuisance (per channel, as fitting.nuisance applies it) keeps the kernel: its
    image and Jacobian, summed with the exposure's own derivative, against the reference's
    ``view_terms`` (which renders the planes with the gain). A pose keeps the kernel as well
    (tests/test_kernel_pose.py)."""
    from fitting.normal import _kernel_terms, view_terms

    scene = _scene(spp=2)
    gp, tex = diffenv.geometry_pass(scene), diffenv.prepare_texture(scene)
    target = jnp.asarray(np.random.default_rng(5).uniform(size=(16, 20, 3)))
    w = jnp.asarray(np.random.default_rng(6).uniform(0.5, 1.0, size=(16, 20, 1)))
    z = {"eta": jnp.array([0.4, 0.41, 0.42]), "power": jnp.asarray(2.0), "exposure": jnp.array([0.9, 1.1, 1.3])}
    u, unravel = jax.flatten_util.ravel_pytree(z)

    def material_fn(z):
        return diffenv.Dispersion(0.5 + z["eta"] ** 2, 0.1, 0.9, z["power"]), {"exposure": jnp.exp(z["exposure"] - 1.0)}

    def terms(u, per_channel):
        return view_terms(material_fn, u, (scene, (gp, tex, target, w), unravel), per_channel)

    monkeypatch.setenv(kernel.ENV, "auto")
    assert "diffenv_shade_jac" in str(jax.make_jaxpr(lambda v: terms(v, True))(u))
    got = jax.jit(lambda v: terms(v, True))(u)
    monkeypatch.setenv(kernel.ENV, "jax")
    want = jax.jit(lambda v: terms(v, False))(u)
    for a, b in zip(got, want, strict=True):
        assert np.abs(np.asarray(b)).max() > 1e-3
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13 * float(np.abs(b).max()))
    # A pose given, not fitted (no entry of u): the kernel renders the posed object, and the terms
    # are the reference's.
    posed = lambda z: (material_fn(z)[0], {**material_fn(z)[1], "geometry.radius": jnp.asarray(1.05)})  # noqa: E731

    def posed_terms(u):
        return view_terms(posed, u, (scene, (gp, tex, target, w), unravel), False)

    monkeypatch.setenv(kernel.ENV, "auto")
    assert _kernel_terms(posed, u, scene, gp, tex, target, jnp.sqrt(w[..., 0]), unravel) is not None
    got = jax.jit(lambda v: posed_terms(v))(u)
    monkeypatch.setenv(kernel.ENV, "jax")
    want = jax.jit(lambda v: posed_terms(v))(u)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13 * float(np.abs(b).max()))
