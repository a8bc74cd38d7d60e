"""The fused CPU kernel computing the primary rays and first hits itself: ``render(scene, params)``
without a geometry pass, at one sample per pixel, for a sphere or no geometry (csrc/tiles.h
``Rays``; ``diffenv.kernel.case`` with ``gp=None``).

The kernel evaluates ``Camera.rays`` at pixel centres and ``Sphere.intersect_xyz`` /
``Hits.build`` with the reference's operations in the reference's order. In float64 the rays
then differ from XLA's by rounding only, so the images agree to 1e-12 (values of order 1), and
so do the Jacobians in the material parameters (relative to the largest entry). In float32 the
bound of tests/test_kernel_interfaces.py holds: a few ulps of the value plus a few ulps of
direction through the texel slope (both the rays and the shading may contract different
``a*b + c`` into fused multiply-adds than XLA does). The cameras below keep every pixel's
discriminant at least 1e-3 away from a tangent, so no rounding flips a hit into a miss.
Tangents of the camera or the sphere take the reference's JVP.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffenv
from diffenv import kernel

pytestmark = pytest.mark.skipif(not kernel.active(), reason="the fused CPU kernel is not built here")

PARAMS = {
    "skybox": diffenv.Skybox(),
    "mirror": diffenv.Mirror(),
    "glass": diffenv.Glass(0.67),
    "fresnel": diffenv.Fresnel(0.67, 0.1, 0.9, 2.0),
    "dispersion": diffenv.Dispersion([0.64, 0.67, 0.7], 0.05, 1.2, 3.0),
    "dielectric": diffenv.Dielectric([0.64, 0.67, 0.7]),
}


def _cast(tree, dtype):
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def _scene(model, dtype=jnp.float64, interfaces=1, inside=False, filt="bilinear", edges="seamless"):
    """A 23x19 view of a sphere (none for the skybox) from outside, limb and misses included, or
    from inside it."""
    if inside:
        cam = diffenv.Camera.look_at((0.2, 0.1, 0.3), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), 100.0, 23, 19)
    else:
        cam = diffenv.Camera.look_at((0.25, 0.4, 3.2), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 42.0, 23, 19)
    sphere = None if model == "skybox" else _cast(diffenv.Sphere((0.05, -0.02, 0.1), 1.0), dtype)
    env = diffenv.procedural_envmap(16, "studio", dtype=dtype)
    return diffenv.Scene(_cast(cam, dtype), sphere, env, model, interfaces=interfaces, filter=filt, edges=edges)


def _cases(scene, params):
    """The kernel's case from the view and from diffenv.geometry_pass's rays."""
    p = diffenv.make_params(scene.model, _cast(params, scene.envmap.faces.dtype))
    view = kernel.case(scene, p, None, None)
    gp = diffenv.geometry_pass(scene)
    given = kernel.case(scene, p, gp, None)
    assert view is not None and view.view and view.directions is None and given is not None and not given.view
    if scene.geometry is not None:  # no pixel within rounding of a tangent (see the module docstring)
        d = np.asarray(gp.directions, np.float64)
        oc = np.asarray(scene.camera.eye, np.float64) - np.asarray(scene.geometry.center, np.float64)
        perp = oc - np.sum(oc * d, -1, keepdims=True) * d
        disc = float(scene.geometry.radius) ** 2 - np.sum(perp * perp, -1)
        assert np.abs(disc).min() > 1e-3 and gp.hits.mask.any()
        outside = float(np.sum(oc * oc)) > float(scene.geometry.radius) ** 2
        assert bool((~gp.hits.mask).any()) == outside  # from outside the limb and misses are in view
    return view, given


_image = eqx.filter_jit(kernel.image)
_image_jac = eqx.filter_jit(kernel.image_and_jacobian)
_reference_view = eqx.filter_jit(lambda c: kernel._reference_view(c.cfg, c.view, c.table, c.prm))


CASES = [
    ("skybox", 1, False, "bilinear", "seamless"),
    ("mirror", 1, False, "nearest", "clamp"),
    ("glass", 1, True, "bilinear", "clamp"),
    ("fresnel", 1, False, "bilinear", "seamless"),
    ("dispersion", 1, False, "nearest", "seamless"),
    ("dielectric", 1, False, "bilinear", "seamless"),
    ("dispersion", 2, False, "bilinear", "seamless"),
    ("glass", 2, True, "nearest", "clamp"),
    ("dielectric", 2, False, "bilinear", "clamp"),
]


@pytest.mark.parametrize(("model", "interfaces", "inside", "filt", "edges"), CASES)
def test_float64_images_and_jacobians_equal_those_of_the_given_rays(model, interfaces, inside, filt, edges):
    scene = _scene(model, interfaces=interfaces, inside=inside, filt=filt, edges=edges)
    view, given = _cases(scene, PARAMS[model])
    img, jac = _image_jac(view)
    ref, ref_jac = _image_jac(given)
    assert float(jnp.abs(ref).max()) > 0.1
    # Two interfaces: a ray's rounding (an ulp, 1e-16) grows through the chain of internal
    # reflections near grazing; measured 1.5e-12 on 1 of 1311 values (dielectric, clamp).
    atol = 1e-12 if interfaces == 1 else 4e-12
    np.testing.assert_allclose(img, ref, rtol=0, atol=atol)
    np.testing.assert_allclose(_image(view), img, rtol=0, atol=1e-12)  # the colour target (its own code path)
    np.testing.assert_allclose(_reference_view(view), ref, rtol=0, atol=atol)  # and the pure-JAX reference's
    np.testing.assert_allclose(jac, ref_jac, rtol=0, atol=atol * max(1.0, float(jnp.abs(ref_jac).max())))


# Not the dielectric with two interfaces: in float32 an ulp of direction can move a ray across the
# TIR onset inside the sphere (reflect or leave: a jump of the value, 1.3e-2 measured on one pixel).
@pytest.mark.parametrize(("model", "interfaces"), [("dispersion", 1), ("mirror", 1), ("dispersion", 2)])
def test_float32_agrees_with_the_given_rays_to_the_rounding_bound(model, interfaces):
    scene = _scene(model, dtype=jnp.float32, interfaces=interfaces)
    view, given = _cases(scene, PARAMS[model])
    assert view.prm.dtype == jnp.float32
    got, ref = np.asarray(_image(view)), np.asarray(_image(given))
    faces = np.asarray(scene.envmap.faces)
    jump = max(np.abs(np.diff(faces, axis=1)).max(), np.abs(np.diff(faces, axis=2)).max())
    eps = np.finfo(np.float32).eps
    assert np.abs(got - ref).max() <= 8 * eps * np.abs(ref).max() + 8 * eps * 16 * jump


def test_the_view_is_used_only_where_the_kernel_can_compute_the_rays(monkeypatch):
    """One sample per pixel and a sphere or no geometry, of the scene's dtype; otherwise ``case``
    returns ``None`` without a pass and render() computes one (then the kernel shades it)."""
    monkeypatch.setenv(kernel.ENV, "auto")
    scene, p = _scene("dispersion"), diffenv.make_params("dispersion", PARAMS["dispersion"])
    assert kernel.case(scene, p, None).view
    cam4 = diffenv.Camera.look_at((0.25, 0.4, 3.2), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 42.0, 23, 19, spp=4)
    jittered = eqx.tree_at(lambda s: s.camera, scene, cam4)
    torus = eqx.tree_at(lambda s: s.geometry, scene, diffenv.Torus())
    f32_sphere = eqx.tree_at(lambda s: s.geometry, scene, _cast(scene.geometry, jnp.float32))
    for other in (jittered, torus, f32_sphere):
        assert kernel.case(other, p, None) is None
    for other in (jittered, torus):  # the pass in JAX, then the kernel shades it
        assert kernel.case(other, p, diffenv.geometry_pass(other)) is not None
        assert "diffenv_shade" in str(jax.make_jaxpr(lambda s: diffenv.render(s, p))(other))


def _render_derivatives(mode, monkeypatch, scene, p, w):
    """Reverse-mode derivatives of ``sum(w * render)`` in the camera's eye and the sphere's
    centre and radius, and the forward-mode derivative along ``t``."""
    monkeypatch.setenv(kernel.ENV, mode)

    def f(eye, centre, radius):  # a new function per call: traces are cached by function
        s = eqx.tree_at(lambda s: (s.camera.eye, s.geometry.center, s.geometry.radius), scene, (eye, centre, radius))
        return jnp.sum(w * diffenv.render(s, p))

    args = (scene.camera.eye, scene.geometry.center, scene.geometry.radius)
    t = (jnp.array([0.1, -0.2, 0.3]), jnp.array([0.2, 0.1, -0.1]), jnp.array(0.3))
    assert ("diffenv_shade" in str(jax.make_jaxpr(f)(*args))) == (mode == "auto")
    return jax.jit(jax.grad(f, argnums=(0, 1, 2)))(*args), jax.jit(lambda *a: jax.jvp(f, a, t)[1])(*args)


def test_camera_and_sphere_derivatives_equal_the_references(monkeypatch):
    """The pose's tangents take the reference's JVP (reverse mode by JAX's transposition of it)."""
    scene, p = _scene("dispersion"), PARAMS["dispersion"]
    w = jnp.asarray(np.random.default_rng(0).uniform(size=(19, 23, 3)))
    (ga, fa), (gb, fb) = _render_derivatives("auto", monkeypatch, scene, p, w), _render_derivatives("jax", monkeypatch, scene, p, w)
    for x, y in zip(ga, gb, strict=True):
        assert np.all(np.isfinite(x)) and np.abs(np.asarray(x)).max() > 1e-3
        np.testing.assert_allclose(x, y, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(fa, fb, rtol=1e-10)


def test_normal_terms_from_the_view_equal_those_from_the_given_rays():
    scene = _scene("dispersion")
    view, given = _cases(scene, PARAMS["dispersion"])
    rng = np.random.default_rng(1)
    target, sw = jnp.asarray(rng.uniform(size=(19, 23, 3))), jnp.asarray(rng.uniform(0.5, 1.0, size=(19, 23)))
    terms = eqx.filter_jit(kernel.normal_terms)
    for a, b in zip(terms(view, target, sw), terms(given, target, sw), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-13)


def test_the_kernel_refuses_a_view_of_the_wrong_size_or_with_ray_inputs():
    view, given = _cases(_scene("mirror"), PARAMS["mirror"])
    inputs, attrs, _ = kernel._view_inputs(view.cfg, view.view, view.table, view.prm)
    call = jax.ffi.ffi_call(kernel._target("shade", view.cfg, np.float64), jax.ShapeDtypeStruct((19 * 23, 3), np.float64))
    short_view = [*inputs[:6], inputs[6][:5], *inputs[7:]]  # inputs: dirs, normal, mask, inside, table, border, view, params
    with pytest.raises(Exception, match=r"the view must be eye, basis \(12\) and a sphere \(16\)"):
        jax.block_until_ready(call(*short_view, **attrs))
    with pytest.raises(Exception, match="rays from a view need spp 1, a height and no ray inputs"):
        jax.block_until_ready(call(given.directions.reshape(-1, 3), *inputs[1:], **attrs))
