"""The two-interface paths on the hit rays only (diffenv.inside.HitRays) and on vector components.

``HitRays`` gathers the rays that hit the object to the front of the batch, runs the internal
path on chunks of them (skipping chunks of misses) and scatters the results back. These tests
compare it with the same path run on the whole batch (``compact=False``), for values and for
forward and reverse derivatives, on small images split into many chunks, and check that a
render does not depend on the chunking.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import diffenv
from diffenv import dielectric as diel
from diffenv import inside, kernel, shading
from diffenv.inside import HitRays


@pytest.fixture(autouse=True)
def _reference_path(monkeypatch):
    """The pure-JAX paths these tests are about: on the CPU the fused kernel would otherwise
    render the sphere's two interfaces itself (tests/test_kernel_interfaces.py), without HitRays."""
    monkeypatch.setenv(kernel.ENV, "jax")


def _rays(n_side=13, spp=2, seed=0):
    rng = np.random.default_rng(seed)
    mask = rng.uniform(size=(spp, n_side, n_side)) < 0.35
    x = rng.normal(size=(spp, n_side, n_side, 3))
    return jnp.asarray(mask), jnp.asarray(x)


# One chunk per ray and several rays per chunk by default; 7 and one chunk for all with -m slow.
@pytest.mark.parametrize("chunk_rays", [1, pytest.param(7, marks=pytest.mark.slow), 64, pytest.param(10_000, marks=pytest.mark.slow)])
def test_hit_rays_equals_the_whole_batch_where_selected(monkeypatch, chunk_rays):
    monkeypatch.setattr(inside, "MAX_CHUNKS", 10_000)  # chunk_rays=1: one chunk per ray
    mask, x = _rays()

    def fn(xs):
        a, b = xs
        plane = jnp.sin(a[..., 0]) * b + a[..., 1] ** 2
        first = jnp.stack([plane, 2 * plane, a[..., 2]])  # channel-first (3, *batch)
        return plane, first, b > 0

    xs = (x, jnp.cos(x[..., 2]))
    want = fn(xs)
    got = HitRays(mask, xs, compact=True, chunk_rays=chunk_rays).map(fn)
    m = np.asarray(mask)
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape and g.dtype == w.dtype
        # the same formulas, compiled apart: equal to rounding (XLA may vectorise sin differently)
        np.testing.assert_allclose(np.asarray(g)[..., m], np.asarray(w)[..., m], rtol=1e-14, atol=1e-15)
    for g, w in zip(HitRays(mask, xs, compact=False).map(fn), want, strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))  # fn on the batch as given


def test_hit_rays_traces_fn_once():
    # The output structure and the scan's branch replay one trace of fn (the internal paths are
    # long to trace: a second trace would cost a first fit as much again).
    mask, x = _rays()
    traces = []

    def fn(a):
        traces.append(a.shape)
        return jnp.sin(a[..., 0])

    jax.jit(lambda x: HitRays(mask, x, chunk_rays=16).map(fn))(x)
    assert len(traces) == 1, traces


def test_hit_rays_with_no_hit_and_all_hits():
    _, x = _rays()
    fn = lambda a: jnp.exp(a[..., 0]) + 1.0
    none = HitRays(jnp.zeros(x.shape[:-1], bool), x, chunk_rays=16).map(fn)
    np.testing.assert_array_equal(np.asarray(none), 0.0)  # every chunk skipped
    every = HitRays(jnp.ones(x.shape[:-1], bool), x, chunk_rays=16).map(fn)
    np.testing.assert_allclose(np.asarray(every), np.asarray(fn(x)), rtol=1e-14)


def test_hit_rays_derivatives_match_the_whole_batch():
    mask, x = _rays(seed=1)
    m = np.asarray(mask)

    def f(x, c, compact):
        fn = lambda a: jnp.sin(c * a[..., 0]) * a[..., 1] + c**2
        return jnp.sum(jnp.where(mask, HitRays(mask, x, compact=compact, chunk_rays=9).map(fn), 0.0))

    for argnums in (0, 1):
        g1 = jax.grad(f, argnums)(x, 0.7, True)
        g0 = jax.grad(f, argnums)(x, 0.7, False)
        np.testing.assert_allclose(np.asarray(g1), np.asarray(g0), rtol=1e-12, atol=1e-14)
    t = jnp.asarray(np.random.default_rng(2).normal(size=x.shape))
    _, j1 = jax.jvp(lambda x: f(x, 0.7, True), (x,), (t,))
    _, j0 = jax.jvp(lambda x: f(x, 0.7, False), (x,), (t,))
    np.testing.assert_allclose(float(j1), float(j0), rtol=1e-12)
    assert m.any() and not m.all()


class _Whole(HitRays):
    """HitRays that never compacts: the internal paths on the whole batch."""

    def __init__(self, mask, xs, compact=True, chunk_rays=None):
        super().__init__(mask, xs, compact=False)


def _scenes():
    env = diffenv.procedural_envmap(16, "studio")
    cam = diffenv.Camera.look_at((0.3, 0.5, 3.5), (0, 0, 0), (0, 1, 0), 40, 14, 12, spp=2)
    inner = diffenv.Camera.look_at((0.1, 0.2, 0.3), (0, 0, -1), (0, 1, 0), 60, 10, 10)
    sph = diffenv.Sphere((0.05, -0.02, 0.0), 1.0)
    tor = diffenv.Torus((0.0, 0.0, 0.0), (0.3, 1.0, 0.2), 0.8, 0.35)
    ico = diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=1, radius=1.0))
    disp = {"eta": [0.64, 0.66, 0.69], "bias": 0.05, "scale": 0.9, "power": 3.0}
    out = []
    for geo_name, geo, c in (("sphere", sph, cam), ("sphere, camera inside", sph, inner), ("torus", tor, cam), ("icosphere", ico, cam)):
        out += [
            (f"{geo_name} glass", diffenv.Scene(c, geo, env, "glass", interfaces=2, max_bounces=3), {"eta": 0.67}),
            (f"{geo_name} dispersion", diffenv.Scene(c, geo, env, "dispersion", interfaces=2, exit="fresnel", tir="black"), disp),
            (f"{geo_name} dielectric", diffenv.Scene(c, geo, env, "dielectric", interfaces=2, max_bounces=2), {"eta": [0.64, 0.66, 0.69]}),
            (f"{geo_name} dielectric scalar", diffenv.Scene(c, geo, env, "dielectric", interfaces=2, tir="black"), {"eta": 0.66}),
        ]
    return out


# In the default run: a sphere seen from inside (the dielectric chain; the exit path with a
# Fresnel exit and TIR black) and a mesh's glass path (primitive indices, internal reflections);
# the others (the torus, every model on every shape) compile for minutes in all: -m slow.
# The default run keeps one sphere and one mesh case (the others, the dispersion among them, run with -m slow).
_DEFAULT = ("sphere, camera inside dielectric scalar", "icosphere glass")


@pytest.mark.parametrize(
    "name,scene,params",
    [pytest.param(*s, id=s[0], marks=() if s[0] in _DEFAULT else pytest.mark.slow) for s in _scenes()],
)
def test_renders_do_not_depend_on_the_chunking(monkeypatch, name, scene, params):
    render = lambda: np.asarray(jax.jit(lambda p: diffenv.render(scene, p))(params))
    monkeypatch.setattr(inside, "CHUNK_RAYS", 37)  # many chunks, the last one partly padded
    chunked = render()
    monkeypatch.setattr(shading, "HitRays", _Whole)
    monkeypatch.setattr(diel, "HitRays", _Whole)
    whole = render()
    assert np.all(np.isfinite(chunked))
    np.testing.assert_allclose(chunked, whole, rtol=0, atol=1e-12, err_msg=name)


@pytest.mark.slow  # ~60 s and ~85 s of compiles on two cores
@pytest.mark.parametrize("model", ["fresnel", "dielectric"])
def test_derivatives_through_the_chunks_match_the_whole_batch(monkeypatch, model):
    # Scalar eta and no internal reflection: reverse mode through the dielectric's chain compiles
    # for minutes with RGB eta and the default four.
    env = diffenv.procedural_envmap(16, "studio")
    cam = diffenv.Camera.look_at((0.3, 0.5, 3.5), (0, 0, 0), (0, 1, 0), 40, 12, 12)
    extra = {"bias": 0.05, "scale": 0.9, "power": 3.0} if model == "fresnel" else {}

    def loss(eta, radius, faces):
        sphere = diffenv.Sphere((0.0, 0.0, 0.0), radius)
        sc = diffenv.Scene(cam, sphere, diffenv.CubeMap(faces), model, interfaces=2, max_bounces=0)
        return jnp.sum(diffenv.render(sc, {"eta": eta, **extra}) ** 2)

    args = (jnp.asarray(0.66), jnp.asarray(1.0), env.faces)
    tangents = (jnp.asarray(1.0), jnp.asarray(0.5), jnp.ones_like(env.faces))

    def derivatives():
        # Reverse mode in eta and the radius; forward mode (what the fits use) in the texels too.
        return jax.jit(jax.grad(loss, argnums=(0, 1)))(*args), jax.jit(lambda *a: jax.jvp(loss, a, tangents)[1])(*args)

    monkeypatch.setattr(inside, "CHUNK_RAYS", 29)
    g1, t1 = derivatives()
    monkeypatch.setattr(shading, "HitRays", _Whole)
    monkeypatch.setattr(diel, "HitRays", _Whole)
    g0, t0 = derivatives()
    for a, b in zip(g1, g0, strict=True):
        assert np.all(np.isfinite(np.asarray(a)))
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(float(t1), float(t0), rtol=1e-9)
    assert float(jnp.abs(g1[0])) > 0 and float(jnp.abs(g1[1])) > 0


def test_trace_through_skips_no_needed_bounce():
    """The passes after the first run only while a ray is still inside: none that a ray needs is
    skipped (whether idle passes are skipped is not visible in the result). In an icosahedron of a
    high index (critical angle 25 degrees) rays leave after 0 to 6 internal reflections: with
    fewer allowed, every ray that left within them leaves the same way, and the others are trapped."""
    ico = diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=0, radius=1.0), smooth=False)
    rng = np.random.default_rng(3)
    d = rng.normal(size=(400, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = jnp.asarray(rng.uniform(-0.3, 0.3, size=(400, 3)))
    trace = jax.jit(lambda mb: shading.trace_through(ico, o, jnp.asarray(d), 1 / 2.4, max_bounces=mb), static_argnums=0)
    full = trace(6)
    b = np.asarray(full.bounces)
    assert all((b == k).any() for k in range(8)), np.bincount(b)  # 7: still trapped after 6
    for mb in (0, 2, 4):
        th = trace(mb)
        np.testing.assert_array_equal(np.asarray(th.bounces), np.minimum(b, mb + 1))
        left = b <= mb
        for field in ("direction", "position", "weight", "exited", "lost", "prim"):
            np.testing.assert_allclose(np.asarray(getattr(th, field))[left], np.asarray(getattr(full, field))[left], rtol=1e-12, atol=1e-14)
        np.testing.assert_array_equal(np.asarray(th.trapped), ~left)


def test_forward_derivatives_through_the_chunks_match_the_whole_batch(monkeypatch):
    """What the fits differentiate (forward mode in eta and the pose); the slow test above adds
    reverse mode, the texels and the dielectric."""
    env = diffenv.procedural_envmap(16, "studio")
    cam = diffenv.Camera.look_at((0.3, 0.5, 3.5), (0, 0, 0), (0, 1, 0), 40, 12, 12)

    def planes(eta, radius):
        # One scalar eta (the fresnel model): one internal path serves the three planes (the
        # per-channel paths are the same code, three times: the slow tests run them).
        sc = diffenv.Scene(cam, diffenv.Sphere((0.0, 0.0, 0.0), radius), env, "fresnel", interfaces=2, max_bounces=1)
        return diffenv.render_planes(sc, {"eta": eta, "bias": 0.05, "scale": 0.9, "power": 3.0})

    tangents = (jnp.asarray(1.0), jnp.asarray(0.3))
    f = lambda: jax.jit(lambda e, r: jax.jvp(planes, (e, r), tangents))(jnp.asarray(0.66), 1.0)
    monkeypatch.setattr(inside, "CHUNK_RAYS", 29)
    (p1, t1) = f()
    monkeypatch.setattr(shading, "HitRays", _Whole)
    (p0, t0) = f()
    for a, b in zip((*p1, *t1), (*p0, *t0), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-14)
    assert all(float(jnp.max(jnp.abs(t))) > 0 for t in t1)


def test_an_explicit_lod_scalar_or_per_ray():
    """A scalar ``lod`` runs the chain on the hit rays only; a per-ray ``lod`` (the batch's
    shape, which a chunk does not have) on the whole batch. Both give the same colours."""
    env = diffenv.procedural_envmap(16, "studio")
    cam = diffenv.Camera.look_at((0.3, 0.5, 3.5), (0, 0, 0), (0, 1, 0), 40, 9, 8)
    scene = diffenv.Scene(cam, diffenv.Sphere(), env, "dielectric", filter="trilinear", interfaces=2, max_bounces=1)
    gp, tex = diffenv.geometry_pass(scene), diffenv.prepare_texture(scene)
    params = diffenv.Dielectric(jnp.asarray(0.66))
    batch = gp.directions.shape[:-1]

    @jax.jit
    def both(lod_scalar, lod_rays):
        kw = dict(interfaces=2, geometry=scene.geometry, max_bounces=1)
        return (
            shading.shade(params, tex, gp.directions, gp.hits, lod=lod_scalar, **kw),
            shading.shade(params, tex, gp.directions, gp.hits, lod=lod_rays, **kw),
        )

    assert inside.compactable(tex, 1.5) and not inside.compactable(tex, jnp.full(batch, 1.5))
    a, b = both(jnp.asarray(1.5), jnp.full(batch, 1.5))
    assert np.asarray(gp.hits.mask).any()
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=1e-15)


def test_an_image_without_a_hit_shows_the_environment():
    # Every chunk skipped: the misses' colour is the environment along the primary rays.
    env = diffenv.procedural_envmap(16, "studio")
    cam = diffenv.Camera.look_at((0.0, 0.0, 3.5), (0.0, 0.0, 10.0), (0, 1, 0), 40, 8, 6)  # looking away
    glass = diffenv.Scene(cam, diffenv.Sphere(), env, "dielectric", interfaces=2, max_bounces=0)
    sky = diffenv.Scene(cam, None, env, "skybox")
    got = np.asarray(eqx.filter_jit(diffenv.render)(glass, diffenv.Dielectric(jnp.asarray(0.66))))
    # The skybox render takes the fused CPU kernel (diffenv.kernel), which may round a face
    # coordinate differently from XLA's code by an ulp (FMA contraction): equal to rounding.
    np.testing.assert_allclose(got, np.asarray(diffenv.render(sky, diffenv.Skybox())), rtol=0, atol=1e-14)
