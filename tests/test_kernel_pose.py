"""The fused kernel's pose tangents (``diffenv.kernel.pose_tangents``, the ``shade_tan`` and
``shade2_tan`` targets) and the fit's pose columns built on them (``fitting.normal.view_terms``
with a free pose).

With one interface a free pose moves the normals at the first hits; with two interfaces through
a sphere (its centre and radius) it moves the first hits, the normals there and every inner hit.
The kernel carries four tangents of the normals, hit
points and sphere through the same per-ray code as its material Jacobian (dual numbers, the
reference's derivative conventions at the guards), so in float64 its tangents equal the
reference's ``jax.jvp`` to rounding relative to their largest entry (1e-12; 3e-11 for the
dielectric, whose chain of internal reflections compounds the rounding, as in
tests/test_kernel_interfaces.py). Near the limb the inner hits' ``1 / sqrt(disc)`` makes the
tangents large, and they are compared relative to that size.
"""

import dataclasses

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from test_kernel_interfaces import ETAS, MATERIALS, _scene

import diffenv
from diffenv import kernel
from diffenv.kernelcall import reference, sphere_vector
from fitting.normal import view_terms


def _posed(scene, q):
    """``scene`` with its sphere's centre and radius ``q`` ``(4,)``."""
    g = eqx.tree_at(lambda s: (s.center, s.radius), scene.geometry, (q[:3], q[3]))
    return eqx.tree_at(lambda s: s.geometry, scene, g)


def _q(scene):
    return jnp.concatenate([scene.geometry.center, scene.geometry.radius.reshape(1)])


def _pass_tangents(scene, E):
    """The geometry pass's tangents along the rows of ``E`` ``(K, 4)`` (d centre, d radius)."""

    def passes(q):
        s = _posed(scene, q)
        gp = diffenv.geometry_pass(s)
        return gp.hits.normal, gp.hits.position, sphere_vector(s.geometry)

    return jax.vmap(lambda e: jax.jvp(passes, (_q(scene),), (e,))[1])(E)


@eqx.filter_jit
def _kernel_tangents(scene, params, tex, E):
    c = kernel.case(scene, params, diffenv.geometry_pass(scene), tex)
    return kernel.pose_tangents(c, *_pass_tangents(scene, E))


@eqx.filter_jit
def _reference_tangents(scene, params, tex, E):
    def image(q):
        s = _posed(scene, q)
        c = kernel.case(s, params, diffenv.geometry_pass(s), tex)
        return reference(c.cfg, c.directions, c.normal, c.mask, c.inside, c.table, c.geo, c.prm)

    return jax.vmap(lambda e: jax.jvp(image, (_q(scene),), (e,)), out_axes=(None, -1))(E)


@pytest.mark.parametrize(
    "model,exit,tir,filt,camera",
    [
        # The Fresnel exit through shade_ray2 runs in the default run in the test of each kind.
        pytest.param("dispersion", "fresnel", "reflect", "bilinear", "outside", marks=pytest.mark.slow),
        ("glass", "transmit", "black", "bilinear", "inside"),
        ("dielectric", "transmit", "black", "bilinear", "outside"),
        pytest.param("fresnel", "transmit", "reflect", "bilinear", "inside", marks=pytest.mark.slow),
        pytest.param("dielectric", "transmit", "reflect", "nearest", "inside", marks=pytest.mark.slow),
        pytest.param("glass", "transmit", "reflect", "bilinear", "outside", marks=pytest.mark.slow),
        pytest.param("glass", "transmit", "black", "nearest", "outside", marks=pytest.mark.slow),
    ],
)
def test_float64_pose_tangents_equal_the_reference_jvp(model, exit, tir, filt, camera):
    """Four random pose tangents (and one: the unused slots padded), the three eta regimes
    (glass; near 1; above 1, TIR at the entry), the limb's grazing rays and misses in view: the
    image and the tangents against ``jax.jvp`` of the reference (zero with nearest lookups, whose
    texel slope is zero, but for the Fresnel weights)."""
    scene = _scene(model, camera == "inside", filt=filt, exit=exit, tir=tir, max_bounces=0 if camera == "inside" else 4)
    tex = diffenv.prepare_texture(scene)
    E = jnp.asarray(np.random.default_rng(3).standard_normal((4, 4)))
    rel = 3e-11 if model == "dielectric" else 1e-12
    for regime, eta in ETAS.items():
        params = diffenv.make_params(scene.model, MATERIALS[model](jnp.asarray(eta)))
        img, tan = _kernel_tangents(scene, params, tex, E)
        want_img, want = _reference_tangents(scene, params, tex, E)
        assert tan.shape == (17, 21, 3, 4) and np.all(np.isfinite(tan))
        if filt == "bilinear" and regime == "glass":  # the pose moves the image (not with nearest
            assert np.abs(want).max() > 1.0  # lookups, no texel slope; nor glass of eta 1: no bending)
        np.testing.assert_allclose(img, want_img, rtol=0, atol=1e-12)
        np.testing.assert_allclose(tan, want, rtol=1e-10, atol=rel * max(1.0, float(np.abs(want).max())))
        # One tangent (the other slots padded with zeros): the slots do not mix (to the rounding
        # of the geometry pass's JVP, compiled for one tangent instead of four).
        one = _kernel_tangents(scene, params, tex, E[2:3])[1]
        np.testing.assert_allclose(one, tan[..., 2:3], rtol=1e-13, atol=1e-14 * max(1.0, float(np.abs(tan).max())))


ONE = {"mirror": lambda eta: diffenv.Mirror(), "skybox": lambda eta: diffenv.Skybox(), **MATERIALS}


@pytest.mark.parametrize(
    "model,tir,filt,camera",
    [
        ("mirror", "reflect", "bilinear", "outside"),
        ("dispersion", "reflect", "bilinear", "outside"),
        ("glass", "black", "bilinear", "inside"),
        ("dielectric", "reflect", "bilinear", "outside"),
        pytest.param("fresnel", "black", "nearest", "inside", marks=pytest.mark.slow),
        pytest.param("skybox", "reflect", "bilinear", "outside", marks=pytest.mark.slow),
    ],
)
def test_one_interface_pose_tangents_equal_the_reference_jvp(model, tir, filt, camera):
    """One interface (``shade_tan``: the normals' tangents alone; a hit point moves no colour):
    the three eta regimes, against ``jax.jvp`` of the reference through the same pass."""
    scene = _scene(model, camera == "inside", filt=filt, tir=tir)
    scene = dataclasses.replace(scene, interfaces=1)
    tex = diffenv.prepare_texture(scene)
    E = jnp.asarray(np.random.default_rng(9).standard_normal((4, 4)))
    for regime, eta in ETAS.items():
        params = diffenv.make_params(scene.model, ONE[model](jnp.asarray(eta)))
        img, tan = _kernel_tangents(scene, params, tex, E)
        want_img, want = _reference_tangents(scene, params, tex, E)
        assert np.all(np.isfinite(tan))
        if model == "skybox":  # the environment along the ray: no normal in it
            assert np.all(np.asarray(tan) == 0.0)
        elif filt == "bilinear" and regime == "glass":
            assert np.abs(want).max() > 1.0
        np.testing.assert_allclose(img, want_img, rtol=0, atol=1e-12)
        np.testing.assert_allclose(tan, want, rtol=1e-10, atol=1e-12 * max(1.0, float(np.abs(want).max())))


def test_a_torus_pose_takes_two_passes_and_equals_the_reference(monkeypatch):
    """A torus's pose has five entries (centre, major, minor): the kernel's four slots take two
    passes. The fit's terms against the reference's."""
    scene = dataclasses.replace(_scene("dispersion"), interfaces=1, geometry=diffenv.Torus((0.0, 0.1, 0.0), (0.3, 1.0, 0.2), 1.0, 0.4))
    gp, tex = diffenv.geometry_pass(scene), diffenv.prepare_texture(scene)
    rng = np.random.default_rng(10)
    target = jnp.asarray(rng.uniform(size=(17, 21, 3)))
    w = jnp.ones((17, 21, 1))
    z = {"eta": jnp.array([0.66, 0.67, 0.68]), "geometry.center": jnp.array([0.0, 0.1, 0.0]), "geometry.major": jnp.asarray(0.0)}
    z["geometry.minor"] = jnp.asarray(np.log(0.4))
    u, unravel = jax.flatten_util.ravel_pytree(z)

    def material_fn(z):
        pose = {"geometry.center": z["geometry.center"], "geometry.major": jnp.exp(z["geometry.major"])}
        return diffenv.Dispersion(z["eta"], 0.05, 1.2, 3.0), {**pose, "geometry.minor": jnp.exp(z["geometry.minor"])}

    def terms(v):
        return view_terms(material_fn, v, (scene, (gp, tex, target, w), unravel), True)

    monkeypatch.setenv(kernel.ENV, "auto")
    assert str(jax.make_jaxpr(lambda v: terms(v))(u)).count("diffenv_shade_tan") == 2
    got = jax.jit(lambda v: terms(v))(u)
    monkeypatch.setenv(kernel.ENV, "jax")
    want = jax.jit(lambda v: terms(v))(u)
    for a, b in zip(got, want, strict=True):
        assert np.abs(np.asarray(b)).max() > 1e-3
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12 * float(np.abs(b).max()))


# The dielectric's chain takes every kind of tangent at once in the float64 grid's default case.
@pytest.mark.parametrize("model,exit", [pytest.param("dielectric", "transmit", marks=pytest.mark.slow), ("dispersion", "fresnel")])
def test_each_kind_of_geometry_tangent_equals_the_reference_jvp(model, exit):
    """The target on its own, its four slots holding one kind of tangent each: the sphere's alone
    (the inner hits move, the entry does not), the normals' alone (the entry's refraction and
    reflection), the hit points' alone (where the traces start), and all three; against the
    reference's JVP in the kernel's own inputs."""
    scene = _scene(model, exit=exit)
    tex = diffenv.prepare_texture(scene)
    params = diffenv.make_params(scene.model, MATERIALS[model](jnp.asarray(ETAS["glass"])))
    c = kernel.case(scene, params, diffenv.geometry_pass(scene), tex)
    rng = np.random.default_rng(6)
    dn, dp = (jnp.asarray(rng.standard_normal((4, *c.normal.shape))) for _ in range(2))
    ds = jnp.asarray(rng.standard_normal((4, 4)))
    keep = jnp.asarray([[0, 0, 1], [1, 0, 0], [0, 1, 0], [1, 1, 1]], jnp.float64)  # (normal, position, sphere) per slot
    dn, dp, ds = dn * keep[:, 0, None, None, None, None], dp * keep[:, 1, None, None, None, None], ds * keep[:, 2, None]
    _, tan = eqx.filter_jit(kernel.pose_tangents)(c, dn, dp, ds)

    @eqx.filter_jit
    def want(c, dn, dp, ds):
        def image(n, pos, sph):
            return reference(c.cfg, c.directions, n, c.mask, c.inside, c.table, (pos, sph), c.prm)

        tangent = lambda a, b, e: jax.jvp(image, (c.normal, *c.geo), (a, b, e))[1]  # noqa: E731
        return jax.vmap(tangent, out_axes=-1)(dn, dp, ds)

    ref = want(c, dn, dp, ds)
    rel = 3e-11 if model == "dielectric" else 1e-12
    for k in range(4):
        assert np.abs(np.asarray(ref[..., k])).max() > 1e-2, k  # each kind moves the image
    np.testing.assert_allclose(tan, ref, rtol=1e-10, atol=rel * max(1.0, float(np.abs(ref).max())))


def test_float32_pose_tangents_agree_with_the_float32_reference():
    """In float32 the kernel's tangents against the float32 reference's JVP of the same view. The
    bound is in ulps of the largest tangent: the eta sets' bound of tests/test_kernel_interfaces.py
    (a few ulps of direction through the texel slope), amplified near the limb where the inner
    hits' ``1 / sqrt(disc)`` makes the tangents ~1e2 (measured: 20 ulps of the largest)."""
    scene = _scene("dispersion", dtype=jnp.float32, exit="fresnel")
    E = jnp.asarray(np.random.default_rng(4).standard_normal((4, 4)), jnp.float32)
    p = diffenv.make_params("dispersion", MATERIALS["dispersion"](jnp.asarray(ETAS["glass"])))
    p = jax.tree.map(lambda x: x.astype(jnp.float32), p)
    tex = diffenv.prepare_texture(scene)
    _, tan = _kernel_tangents(scene, p, tex, E)
    _, want = _reference_tangents(scene, p, tex, E)
    assert tan.dtype == want.dtype == jnp.float32 and np.all(np.isfinite(tan))
    err = np.abs(np.asarray(tan, np.float64) - np.asarray(want, np.float64))
    assert err.max() <= 64 * np.finfo(np.float32).eps * np.abs(np.asarray(want)).max()


def test_zero_tangents_give_zero_and_the_inputs_are_checked():
    """Zero geometry tangents give exactly zero colour tangents; rays from a view (no pass), and
    two interfaces without the hit points' and sphere's tangents, are refused."""
    scene = _scene("dielectric", exit="transmit")
    tex = diffenv.prepare_texture(scene)
    params = diffenv.make_params(scene.model, MATERIALS["dielectric"](jnp.asarray(ETAS["glass"])))
    _, tan = _kernel_tangents(scene, params, tex, jnp.zeros((2, 4)))
    assert np.all(np.asarray(tan) == 0.0)
    dn, dp, ds = _pass_tangents(scene, jnp.eye(4))
    c = kernel.case(scene, params, diffenv.geometry_pass(scene), tex)
    with pytest.raises(ValueError, match="needs dposition and dsphere"):
        kernel.pose_tangents(c, dn)
    one = dataclasses.replace(scene, interfaces=1, camera=scene.camera.with_spp(1))
    view = kernel.case(one, params, None, tex)
    assert view is not None and view.view
    with pytest.raises(ValueError, match="given rays"):
        kernel.pose_tangents(view, dn)


def _pose_problem(model, interfaces, seed=5):
    """A view's terms with eta, the exposure and the pose free (and for dispersion ``power``,
    whose entries of ``u`` come after the pose's: the pose's offsets are exercised)."""
    scene = _scene(model, exit="transmit" if model != "dispersion" else "fresnel")
    scene = dataclasses.replace(scene, interfaces=interfaces)
    gp, tex = diffenv.geometry_pass(scene), diffenv.prepare_texture(scene)
    rng = np.random.default_rng(seed)
    target = jnp.asarray(rng.uniform(size=(17, 21, 3)))
    w = jnp.asarray(rng.uniform(0.5, 1.0, size=(17, 21, 1)))
    z = {
        "eta": jnp.array([0.4, 0.41, 0.42]),
        "geometry.center": jnp.array([0.05, -0.02, 0.1]),
        "geometry.radius": jnp.asarray(0.01),
    }
    if model == "dielectric":
        z["exposure"] = jnp.asarray(0.1)  # one gain for the three channels
    else:
        z["exposure"], z["power"] = jnp.array([0.1, 0.0, -0.1]), jnp.asarray(1.1)
    u, unravel = jax.flatten_util.ravel_pytree(z)

    def material_fn(z):
        eta = 0.5 + z["eta"] ** 2
        m = diffenv.Dielectric(eta) if model == "dielectric" else diffenv.Dispersion(eta, 0.05, 1.2, jnp.exp(z["power"]))
        pose = {"geometry.center": z["geometry.center"], "geometry.radius": jnp.exp(z["geometry.radius"])}
        return m, {"exposure": jnp.exp(z["exposure"]), **pose}

    def terms(v):
        return view_terms(material_fn, v, (scene, (gp, tex, target, w), unravel), True)

    return terms, u


@pytest.mark.parametrize(
    "model,interfaces,target",
    [
        # Two interfaces in the slow run: the reference's terms take 14-21 s of compilation. The
        # default run has the pose's two-interface tangents (test_float64_pose_tangents_...) and
        # their gradient (test_the_pose_gradient_matches_central_differences) through view_terms.
        pytest.param("dielectric", 2, "diffenv_shade2_tan", marks=pytest.mark.slow),
        pytest.param("dispersion", 2, "diffenv_shade2_tan", marks=pytest.mark.slow),
        ("dispersion", 1, "diffenv_shade_tan"),
    ],
)
def test_view_terms_with_a_free_pose_equal_the_reference(monkeypatch, model, interfaces, target):
    """The fit's terms with the exposure and the pose free, the kernel's material columns and pose
    tangents (two interfaces ``shade2_tan``, one ``shade_tan``), against the reference's
    ``view_terms`` with every tangent through the renderer."""
    terms, u = _pose_problem(model, interfaces)
    monkeypatch.setenv(kernel.ENV, "auto")
    assert target in str(jax.make_jaxpr(lambda v: terms(v))(u))
    got = jax.jit(lambda v: terms(v))(u)
    monkeypatch.setenv(kernel.ENV, "jax")
    want = jax.jit(lambda v: terms(v))(u)
    rel = 3e-11 if model == "dielectric" else 1e-12
    for a, b in zip(got, want, strict=True):
        assert np.all(np.isfinite(a)) and np.abs(np.asarray(b)).max() > 1e-3
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=rel * float(np.abs(b).max()))


def test_the_pose_gradient_matches_central_differences(monkeypatch):
    """``g = J^T r`` in the pose entries is the gradient of the cost: central differences of the
    cost (float64, h = 1e-6) over the pixels whose samples hit or miss alike at every point of
    the stencil (the silhouette's jump is no derivative; their weight is zero)."""
    scene = _scene("dielectric", exit="transmit")
    tex = diffenv.prepare_texture(scene)
    rng = np.random.default_rng(8)
    target = jnp.asarray(rng.uniform(size=(17, 21, 3)))
    params = diffenv.Dielectric(jnp.asarray(ETAS["glass"]))
    q0, h = _q(scene), 1e-6
    masks = [diffenv.geometry_pass(_posed(scene, q0 + s * h * e)).hits.mask for e in np.eye(4) for s in (-1, 1)]
    steady = np.all([np.asarray(m) == np.asarray(masks[0]) for m in masks], axis=0).all(axis=0)  # (H, W)
    assert steady.mean() > 0.9  # with h this small few pixels, if any, change at the limb
    w = jnp.asarray(steady[..., None].astype(np.float64))
    z = {"geometry.center": q0[:3], "geometry.radius": q0[3]}
    u, unravel = jax.flatten_util.ravel_pytree(z)

    def material_fn(z):
        return params, dict(z)

    monkeypatch.setenv(kernel.ENV, "auto")
    gp = diffenv.geometry_pass(scene)

    def terms(v):
        return view_terms(material_fn, v, (scene, (gp, tex, target, w), unravel))

    assert "diffenv_shade2_tan" in str(jax.make_jaxpr(terms)(u))
    cost, g, _ = jax.jit(terms)(u)

    def cost_at(v):
        planes = diffenv.render_planes(_posed(scene, v), params, None, tex)  # u = (centre, radius)
        r = jnp.sqrt(w[..., 0])[..., None] * (jnp.stack(planes, -1) - target)
        return 0.5 * jnp.sum(r * r)

    cost_jit = jax.jit(cost_at)
    np.testing.assert_allclose(float(cost), float(cost_jit(u)), rtol=1e-12)
    fd = np.array([(float(cost_jit(u + h * e)) - float(cost_jit(u - h * e))) / (2 * h) for e in np.eye(4)])
    # Central differences: O(h^2) truncation and cost * eps / h rounding, ~1e-9 of |g| here.
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-6, atol=1e-7 * np.abs(fd).max())
