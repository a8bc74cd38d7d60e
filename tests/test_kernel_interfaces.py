"""The fused CPU kernel with two interfaces through a sphere (csrc/pixel.h: ``two_row_colours``
for the colours, ``shade_ray2`` with dual numbers for the Jacobian targets, and
``shade_dielectric_ray`` for the dielectric's chain) against the pure-JAX reference
(``diffenv.shading.shade`` with ``interfaces=2``).

The kernel traces each hit ray through the sphere with the reference's formulas in the
reference's order (the entry refraction, the sphere's cancellation-free second hit, the exit
refraction, internal reflections while a ray is in TIR), so in float64 the values agree to
rounding (1e-12 on values of order 1). Its Jacobian in the six material parameters comes from
forward-mode dual numbers carried through the same code, with the reference's derivative
conventions at the guards (safe sqrt and division, the clamp, pow at base 0), so it agrees with
``jacfwd`` of the reference to rounding relative to its largest entry. The float32 bound is the
one of tests/test_kernel.py: a few ulps of the value plus a few ulps of direction through the
texel slope. The finite-difference checks of the renderer's eta derivatives with two interfaces
(tests/test_interfaces.py) run through this kernel as well.
"""

import dataclasses

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import grid

import diffenv
from diffenv import kernel

MATERIALS = {
    "glass": lambda eta: diffenv.Glass(eta[1]),
    "fresnel": lambda eta: diffenv.Fresnel(eta[1], 0.1, 0.9, 2.0),
    "dispersion": lambda eta: diffenv.Dispersion(eta, 0.05, 1.2, 3.0),
    "dielectric": lambda eta: diffenv.Dielectric(eta),
}
# Entering glass (TIR never met inside a sphere), eta near 1, and eta > 1 (TIR at the entry for
# rays beyond the critical angle: the policy's colour).
ETAS = {"glass": (0.64, 0.67, 0.7), "near 1": (0.999, 1.0, 1.001), "above 1": (1.2, 1.3, 1.4)}


def _scene(model, inside=False, dtype=jnp.float64, filt="bilinear", **kw):
    """A 21x17 view with 2 samples: from outside (the limb's grazing rays and misses included) or
    from inside the sphere (the rays arrive from inside: one refraction)."""
    if inside:
        cam = diffenv.Camera.look_at((0.2, 0.1, 0.3), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), 100.0, 21, 17, spp=2, seed=1)
    else:
        cam = diffenv.Camera.look_at((0.3, 0.4, 3.2), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 42.0, 21, 17, spp=2, seed=1)
    env = diffenv.procedural_envmap(16, "studio", dtype=dtype)
    cam = jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, cam)
    sphere = diffenv.Sphere((0.05, -0.02, 0.1), 1.0)
    sphere = jax.tree.map(lambda x: x.astype(dtype), sphere)
    return diffenv.Scene(cam, sphere, env, model, interfaces=2, filter=filt, edges="seamless", **kw)


def _case(scene, params):
    gp, tex = diffenv.geometry_pass(scene), diffenv.prepare_texture(scene)
    c = kernel.case(scene, diffenv.make_params(scene.model, params), gp, tex)
    assert c is not None and len(c.cfg) == 7 and c.geo
    return c


def _ker(c, prm, jacobian=False):
    return kernel._call(c.cfg, c.directions, c.normal, c.mask, c.inside, c.table, c.geo, prm, jacobian=jacobian)


def _ref(c, prm):
    return kernel._reference(c.cfg, c.directions, c.normal, c.mask, c.inside, c.table, c.geo, prm)


# equinox's jit: the Case's configuration (strings, ints) is static, its arrays traced.
_ker_jit = eqx.filter_jit(_ker)
_ref_jit = eqx.filter_jit(_ref)
_ref_jac = eqx.filter_jit(lambda c, prm: jax.jacfwd(lambda q: _ref(c, q))(prm))


FRESNEL_SETS = {"as given": None, "power near 0": (0.2, 0.6, 1e-6), "large power": (0.0, 1.0, 400.0), "clamped high": (0.9, 2.0, 0.5)}


@grid(
    {
        ("dispersion", "fresnel", "reflect", "bilinear", "outside"),
        ("glass", "transmit", "black", "nearest", "inside"),
        ("dielectric", "transmit", "black", "bilinear", "outside"),
    },
    # A Fresnel exit needs a Fresnel model.
    skip=lambda combo: combo[0] in ("glass", "dielectric") and combo[1] == "fresnel",
    model=list(MATERIALS),
    exit=["transmit", "fresnel"],
    tir=["reflect", "black"],
    filt=["nearest", "bilinear"],
    camera=["outside", "inside"],
)
def test_float64_values_and_jacobian_equal_the_reference(model, exit, tir, filt, camera):
    """A camera outside (``max_bounces`` 4) or inside (0) the sphere, three eta regimes, the
    Fresnel weight's extremes: the image to 1e-12, d image / d params to 1e-12 of its largest entry."""
    inside = camera == "inside"
    scene = _scene(model, inside, filt=filt, exit=exit, tir=tir, max_bounces=0 if inside else 4)
    c = _case(scene, MATERIALS[model](ETAS["glass"]))
    assert int(c.mask.sum()) > 50 and (bool(c.inside.any()) == inside)
    for eta in ETAS.values():
        for fres in FRESNEL_SETS.values() if model in ("fresnel", "dispersion") else [None]:
            prm = kernel.param_vector(MATERIALS[model](jnp.asarray(eta)), jnp.float64)
            if fres is not None:
                prm = prm.at[3:].set(jnp.asarray(fres))
            img, J = _ker_jit(c, prm, True)
            # The two targets' FMA contractions may differ (the dielectric's bounces compound them).
            np.testing.assert_allclose(_ker_jit(c, prm, False), img, rtol=0, atol=1e-12)
            np.testing.assert_allclose(img, _ref_jit(c, prm), rtol=0, atol=1e-12)
            R = _ref_jac(c, prm)
            assert np.all(np.isfinite(J))
            # The dielectric's chain of internal reflections compounds the rounding: the reference
            # alone, compiled by XLA's two CPU fusion emitters, differs from itself by up to 1.3e-11
            # (glass etas, nearest; the kernel is 4e-12 from one and 1.3e-11 from the other).
            rel = 3e-11 if model == "dielectric" else 1e-12
            np.testing.assert_allclose(J, R, rtol=1e-10, atol=rel * max(1.0, float(np.abs(R).max())))


def test_float32_agrees_with_the_reference_to_the_rounding_bound():
    scene = _scene("dispersion", dtype=jnp.float32, exit="fresnel")
    p = diffenv.Dispersion(*(jnp.asarray(x, jnp.float32) for x in ([0.64, 0.67, 0.7], 0.05, 1.2, 3.0)))
    c = _case(scene, p)
    assert c.directions.dtype == jnp.float32
    got, ref = np.asarray(_ker_jit(c, c.prm, False)), np.asarray(_ref_jit(c, c.prm))
    faces = np.asarray(c.table).reshape(6, 18, 18, -1)
    jump = max(np.abs(np.diff(faces, axis=1)).max(), np.abs(np.diff(faces, axis=2)).max())
    eps = np.finfo(np.float32).eps
    # The one-interface bound holds through the two refractions and the second hit (measured:
    # 2.2e-6, 1.4 ulps of direction through the texel slope beyond the value's 8 ulps).
    assert np.abs(got - ref).max() <= 8 * eps * np.abs(ref).max() + 8 * eps * 16 * jump


def _uses(fn, target, *args) -> bool:
    return target in str(jax.make_jaxpr(lambda *a: fn(*a))(*args))


def test_render_takes_the_kernel_for_a_sphere_only(monkeypatch):
    monkeypatch.setenv(kernel.ENV, "auto")
    scene, p = _scene("dispersion"), diffenv.Dispersion()
    assert _uses(diffenv.render, "diffenv_shade2", scene, p)
    torus = dataclasses.replace(scene, geometry=diffenv.Torus(major=1.0, minor=0.4))
    assert not _uses(diffenv.render, "diffenv_shade", torus, p)
    # A mirror has no refraction: the one-interface kernel.
    mirror = dataclasses.replace(scene, model="mirror")
    assert _uses(diffenv.render, "diffenv_shade_f64", mirror, diffenv.Mirror())
    monkeypatch.setenv(kernel.ENV, "jax")
    assert not _uses(diffenv.render, "diffenv_shade", scene, p)


def test_eta_derivative_through_the_kernel_matches_central_differences(monkeypatch):
    """d sum(w * render) / d eta (reverse and forward mode, through the kernel's Jacobian) against
    central differences of the kernel's own renders (float64, h = 1e-6: error O(h^2) plus rounding
    1e-16 / h, well inside 1e-6 relative)."""
    monkeypatch.setenv(kernel.ENV, "auto")
    scene = _scene("dispersion", exit="fresnel")
    gp, tex = diffenv.geometry_pass(scene), diffenv.prepare_texture(scene)
    w = jnp.asarray(np.random.default_rng(0).uniform(size=(17, 21, 3)))

    def f(eta):
        return jnp.sum(w * diffenv.render(scene, diffenv.Dispersion(eta, 0.05, 1.2, 3.0), gp, tex))

    eta = jnp.asarray([0.64, 0.67, 0.7])
    assert _uses(jax.grad(f), "diffenv_shade2_jac", eta)
    g = np.asarray(jax.jit(jax.grad(f))(eta))
    fj = jax.jit(f)
    h = 1e-6
    fd = np.array([(fj(eta.at[i].add(h)) - fj(eta.at[i].add(-h))) / (2 * h) for i in range(3)])
    assert np.abs(g).min() > 1e-2
    np.testing.assert_allclose(g, fd, rtol=1e-6)
    t = jnp.asarray([0.3, -0.2, 0.5])
    np.testing.assert_allclose(float(jax.jit(lambda e: jax.jvp(f, (e,), (t,))[1])(eta)), float(g @ np.asarray(t)), rtol=1e-12)


def test_normal_terms_are_the_sums_of_the_kernels_jacobian():
    """The fit's per-view terms with two interfaces (the ``normal2`` target, one pass, float64
    sums) equal ``cost = r.r / 2``, ``g = J^T r``, ``H = J^T J`` of the kernel's own image and
    Jacobian (which the grid above checks against the reference), summed in numpy float64."""
    scene = _scene("dispersion", exit="fresnel")
    c = _case(scene, diffenv.Dispersion(jnp.asarray([0.64, 0.67, 0.7]), 0.05, 1.2, 3.0))
    target = np.random.default_rng(2).uniform(size=(17, 21, 3))
    sw = np.random.default_rng(3).uniform(0.5, 1.0, size=(17, 21))
    cost, g, H = eqx.filter_jit(kernel.normal_terms)(c, jnp.asarray(target), jnp.asarray(sw))
    img, J = (np.asarray(a) for a in _ker_jit(c, c.prm, True))
    r = (sw[..., None] * (img - target)).reshape(-1)
    Jr = (sw[..., None, None] * J).reshape(-1, 6)
    assert np.abs(Jr).max() > 1e-2
    np.testing.assert_allclose(float(cost), 0.5 * r @ r, rtol=1e-12)
    np.testing.assert_allclose(g, Jr.T @ r, rtol=1e-10, atol=1e-13 * np.abs(Jr.T @ r).max())
    np.testing.assert_allclose(H, Jr.T @ Jr, rtol=1e-10, atol=1e-13 * np.abs(Jr.T @ Jr).max())


def test_the_fit_takes_the_two_interface_normal_terms(monkeypatch):
    """``fitting.normal.view_terms`` uses the kernel's ``normal2`` target for a sphere with two
    interfaces (the reference's view terms are compared with it in the slow run)."""
    from fitting.normal import view_terms

    scene = _scene("dispersion", exit="fresnel")
    gp, tex = diffenv.geometry_pass(scene), diffenv.prepare_texture(scene)
    target, w = jnp.zeros((17, 21, 3)), jnp.ones((17, 21, 1))
    u, unravel = jax.flatten_util.ravel_pytree({"eta": jnp.array([0.4, 0.41, 0.42])})

    def material(z):
        return diffenv.Dispersion(0.5 + z["eta"] ** 2, 0.05, 1.2, 3.0)

    def terms(u):
        return view_terms(material, u, (scene, (gp, tex, target, w), unravel), True)

    monkeypatch.setenv(kernel.ENV, "auto")
    assert _uses(terms, "diffenv_normal2", u)


@pytest.mark.slow
def test_normal_terms_equal_the_reference_view_terms(monkeypatch):
    """The fit's per-view terms with two interfaces from the kernel's one pass against the
    reference's, through a reparametrisation."""
    from fitting.normal import view_terms

    scene = _scene("dispersion", exit="fresnel")
    gp, tex = diffenv.geometry_pass(scene), diffenv.prepare_texture(scene)
    target = jnp.asarray(np.random.default_rng(2).uniform(size=(17, 21, 3)))
    w = jnp.asarray(np.random.default_rng(3).uniform(0.5, 1.0, size=(17, 21, 1)))
    z = {"eta": jnp.array([0.4, 0.41, 0.42]), "power": jnp.asarray(2.0)}
    u, unravel = jax.flatten_util.ravel_pytree(z)

    def material_fn(z):
        return diffenv.Dispersion(0.5 + z["eta"] ** 2, 0.05, 1.2, z["power"])

    def terms(u):
        return view_terms(material_fn, u, (scene, (gp, tex, target, w), unravel), True)

    monkeypatch.setenv(kernel.ENV, "auto")
    assert _uses(terms, "diffenv_normal2", u)
    got = jax.jit(terms)(u)
    monkeypatch.setenv(kernel.ENV, "jax")
    want = jax.jit(lambda v: terms(v))(u)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13 * float(np.abs(b).max()))


# On a sphere a ray in TIR stays in TIR (every chord meets the surface at the same angle): with
# tir="reflect" the trapped ray's colour is its last direction's, which max_bounces changes.
@pytest.mark.parametrize(
    "model,exit,tir", [("dispersion", "fresnel", "reflect"), pytest.param("dielectric", "transmit", "black", marks=pytest.mark.slow)]
)
def test_internal_reflections_and_trapped_rays_equal_the_reference(model, exit, tir):
    """In a sphere the exit angle equals the entry angle, so a real view never meets internal TIR.
    Tilting the entry normals (the hit points stay on the sphere) sends rays in at other angles:
    many reflect internally, some stay trapped after ``max_bounces``. Values and Jacobian against
    the reference for ``max_bounces`` 2, whose image must differ from 0's (the bounces are exercised)."""
    noise = 0.6 * jnp.asarray(np.random.default_rng(7).standard_normal((2, 17, 21, 3)))
    images = []
    for bounces in (0, 2):
        c = _case(_scene(model, exit=exit, tir=tir, max_bounces=bounces), MATERIALS[model](ETAS["glass"]))
        tilted = c.normal + noise
        tilted = tilted / jnp.linalg.norm(tilted, axis=-1, keepdims=True)
        # The normal must still face away from the ray (outside hits): flip where it does not.
        facing = jnp.sum(tilted * c.directions, -1, keepdims=True) < 0
        c = c._replace(normal=jnp.where(facing, tilted, -tilted))
        if bounces == 0:
            images.append(np.asarray(_ker_jit(c, c.prm, False)))
            continue
        img, J = _ker_jit(c, c.prm, True)
        np.testing.assert_allclose(img, _ref_jit(c, c.prm), rtol=0, atol=1e-12)
        R = _ref_jac(c, c.prm)
        assert np.all(np.isfinite(J))
        np.testing.assert_allclose(J, R, rtol=1e-9, atol=1e-11 * max(1.0, float(np.abs(R).max())))
        images.append(np.asarray(img))
    assert np.abs(images[0] - images[1]).max() > 1e-3


def _overflow_case():
    """A float32 Fresnel case (``power`` -8) with one hit ray at ``1 + dot(N, I) = 3e-5``."""
    scene = _scene("fresnel", dtype=jnp.float32, exit="fresnel")
    p = diffenv.Fresnel(*(jnp.asarray(x, jnp.float32) for x in (0.67, 0.5, 0.0, -8.0)))
    c = _case(scene, p)
    s, r, q = (int(i[0]) for i in np.nonzero(np.asarray(c.mask & ~c.inside)))
    n = np.asarray(c.normal[s, r, q], np.float64)
    t = np.cross(n, [1.0, 0.0, 0.0])
    t /= np.linalg.norm(t)
    cos = 1.0 - 3e-5
    ray = -cos * n + np.sqrt(1 - cos * cos) * t
    c = c._replace(directions=c.directions.at[s, r, q].set(jnp.asarray(ray, jnp.float32)))
    return c


def test_jacobian_is_finite_where_pow_overflows_at_a_constant_base():
    """Review finding: the entry's Fresnel base ``1 + dot(N, I)`` carries no tangent, and with a
    negative ``power`` its derivative ``p x^(p-1)`` overflows near normal incidence (x = 1 + d
    small) while ``x^p`` does not; the dual numbers must skip it (as JAX's symbolic zeros do)
    instead of giving ``0 * inf = NaN``. float32: one hit ray is set to x = 3e-5, where x^-8 is
    1.5e36 and 8 x^-9 overflows."""
    c = _overflow_case()
    img, J = _ker_jit(c, c.prm, True)
    assert np.all(np.isfinite(np.asarray(img))) and np.all(np.isfinite(np.asarray(J)))


@pytest.mark.slow  # its float32 reference Jacobian is a compile of its own (8 s of worker time)
def test_the_reference_jacobian_is_finite_there_too():
    """The same ray through the reference's ``jacfwd``: finite too (JAX's symbolic zeros)."""
    c = _overflow_case()
    assert np.all(np.isfinite(np.asarray(_ref_jac(c, c.prm))))
