"""Ray intersection: sphere, torus, plane and meshes against closed forms and independent solvers."""

import _reference as ref
import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import diffenv
from diffenv import Camera, Mesh, Plane, Sphere, Torus
from diffenv.geometry import embree_available


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@eqx.filter_jit
def _intersect(geom, o, d, t_min):
    return geom.intersect(o, d, t_min)


def _hits(geom, o, d, t_min=0.0):
    """Hits as numpy arrays. Ray batches are padded to a few fixed sizes so that each geometry
    type compiles once or twice for the whole module (a torus compile takes seconds)."""
    o = np.broadcast_to(np.asarray(o, float), np.shape(d))
    d = np.asarray(d, float)
    shape = d.shape[:-1]
    n = int(np.prod(shape))
    size = next(b for b in (64, 1024, 1 << 30) if b >= n) if n <= 1024 else n
    pad = lambda x, fill: np.concatenate([x.reshape(-1, 3), np.broadcast_to(fill, (size - n, 3))])  # noqa: E731
    h = _intersect(geom, jnp.asarray(pad(o, [0.0, 0.0, 100.0])), jnp.asarray(pad(d, [0.0, 0.0, 1.0])), jnp.asarray(t_min, float))
    out = {}
    for k in ("mask", "t", "position", "normal", "inside", "prim"):
        v = np.asarray(getattr(h, k))[:n]
        out[k] = v.reshape(shape + v.shape[1:])
    return out


# -- sphere ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sphere_rays():
    rng = np.random.default_rng(31)
    o = rng.uniform(-4, 4, size=(600, 3))
    o = o[np.linalg.norm(o - [0.2, -0.1, 0.3], axis=-1) > 1.5]  # outside the sphere
    aim = rng.uniform(-1.6, 1.6, size=o.shape) + [0.2, -0.1, 0.3]
    return o, _unit(aim - o)


def test_sphere_hits_match_closed_form(sphere_rays):
    o, d = sphere_rays
    c, r = np.array([0.2, -0.1, 0.3]), 1.3
    h = _hits(Sphere(c, r), o, d)
    want = [ref.sphere_hit(oi, di, c, r) for oi, di in zip(o, d, strict=True)]
    want_mask = np.array([w is not None for w in want])
    assert 0.2 < want_mask.mean() < 0.9  # both hits and misses are exercised
    np.testing.assert_array_equal(h["mask"], want_mask)
    t_want = np.array([w for w in want if w is not None])
    # float64: the cancellation-free root vs the textbook one; both are accurate to ~1e-15 * |t|.
    np.testing.assert_allclose(h["t"][want_mask], t_want, rtol=1e-12)
    p = o[want_mask] + t_want[:, None] * d[want_mask]
    np.testing.assert_allclose(h["position"][want_mask], p, atol=1e-12)
    np.testing.assert_allclose(h["normal"][want_mask], (p - c) / r, atol=1e-12)
    assert not h["inside"].any()
    # Misses carry the documented neutral values.
    assert np.all(np.isinf(h["t"][~want_mask]))
    np.testing.assert_array_equal(h["normal"][~want_mask], np.broadcast_to([0.0, 0.0, 1.0], (int((~want_mask).sum()), 3)))
    np.testing.assert_array_equal(h["position"][~want_mask], o[~want_mask])
    assert np.all(h["prim"] == -1)


def test_sphere_hit_from_inside_is_the_far_root():
    rng = np.random.default_rng(32)
    d = _unit(rng.normal(size=(50, 3)))
    o = np.broadcast_to([0.1, 0.2, -0.1], d.shape)
    h = _hits(Sphere([0.0, 0.0, 0.0], 2.0), o, d)
    assert h["mask"].all() and h["inside"].all()
    want = np.array([ref.sphere_hit(oi, di, [0, 0, 0], 2.0) for oi, di in zip(o, d, strict=True)])
    np.testing.assert_allclose(h["t"], want, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(h["position"], axis=-1), 2.0, atol=1e-12)
    # The stored normal stays outward: it points along the ray when leaving.
    assert np.all(np.sum(h["normal"] * d, axis=-1) > 0)


def test_sphere_hit_at_the_centre_on_axis_hand_checked():
    h = _hits(Sphere([0.0, 0.0, 0.0], 1.0), [[0.0, 0.0, 5.0], [0.0, 0.0, 0.0]], [[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(h["t"], [4.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(h["normal"], [[0, 0, 1], [1, 0, 0]], atol=1e-15)


def test_sphere_tangent_ray_hits_and_a_slightly_offset_ray_misses():
    h = _hits(Sphere([0.0, 0.0, 0.0], 1.0), [[1.0, 0.0, 5.0], [1.0 + 1e-9, 0.0, 5.0]], [[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    np.testing.assert_array_equal(h["mask"], [True, False])
    np.testing.assert_allclose(h["t"][0], 5.0, atol=1e-12)
    np.testing.assert_allclose(h["normal"][0], [1.0, 0.0, 0.0], atol=1e-12)


def test_sphere_behind_the_ray_and_t_min_are_respected():
    s = Sphere([0.0, 0.0, 0.0], 1.0)
    h = _hits(s, [[0.0, 0.0, 5.0]], [[0.0, 0.0, 1.0]])  # the sphere is behind
    assert not h["mask"][0]
    # A ray starting on the surface, leaving it: the hit at t = 0 is excluded by t_min.
    h = _hits(s, [[0.0, 0.0, 1.0]], [[0.0, 0.0, 1.0]], t_min=1e-6)
    assert not h["mask"][0]
    h = _hits(s, [[0.0, 0.0, 1.0]], [[0.0, 0.0, -1.0]], t_min=1e-6)  # goes through: far side
    assert h["mask"][0] and h["t"][0] == pytest.approx(2.0, abs=1e-12)


@pytest.mark.parametrize("radius", [0.0, -1.0, np.inf, np.nan])
def test_sphere_rejects_non_positive_or_non_finite_radius(radius):
    with pytest.raises(diffenv.InputError, match="sphere.radius"):
        Sphere([0.0, 0.0, 0.0], radius)


def test_sphere_rejects_bad_centre():
    with pytest.raises(diffenv.InputError, match="sphere.center"):
        Sphere([0.0, 0.0], 1.0)


# Regression (issue 14): a sphere of radius or centre 1e308 was accepted and a fit then "succeeded".
@pytest.mark.parametrize(
    "center,radius,field,what",
    [
        ([0.0, 0.0, 0.0], 1e308, "sphere.radius", "[1e-6, 1e6], got 1e308"),
        ([0.0, 0.0, 0.0], 1e-9, "sphere.radius", "[1e-6, 1e6], got 1e-9"),
        ([1e308, 0.0, 0.0], 1.0, "sphere.center", "|x| <= 1e6, got [1e308, 0, 0]"),
        ([0.0, -2e6, 0.0], 1.0, "sphere.center", "|x| <= 1e6"),
        ([np.nan, 0.0, 0.0], 1.0, "sphere.center", "finite"),
    ],
)
def test_sphere_numbers_are_bounded(center, radius, field, what):
    with pytest.raises(diffenv.InputError) as e:
        Sphere(center, radius)
    assert str(e.value).startswith(field + ":") and what in str(e.value), str(e.value)


def test_sphere_at_the_limits_is_accepted():
    s = Sphere([1e6, -1e6, 0.0], 1e6)
    assert float(s.radius) == 1e6
    assert float(Sphere([0.0, 0.0, 0.0], 1e-6).radius) == 1e-6


# -- torus ----------------------------------------------------------------------------------------

TORI = [
    dict(center=[0.0, 0.0, 0.0], axis=[0.0, 1.0, 0.0], major=1.0, minor=0.4),
    dict(center=[0.3, -0.2, 0.1], axis=[1.0, 2.0, 0.5], major=1.5, minor=0.3),
]


def _torus_reference(o, d, tor):
    """First root t > 0 from numpy.roots, or None; ``ok`` is False where the case is ill-conditioned."""
    real, imag_gap, quartic = ref.torus_roots(o, d, tor["center"], tor["axis"], tor["major"], tor["minor"])
    pos = real[real > 1e-9]
    deriv = np.polynomial.polynomial.polyder(quartic)
    if pos.size:
        t = pos[0]
        # Skip near-tangent hits (double roots): there the two solvers may disagree on hit/miss.
        ok = abs(np.polynomial.polynomial.polyval(t, deriv)) > 1e-3 * (1 + abs(quartic).max())
        return t, ok and (pos.size < 2 or pos[1] - pos[0] > 1e-4)
    return None, imag_gap > 1e-3


@pytest.mark.parametrize("tor", TORI, ids=["y-axis", "tilted"])
def test_torus_hits_match_numpy_quartic_roots(tor):
    rng = np.random.default_rng(33)
    c = np.asarray(tor["center"])
    o = c + _unit(rng.normal(size=(400, 3))) * rng.uniform(2.5, 5.0, size=(400, 1))
    aim = c + rng.uniform(-1.8, 1.8, size=o.shape)
    d = _unit(aim - o)
    h = _hits(Torus(**tor), o, d)
    want = [_torus_reference(oi, di, tor) for oi, di in zip(o, d, strict=True)]
    ok = np.array([w[1] for w in want])
    want_mask = np.array([w[0] is not None for w in want])
    assert ok.mean() > 0.95 and 0.2 < want_mask.mean() < 0.8
    np.testing.assert_array_equal(h["mask"][ok], want_mask[ok])
    sel = ok & want_mask
    t_want = np.array([w[0] for w in want])[sel].astype(float)
    # Bisection to float64 resolution plus a Newton polish: t agrees with np.roots to ~1e-9
    # (np.roots' own error on these well-separated roots is ~1e-12 relative).
    np.testing.assert_allclose(h["t"][sel], t_want, rtol=1e-8, atol=1e-9)
    p = o[sel] + t_want[:, None] * d[sel]
    nrm = np.array([ref.torus_normal(pi, tor["center"], tor["axis"], tor["major"]) for pi in p])
    np.testing.assert_allclose(h["normal"][sel], nrm, atol=1e-7)
    assert not h["inside"][sel].any()


def test_torus_hit_from_inside_the_tube():
    tor = TORI[0]
    rng = np.random.default_rng(34)
    d = _unit(rng.normal(size=(100, 3)))
    o = np.broadcast_to([1.05, 0.1, 0.0], d.shape)  # inside the tube (distance 0.11 from the core circle)
    h = _hits(Torus(**tor), o, d)
    assert h["mask"].all() and h["inside"].all()
    want = np.array([_torus_reference(oi, di, tor)[0] for oi, di in zip(o, d, strict=True)])
    np.testing.assert_allclose(h["t"], want, rtol=1e-8, atol=1e-9)


def test_torus_hand_checked_hits_and_hole_miss():
    tor = Torus([0.0, 0.0, 0.0], [0.0, 1.0, 0.0], 1.0, 0.25)
    o = np.array([[0.0, 5.0, 0.0], [1.0, 5.0, 0.0], [5.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    d = np.array([[0.0, -1.0, 0.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    h = _hits(tor, o, d)
    # Down the axis: through the hole. Down onto the core circle: t = 5 - 0.25.
    # Along -x from x = 5: outer equator at x = 1.25. From the centre along +z: inner equator 0.75.
    np.testing.assert_array_equal(h["mask"], [False, True, True, True])
    np.testing.assert_allclose(h["t"][1:], [4.75, 3.75, 0.75], atol=1e-12)
    np.testing.assert_allclose(h["normal"][1:], [[0, 1, 0], [1, 0, 0], [0, 0, -1]], atol=1e-12)


def test_torus_rays_in_the_equatorial_plane_hit_the_outer_wall():
    # Regression: the search started on the bounding sphere, which touches the torus along its
    # outer equator; rays entering there (all rays in the equatorial plane, e.g. the middle row
    # of a side view) missed the outer wall and reported the inner one.
    tor = Torus([0.0, 0.0, 0.0], [0.0, 1.0, 0.0], 1.0, 0.25)
    ang = np.linspace(0, 2 * np.pi, 13)[:-1]
    o = 5.0 * np.stack([np.cos(ang), np.zeros_like(ang), np.sin(ang)], axis=-1)
    h = _hits(tor, o, -o / 5.0)
    assert h["mask"].all()
    np.testing.assert_allclose(h["t"], 5.0 - 1.25, atol=1e-12)
    # Off-centre rays in the plane too: first root from numpy.roots.
    rng = np.random.default_rng(39)
    aim = np.stack([rng.uniform(-1.2, 1.2, 12), np.zeros(12), rng.uniform(-1.2, 1.2, 12)], axis=-1)
    d = _unit(aim - o)
    h = _hits(tor, o, d)
    tor_d = dict(center=[0.0, 0.0, 0.0], axis=[0.0, 1.0, 0.0], major=1.0, minor=0.25)
    for i in range(12):
        t_ref, ok = _torus_reference(o[i], d[i], tor_d)
        if ok:
            assert h["mask"][i] == (t_ref is not None)
            if t_ref is not None:
                assert h["t"][i] == pytest.approx(t_ref, abs=1e-9)


@pytest.mark.parametrize(
    "kwargs,field",
    [
        (dict(major=1.0, minor=1.0), "torus.minor"),
        (dict(major=1.0, minor=1.5), "torus.minor"),
        (dict(major=1.0, minor=0.0), "torus.minor"),
        (dict(major=-1.0, minor=0.2), "torus.major"),
        (dict(major=1.0, minor=0.2, axis=[0.0, 0.0, 0.0]), "torus.axis"),
        (dict(major=2e6, minor=0.2), "torus.major"),
        (dict(major=1.0, minor=1e-7), "torus.minor"),
        (dict(major=1.0, minor=0.2, center=[0.0, 0.0, 1e7]), "torus.center"),
        (dict(major=1.0, minor=0.2, axis=[0.0, np.inf, 0.0]), "torus.axis"),
    ],
)
def test_torus_rejects_bad_parameters(kwargs, field):
    with pytest.raises(diffenv.InputError, match=field):
        Torus(**kwargs)


# -- plane ----------------------------------------------------------------------------------------


def test_infinite_plane_hits_and_parallel_rays_miss():
    pl = Plane([0.0, -1.0, 0.0], [0.0, 2.0, 0.0])  # normal is normalized
    o = np.array([[0.0, 1.0, 0.0], [3.0, 1.0, -2.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, -3.0, 0.0]])
    d = np.array([[0.0, -1.0, 0.0], _unit(np.array([1.0, -1.0, 0.0])), [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    h = _hits(pl, o, d)
    np.testing.assert_array_equal(h["mask"], [True, True, False, False, True])
    np.testing.assert_allclose(h["t"][[0, 1, 4]], [2.0, 2.0 * np.sqrt(2), 2.0], atol=1e-12)
    np.testing.assert_allclose(h["position"][1], [5.0, -1.0, -2.0], atol=1e-12)
    np.testing.assert_array_equal(h["inside"], [False, False, False, False, True])  # from below: back side
    np.testing.assert_allclose(h["normal"][0], [0.0, 1.0, 0.0], atol=0)


def test_plane_extent_limits_the_square():
    pl = Plane([0.0, 0.0, 0.0], [0.0, 1.0, 0.0], extent=1.0)
    xs = np.array([0.0, 0.99, 1.01, -0.99, -1.01, 0.0, 0.0, 0.0, 0.0])
    zs = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.99, 1.01, -0.99, -1.01])
    o = np.stack([xs, np.ones_like(xs), zs], axis=-1)
    h = _hits(pl, o, np.broadcast_to([0.0, -1.0, 0.0], o.shape))
    np.testing.assert_array_equal(h["mask"], [True, True, False, True, False, True, False, True, False])
    np.testing.assert_allclose(h["t"][h["mask"]], 1.0, atol=1e-15)


@pytest.mark.parametrize(
    "kwargs,field",
    [
        (dict(extent=0.0), "plane.extent"),
        (dict(extent=-2.0), "plane.extent"),
        (dict(extent=1e7), "plane.extent"),
        (dict(extent="wide"), "plane.extent"),
        (dict(normal=[0, 0, 0]), "plane.normal"),
        (dict(point=[0.0, 1e9, 0.0]), "plane.point"),
    ],
)
def test_plane_rejects_bad_parameters(kwargs, field):
    with pytest.raises(diffenv.InputError, match=field):
        Plane(**kwargs)


@pytest.mark.parametrize("scale", [1e300, 1e-320])
def test_direction_of_any_finite_length_normalises_without_overflow(scale):
    # Regression: np.linalg.norm([1e300, 1e300, 0]) overflows to inf, which made the unit normal 0.
    want = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
    np.testing.assert_allclose(np.asarray(Plane(normal=[scale, scale, 0.0]).normal), want, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(Torus(axis=[scale, scale, 0.0]).axis), want, rtol=1e-15)


def test_geometry_checks_skip_tracers_inside_jit():
    import jax

    # Values inside jit are unknown: construction must not try to check them.
    r = jax.jit(lambda c, r: Sphere(c, r).radius * 2)(jnp.zeros(3), 1.5)
    assert float(r) == 3.0


# -- meshes ---------------------------------------------------------------------------------------

BACKENDS = ["jax", pytest.param("embree", marks=pytest.mark.skipif(not embree_available(), reason="embreex not installed"))]


@pytest.fixture(scope="module")
def icosphere():
    return trimesh.creation.icosphere(subdivisions=2, radius=1.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_mesh_hits_match_trimesh_ray_query(icosphere, backend):
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    rng = np.random.default_rng(35)
    o = _unit(rng.normal(size=(500, 3))) * 3.0
    d = _unit(rng.uniform(-1.2, 1.2, size=o.shape) - o)
    mesh = Mesh.from_trimesh(icosphere, smooth=False, backend=backend)
    h = _hits(mesh, o, d)
    idx, ray_idx, loc = RayMeshIntersector(icosphere).intersects_id(o, d, multiple_hits=False, return_locations=True)
    want_prim = np.full(len(o), -1)
    want_prim[ray_idx] = idx
    want_loc = np.zeros_like(o)
    want_loc[ray_idx] = loc
    assert 0.2 < (want_prim >= 0).mean() < 0.9
    np.testing.assert_array_equal(h["mask"], want_prim >= 0)
    np.testing.assert_array_equal(h["prim"], want_prim)
    m = h["mask"]
    # Embree works in float32: its hit points are good to ~1e-6 at this scale.
    np.testing.assert_allclose(h["position"][m], want_loc[m], atol=1e-5)
    np.testing.assert_allclose(h["normal"][m], icosphere.face_normals[want_prim[m]], atol=1e-12)
    # The re-attached hit lies exactly on the triangle's plane (float64 Moller-Trumbore).
    v0 = icosphere.vertices[icosphere.faces[want_prim[m], 0]]
    np.testing.assert_allclose(np.sum((h["position"][m] - v0) * h["normal"][m], axis=-1), 0.0, atol=1e-12)
    np.testing.assert_allclose(h["t"][m], np.linalg.norm(h["position"][m] - o[m], axis=-1), rtol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_mesh_smooth_normals_interpolate_vertex_normals(icosphere, backend):
    # On an icosphere, vertex normals are the radial directions: the smooth normal at a hit is
    # close to the radial direction (much closer than the flat face normal).
    rng = np.random.default_rng(36)
    o = _unit(rng.normal(size=(200, 3))) * 3.0
    d = _unit(rng.uniform(-0.5, 0.5, size=o.shape) - o)
    h = _hits(Mesh.from_trimesh(icosphere, smooth=True, backend=backend), o, d)
    m = h["mask"]
    assert m.all()
    radial = _unit(h["position"])
    np.testing.assert_allclose(np.linalg.norm(h["normal"], axis=-1), 1.0, atol=1e-12)
    assert np.max(np.linalg.norm(h["normal"] - radial, axis=-1)) < 0.05


@pytest.mark.parametrize("backend", BACKENDS)
def test_mesh_hits_from_inside_are_flagged(icosphere, backend):
    d = _unit(np.random.default_rng(37).normal(size=(64, 3)))
    h = _hits(Mesh.from_trimesh(icosphere, backend=backend), np.zeros_like(d), d)
    assert h["mask"].all() and h["inside"].all()
    assert np.all(np.sum(h["normal"] * d, axis=-1) > 0)  # outward normal


def test_mesh_backends_agree_with_each_other(icosphere):
    if not embree_available():
        pytest.skip("embreex not installed")
    rng = np.random.default_rng(38)
    o = _unit(rng.normal(size=(300, 3))) * 2.5
    d = _unit(rng.uniform(-1.1, 1.1, size=o.shape) - o)
    a = _hits(Mesh.from_trimesh(icosphere, backend="jax"), o, d)
    b = _hits(Mesh.from_trimesh(icosphere, backend="embree"), o, d)
    np.testing.assert_array_equal(a["prim"], b["prim"])
    np.testing.assert_allclose(a["t"][a["mask"]], b["t"][b["mask"]], rtol=1e-12)


def test_mesh_rejects_unknown_backend_and_empty_mesh(icosphere):
    with pytest.raises(diffenv.InputError, match="mesh.backend"):
        Mesh.from_trimesh(icosphere, backend="optix")
    with pytest.raises(diffenv.InputError, match="no triangles"):
        Mesh.from_trimesh(trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int)))


def test_mesh_from_missing_file_names_the_path(tmp_path):
    with pytest.raises(diffenv.InputError, match="not found") as e:
        Mesh.from_file(tmp_path / "nope.obj")
    assert "nope.obj" in str(e.value)


@pytest.mark.skipif(not embree_available(), reason="embreex not installed")
def test_teapot_primary_rays_at_256_through_embree(teapot_path):
    # Runs on the shipped 800-triangle teapot-like mesh and on the real 9438-triangle Utah teapot when
    # the shared data is there. Both are closed and non-convex (grooves at the lid, spout and handle
    # beside the body: 0.86 and 0.79 of their convex hulls' volume), so first hits are not trivial.
    tm = trimesh.load(teapot_path, force="mesh")
    assert tm.is_watertight and tm.volume < 0.9 * tm.convex_hull.volume
    mesh = Mesh.from_file(teapot_path, backend="embree")
    assert mesh.watertight and mesh.faces.shape[0] == len(tm.faces)  # no triangle dropped on the way
    # Up axis +z: look at the middle of the bounding box from the front (-y), from 2.7 bounding radii
    # (about 30 units for both meshes), so that the 40 degree view holds the whole teapot (hits: 19 % and
    # 18 % of the pixels).
    lo, hi = np.asarray(mesh.vertices).min(0), np.asarray(mesh.vertices).max(0)
    centre, radius = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2
    cam = Camera.look_at(centre - [0.0, 2.7 * radius, 0.0], centre, [0.0, 0.0, 1.0], 40.0, 256, 256)
    o, d = cam.rays()
    h = _hits(mesh, o, d)
    assert h["mask"].shape == (1, 256, 256)
    frac = h["mask"].mean()
    assert 0.1 < frac < 0.9
    m = h["mask"]
    assert np.all(np.isfinite(h["t"][m])) and np.all(h["prim"][m] >= 0)
    # Hit points lie inside the mesh's bounding box.
    p = h["position"][m]
    assert np.all((p >= lo - 1e-6) & (p <= hi + 1e-6))
    # Compare a subsample with trimesh's own query.
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    sel = np.s_[0, ::16, ::16]
    idx = RayMeshIntersector(tm).intersects_first(np.asarray(o)[sel].reshape(-1, 3), np.asarray(d)[sel].reshape(-1, 3))
    np.testing.assert_array_equal(h["mask"][sel].ravel(), idx >= 0)
