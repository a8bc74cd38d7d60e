"""The renderer's component-wise fast path (shade_channel, render_planes, prepared textures).

The fast path evaluates the same formulas as :func:`diffenv.shading.shade` on separate vector
components; in float64 the two agree to rounding (summation order of the dot products differs),
so the tolerance is 1e-12 on values of order 1. Lookups near a texel-centre boundary could in
principle amplify a 1-ulp direction difference by the texel gradient times the face size
(~1e-13 here), still far below the tolerance.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffenv
from diffenv.geometry import Hits
from diffenv.sampling import prepare
from diffenv.shading import has_fast_path, shade, shade_channel

MODELS = {
    "skybox": diffenv.Skybox(),
    "mirror": diffenv.Mirror(),
    "glass": diffenv.Glass(0.7),
    "fresnel": diffenv.Fresnel(0.7, 0.1, 0.9, 2.0),
    "dispersion": diffenv.Dispersion(jnp.array([0.64, 0.67, 0.7]), 0.05, 1.2, 3.0),
}


def _random_hits(key, n=4000):
    """Random unit rays with random outward normals: Hits.build marks a hit as inside when the
    ray and the outward normal point the same way (about half of them)."""
    k1, k2, k4 = jax.random.split(key, 3)
    d = jax.random.normal(k1, (n, 3))
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    nrm = jax.random.normal(k2, (n, 3))
    nrm = nrm / jnp.linalg.norm(nrm, axis=-1, keepdims=True)
    mask = jax.random.uniform(k4, (n,)) < 0.8
    hits = Hits.build(mask, jnp.ones(n), jnp.zeros((n, 3)), d, nrm)
    return d, hits


def _cases():
    """Every model x filter x edges x TIR policy; the default run keeps each model once with the
    bilinear filter and seamless edges, plus one case of each other option (the rest: -m slow)."""
    core = {(m, "bilinear", "seamless", "reflect") for m in MODELS}
    core |= {
        ("dispersion", "nearest", "clamp", "black"),
        ("fresnel", "bilinear", "clamp", "black"),
        ("glass", "nearest", "seamless", "reflect"),
    }
    out = []
    for tir in ("reflect", "black"):
        for edges in ("clamp", "seamless"):
            for filt in ("nearest", "bilinear"):
                for model in MODELS:
                    marks = () if (model, filt, edges, tir) in core else (pytest.mark.slow,)
                    out.append(pytest.param(model, filt, edges, tir, marks=marks, id=f"{tir}-{edges}-{filt}-{model}"))
    return out


@pytest.mark.parametrize("model,filt,edges,tir", _cases())
def test_shade_channel_equals_shade(model, filt, edges, tir):
    env = diffenv.procedural_envmap(16, "checker")
    tex = prepare(env, filt, edges)
    d, hits = _random_hits(jax.random.PRNGKey(3))
    params = MODELS[model]
    assert has_fast_path(params, tex)
    ref = shade(params, tex, d, hits, tir=tir)
    for c in range(3):
        got = shade_channel(params, tex, d, hits, c, tir=tir)
        np.testing.assert_allclose(got, ref[..., c], rtol=0, atol=1e-12)
    both = shade_channel(params, tex, d, hits, jnp.arange(3)[:, None], tir=tir)
    np.testing.assert_allclose(jnp.moveaxis(both, 0, -1), ref, rtol=0, atol=1e-12)


def test_random_hits_cover_inside_outside_and_tir():
    # Guards the helper above: the random hits must include inside and outside hits and TIR rays.
    d, hits = _random_hits(jax.random.PRNGKey(3))
    assert bool(jnp.any(hits.inside)) and bool(jnp.any(~hits.inside))
    N = jnp.where(hits.inside[:, None], -hits.normal, hits.normal)
    cos = jnp.sum(N * d, -1)
    k = 1 - (1 / 0.7) ** 2 * (1 - cos**2)
    assert bool(jnp.any(hits.inside & (k < 0))), "no total internal reflection among the inside hits"


def test_no_fast_path_for_trilinear_glossy_or_two_interfaces():
    env = diffenv.procedural_envmap(8, "checker")
    assert not has_fast_path(diffenv.Mirror(), prepare(env, "trilinear"))
    assert not has_fast_path(diffenv.Glossy(), prepare(env))
    assert not has_fast_path(diffenv.Glass(0.7), prepare(env), interfaces=2)


def _scene(model, **kw):
    env = diffenv.procedural_envmap(16, "studio")
    cam = diffenv.Camera.look_at((0.3, 0.5, 3.5), (0, 0, 0), (0, 1, 0), 35, 24, 20)
    return diffenv.Scene(cam, diffenv.Sphere(), env, model, **kw)


@pytest.mark.parametrize(
    "model,kw",
    [
        ("dispersion", dict(edges="seamless")),
        ("mirror", dict(filter="nearest")),
        ("glass", dict(filter="trilinear")),  # general path
        ("fresnel", dict(interfaces=2)),  # general path
    ],
)
def test_render_planes_equal_render(model, kw):
    scene = _scene(model, **kw)
    img = diffenv.render(scene, MODELS[model])
    planes = diffenv.render_planes(scene, MODELS[model])
    assert all(p.shape == (20, 24) for p in planes)
    np.testing.assert_allclose(jnp.stack(planes, -1), img, rtol=0, atol=1e-12)
    # Asking for one channel gives that plane and None for the others, on both paths.
    only = diffenv.render_planes(scene, MODELS[model], channels=(1,))
    assert only[0] is None and only[2] is None
    np.testing.assert_allclose(only[1], img[..., 1], rtol=0, atol=1e-12)


@pytest.mark.parametrize("channels", [(), (3,), (0, -1)])
def test_render_planes_rejects_channels_outside_rgb(channels):
    with pytest.raises(diffenv.InputError, match="channels must name planes among 0, 1, 2"):
        diffenv.render_planes(_scene("mirror"), MODELS["mirror"], channels=channels)


def test_prepared_texture_gives_the_same_image_and_gradient():
    scene = _scene("dispersion", edges="seamless")
    tex = diffenv.prepare_texture(scene)
    gp = diffenv.geometry_pass(scene)
    p = MODELS["dispersion"]
    np.testing.assert_array_equal(diffenv.render(scene, p, gp, tex), diffenv.render(scene, p, gp))

    def loss(eta, t):
        return jnp.sum(diffenv.render(scene, diffenv.Dispersion(eta, 0.05, 1.2, 3.0), gp, t) ** 2)

    eta = jnp.array([0.64, 0.67, 0.7])
    np.testing.assert_allclose(jax.grad(loss)(eta, tex), jax.grad(loss)(eta, None), rtol=1e-12)


def test_texture_for_another_filter_is_rejected():
    scene = _scene("mirror")
    tex = prepare(scene.envmap, "nearest", "clamp")
    with pytest.raises(diffenv.InputError, match="texture.*nearest.*bilinear"):
        diffenv.render(scene, None, None, tex)


def test_render_planes_eta_derivative_matches_central_differences():
    # Forward and reverse mode through the fast path against central FD (float64, h = 1e-6:
    # truncation ~h^2 * f''' and rounding ~1e-16/h, both far below the 1e-6 tolerance).
    scene = _scene("dispersion", edges="seamless")
    gp = diffenv.geometry_pass(scene)

    def f(e):
        planes = diffenv.render_planes(scene, diffenv.Dispersion(jnp.array([e, 0.67, 0.7]), 0.05, 1.2, 3.0), gp)
        return jnp.sum(planes[0] * jnp.linspace(0, 1, planes[0].size).reshape(planes[0].shape))

    e0, h = 0.64, 1e-6
    fd = (f(e0 + h) - f(e0 - h)) / (2 * h)
    _, jvp = jax.jvp(f, (e0,), (1.0,))
    np.testing.assert_allclose(jvp, fd, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(jax.grad(f)(e0), fd, rtol=1e-6, atol=1e-9)
