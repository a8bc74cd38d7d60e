"""The mesh hit search: Embree (through jax.pure_callback) and the JAX brute force.

Both must find the same triangles as trimesh's own Embree query, honour ``t_min``, never serve a
stale BVH, and let every JAX transformation (jit, vmap, jvp, vjp) through the callback.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import diffenv
from diffenv.geometry import mesh as mesh_mod

needs_embree = pytest.mark.skipif(not diffenv.geometry.embree_available(), reason="embreex not installed")

intersect = eqx.filter_jit(lambda m, o, d, t_min=0.0: m.intersect(o, d, t_min))


def _rays(n, seed=0, target=(0.0, 0.0, 0.0), spread=0.8, dist=4.0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    q = rng.normal(size=(n, 3)) * spread
    return np.asarray(target) + q - dist * d, d


def _torus_mesh():
    return trimesh.creation.torus(major_radius=1.0, minor_radius=0.4, major_sections=48, minor_sections=24)


@needs_embree
def test_embree_search_matches_trimesh_intersects_first():
    tm = _torus_mesh()
    m = diffenv.Mesh.from_trimesh(tm, backend="embree")
    o, d = _rays(20000)
    h = intersect(m, jnp.asarray(o), jnp.asarray(d))
    ref = m.to_trimesh().ray.intersects_first(o, d)
    prim = np.asarray(h.prim)
    agree = (prim == ref).mean()
    assert 0.3 < (ref >= 0).mean() < 0.9
    print(f"embree search vs trimesh intersects_first: {agree:.5f} of rays agree")
    assert agree > 0.999  # differences only at shared edges (float32 ties)
    np.testing.assert_array_equal(prim >= 0, ref >= 0)


@needs_embree
def test_embree_and_jax_backends_agree():
    tm = _torus_mesh()
    o, d = _rays(3000, seed=1)
    he = intersect(diffenv.Mesh.from_trimesh(tm, backend="embree"), jnp.asarray(o), jnp.asarray(d))
    hj = intersect(diffenv.Mesh.from_trimesh(tm, backend="jax"), jnp.asarray(o), jnp.asarray(d))
    same = np.asarray(he.prim == hj.prim)
    assert same.mean() > 0.998
    np.testing.assert_array_equal(np.asarray(he.mask), np.asarray(hj.mask))
    both = same & np.asarray(he.mask)
    np.testing.assert_allclose(np.asarray(he.t)[both], np.asarray(hj.t)[both], rtol=0, atol=1e-12)
    # Where the triangles differ the rays pass through a shared edge: same t either way.
    diff = ~same & np.asarray(he.mask)
    np.testing.assert_allclose(np.asarray(he.t)[diff], np.asarray(hj.t)[diff], atol=1e-6)


@needs_embree
@pytest.mark.parametrize("backend", ["embree", "jax"])
def test_t_min_skips_the_starting_surface(backend):
    # Rays leaving an icosphere's surface inward must find the far side, not their own triangle.
    m = diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=3), backend=backend)
    o, d = _rays(2000, seed=2, spread=0.3)
    h0 = intersect(m, jnp.asarray(o), jnp.asarray(d))
    assert bool(h0.mask.mean() > 0.9)
    h1 = intersect(m, h0.position, jnp.asarray(d), 1e-5 * m.scale)
    ok = np.asarray(h0.mask)
    assert bool(h1.mask[ok].all()) and bool(h1.inside[ok].all())
    assert float(h1.t[ok].min()) > 1e-3
    assert bool(jnp.all(h1.prim[ok] != h0.prim[ok]))


@needs_embree
def test_threaded_embree_query_equals_single_thread(monkeypatch):
    m = diffenv.Mesh.from_trimesh(_torus_mesh(), backend="embree")
    o, d = _rays(3 * mesh_mod._EMBREE_CHUNK + 17, seed=3)  # several chunks and a ragged tail
    bvh = mesh_mod._embree_bvh(np.asarray(m.vertices), np.asarray(m.faces))
    monkeypatch.setattr(mesh_mod, "_EMBREE_THREADS", 1)
    monkeypatch.delenv("DIFFENV_EMBREE_THREADS", raising=False)
    one = bvh.first(o, d, 0.0)
    monkeypatch.setattr(mesh_mod, "_EMBREE_THREADS", 3)
    three = bvh.first(o, d, 0.0)
    np.testing.assert_array_equal(one, three)
    assert (one >= 0).any()


@needs_embree
def test_float32_and_float64_rays_find_the_same_triangles():
    tm = _torus_mesh()
    m64 = diffenv.Mesh.from_trimesh(tm, backend="embree")
    m32 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, m64)
    o, d = _rays(5000, seed=4)
    h64 = intersect(m64, jnp.asarray(o), jnp.asarray(d))
    h32 = intersect(m32, jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32))
    assert h32.t.dtype == jnp.float32
    assert float(jnp.mean(h32.prim == h64.prim)) > 0.999


@needs_embree
def test_bvh_cache_follows_the_vertices_not_the_object():
    tm = trimesh.creation.icosphere(subdivisions=2)
    m = diffenv.Mesh.from_trimesh(tm, backend="embree")
    o = jnp.asarray([[0.0, 0.0, 5.0], [3.0, 0.0, 5.0]])
    d = jnp.asarray([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    h = intersect(m, o, d)
    np.testing.assert_array_equal(np.asarray(h.mask), [True, False])
    a = mesh_mod._embree_bvh(np.asarray(m.vertices), np.asarray(m.faces))
    assert mesh_mod._embree_bvh(np.asarray(m.vertices).copy(), np.asarray(m.faces).copy()) is a
    # The same pytree structure with moved vertices (as a fit that moves the mesh would make it):
    # the jitted function is reused and the search must see the new vertices.
    moved = eqx.tree_at(lambda q: q.vertices, m, m.vertices + jnp.asarray([3.0, 0.0, 0.0]))
    h2 = intersect(moved, o, d)
    np.testing.assert_array_equal(np.asarray(h2.mask), [False, True])
    np.testing.assert_allclose(float(h2.t[1]), 4.0, atol=0.05)


@needs_embree
def test_empty_ray_batch():
    m = diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=1), backend="embree")
    h = intersect(m, jnp.zeros((0, 3)), jnp.zeros((0, 3)))
    assert h.mask.shape == (0,)


@needs_embree
def test_transforms_through_the_embree_callback():
    # Derivatives with respect to the vertices need t_min = rel_eps * scale (a function of the
    # vertices) to carry no tangent into pure_callback (regression: "Pure callbacks do not
    # support JVP"), and must match finite differences away from triangle edges.
    m = diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=2), smooth=True, backend="embree")
    o, d = _rays(400, seed=5, spread=0.3)
    o, d = jnp.asarray(o), jnp.asarray(d)

    @jax.jit
    def f(v):
        mm = eqx.tree_at(lambda q: q.vertices, m, v)
        h = mm.intersect(o, d, 1e-5 * mm.scale)
        return jnp.sum(jnp.where(h.mask, h.t + h.normal[..., 0], 0.0))

    v0 = m.vertices
    dv = jnp.asarray(np.random.default_rng(6).normal(size=v0.shape))
    _, jv = jax.jvp(f, (v0,), (dv,))
    g = jax.grad(f)(v0)
    np.testing.assert_allclose(float(jnp.sum(g * dv)), float(jv), rtol=1e-9)
    eps = 1e-6
    fd = (f(v0 + eps * dv) - f(v0 - eps * dv)) / (2 * eps)
    print(f"vertex directional derivative: jvp {float(jv):.8g}, FD {float(fd):.8g}")
    np.testing.assert_allclose(float(jv), float(fd), rtol=1e-5)
    # vmap over ray batches (the callback runs once per batch element) and over a scalar offset.
    ob = jnp.stack([o, o + jnp.asarray([0.05, 0.0, 0.0])])
    hb = jax.vmap(lambda oo: m.intersect(oo, d))(ob)
    np.testing.assert_array_equal(np.asarray(hb.prim[1]), np.asarray(m.intersect(ob[1], d).prim))
    ts = jax.vmap(lambda s: jnp.sum(jnp.where((h := m.intersect(o + s, d)).mask, h.t, 0.0)))(jnp.asarray([0.0, 0.01]))
    assert np.all(np.isfinite(np.asarray(ts)))
