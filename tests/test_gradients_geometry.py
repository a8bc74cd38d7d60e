"""Gradient checks for ray intersection: Sphere, Torus, Plane and Mesh (jax and embree backends).

Outputs checked: the hit distance ``t``, the hit position and the normal (zeroed where a ray
misses, so that a finite difference never meets ``inf``). Derivatives with respect to the shape
parameters (sphere centre/radius, torus radii and centre, plane position, mesh vertices) and the
rays are compared with central finite differences at hits a margin away from silhouettes and
triangle edges; tangent and grazing rays, mesh edges and vertices, hits at t close to 0 and
scene scales 1e-3 and 1e3 are named tests.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from helpers import (
    FD64,
    MESH_BACKENDS,
    all_derivatives_finite,
    assert_close,
    assert_zero,
    call,
    cast_tree,
    check_f32_against_f64,
    check_grads,
    check_one_sided,
    one_sided_fds,
    random_units,
    unit,
)

import diffenv as de

NRAY = 16  # rays per check: one compiled computation per geometry


def outputs(h):
    """``(t, position, normal)`` with misses zeroed (``t`` is ``inf`` there)."""
    m = h.mask[..., None]
    return jnp.where(h.mask, h.t, 0.0), jnp.where(m, h.position, 0.0), jnp.where(m, h.normal, 0.0)


# -- sphere ------------------------------------------------------------------------------------
SPHERE = de.Sphere((0.0, 0.0, 0.0), 1.0)


def sphere_fn(center, radius, origins, dirs):
    s = eqx.tree_at(lambda s: (s.center, s.radius), SPHERE, (center, radius))
    return outputs(s.intersect(origins, dirs))


def sphere_scaled_fn(center, radius, origins, dirs, scale):
    """The sphere at ``scale`` times the given lengths; lengths out are divided by ``scale``."""
    t, p, n = sphere_fn(center * scale, radius * scale, origins * scale, dirs)
    return t / scale, p / scale, n


def sphere_mask(center, radius, origins, dirs):
    s = eqx.tree_at(lambda s: (s.center, s.radius), SPHERE, (center, radius))
    return s.intersect(origins, dirs).mask


def sphere_rays(rng, n, center, radius, inside=False, max_offset=0.8):
    """Rays that hit the sphere with perpendicular offset <= max_offset*radius (not near tangent)."""
    d = random_units(rng, n)
    if inside:
        o = center + radius * 0.5 * random_units(rng, n) * rng.uniform(0, 1, (n, 1))
        return o, d
    # A point on the disc through the centre perpendicular to d, then back off 4 radii.
    q = random_units(rng, n)
    q = q - np.sum(q * d, -1, keepdims=True) * d
    q = unit(q) * radius * max_offset * np.sqrt(rng.uniform(0, 1, (n, 1)))
    return center + q - 4 * radius * d, d


@pytest.mark.parametrize("inside", [False, True], ids=["outside", "inside"])
@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3])
def test_sphere_grads_match_fd(scale, inside):
    """d(t, position, normal) / d(centre, radius, origins, directions) at hits, scene scales 1e-3..1e3."""
    rng = np.random.default_rng(0)
    center, radius = np.array([0.3, -0.2, 0.1]), jnp.asarray(1.2)
    o, d = sphere_rays(rng, NRAY, center, float(radius), inside=inside)
    assert np.all(np.asarray(call(sphere_mask, (center * scale, radius * scale, o * scale, d))))
    # Lengths in and out are in units of the scene scale, so one step and tolerance serve all
    # scales while the intersection itself runs at 1e-3 .. 1e3 units. Each shape parameter
    # (centre x, y, z, radius) on its own, plus random directions over all inputs.
    check_grads(
        sphere_scaled_fn,
        (center, radius, o, d, jnp.asarray(scale)),
        **FD64,
        name=f"sphere (scale {scale}, {'inside' if inside else 'outside'})",
        argnums=(0, 1, 2, 3),
        basis=(0, 1),
    )


def tangent_rays():
    """Rays along -z at perpendicular distance exactly 1 from the unit sphere's centre (disc = 0)."""
    o = np.array([[1.0, 0.0, 5.0], [0.0, -1.0, 5.0], [0.6, 0.8, 5.0], [-0.8, 0.6, 5.0]])
    d = np.tile([0.0, 0.0, -1.0], (4, 1))
    return o, d


def test_sphere_tangent_ray_is_finite():
    """disc = 0 exactly: a hit (as documented) with finite derivatives; sqrt's derivative taken as 0."""
    o, d = tangent_rays()
    o = np.concatenate([o] * 4)
    d = np.concatenate([d] * 4)
    args = (np.zeros(3), jnp.asarray(1.0), o, d)
    # float64: (0.6, 0.8) has |.|^2 = 1 only up to rounding; the axis-aligned rays are exact.
    mask = np.asarray(call(sphere_mask, args))
    assert mask[0] and mask[1], "a tangent ray (disc = 0) counts as a hit"
    r = all_derivatives_finite(sphere_fn, args, name="sphere at tangent rays")
    t = np.asarray(r.value[0])
    assert_close(t[:2], [5.0, 5.0], rtol=0, atol=1e-12, what="t of a tangent ray")


@pytest.mark.parametrize("side", ["hit", "miss"])
def test_sphere_silhouette_each_side(side):
    """1e-6 inside the silhouette the derivative is the analytic (large) one; 1e-6 outside it is 0."""
    off = -1e-6 if side == "hit" else 1e-6
    n = NRAY
    o = np.tile([1.0 + off, 0.0, 5.0], (n, 1))
    o[:, 1] = np.linspace(-1e-7, 1e-7, n)  # a few rays within 1e-7 of each other
    d = np.tile([0.0, 0.0, -1.0], (n, 1))
    args = (np.zeros(3), jnp.asarray(1.0), o, d)
    mask = np.asarray(call(sphere_mask, args))
    assert np.all(mask == (side == "hit"))
    r = all_derivatives_finite(sphere_fn, args, name=f"sphere silhouette ({side})")
    tangent = (np.zeros(3), jnp.asarray(1.0), np.zeros_like(o), np.zeros_like(d))  # d/dradius
    if side == "hit":
        # t = 5 - sqrt(r^2 - x^2): dt/dr = -r/sqrt(r^2 - x^2) ~ -707; its second derivative ~ 1/disc^1.5
        # needs a step << disc = 2e-6: eps 1e-11 gives truncation ~ eps/disc ~ 1e-5 relative.
        check_one_sided(sphere_fn, args, tangent, eps=1e-11, rtol=1e-4, atol=1e-4, name="sphere just inside the silhouette")
        x = o[:, :2]
        expect = -1.0 / np.sqrt(1.0 - np.sum(x**2, -1))
        _, fd, _, _ = one_sided_fds(sphere_fn, args, tangent, eps=1e-11)
        assert_close(fd[:n], expect, rtol=1e-4, atol=0, what="dt/dradius just inside the silhouette vs analytic")
    else:
        assert_zero(r.value, "missed rays")
        assert_zero((r.jvp, r.vjp), "derivatives of missed rays")


def test_sphere_hit_at_t_close_to_zero():
    """Origins 1e-9 outside the surface heading in: t ~ 1e-9, finite and FD-correct derivatives."""
    rng = np.random.default_rng(1)
    n_out = random_units(rng, NRAY)
    o = n_out * (1.0 + 1e-9)
    d = unit(-n_out + 0.3 * random_units(rng, NRAY))
    args = (np.zeros(3), jnp.asarray(1.0), o, d)
    r = all_derivatives_finite(sphere_fn, args, name="sphere hits at t ~ 1e-9")
    t = np.asarray(r.value[0])
    assert np.all((t > 0) & (t < 1e-8)), t
    # The step must keep t > 0 (eps << 1e-9 in t); positions are O(1), so the FD's rounding error
    # is ~ 1e-16/eps = 1e-6 for eps = 1e-10: atol 1e-5.
    check_grads(sphere_fn, args, eps=1e-10, rtol=1e-5, atol=1e-5, name="sphere at t ~ 1e-9")


def test_sphere_float32_matches_float64():
    rng = np.random.default_rng(2)
    center, radius = np.array([0.3, -0.2, 0.1]), 1.2
    o, d = sphere_rays(rng, NRAY, center, radius, max_offset=0.7)
    check_f32_against_f64(sphere_fn, (center, np.asarray(radius), o, d), name="sphere float32", rtol=1e-3, atol=1e-3)
    o, d = tangent_rays()
    for dt in (jnp.float32, jnp.float64):
        args = (jnp.zeros(3, dt), jnp.asarray(1.0, dt), jnp.asarray(np.concatenate([o] * 4), dt), jnp.asarray(np.concatenate([d] * 4), dt))
        all_derivatives_finite(sphere_fn, args, name=f"sphere tangent rays ({dt.__name__})")


# -- torus -------------------------------------------------------------------------------------
TORUS = de.Torus((0.0, 0.0, 0.0), (0.2, 1.0, 0.1), 1.0, 0.4)


AXIS = np.asarray(TORUS.axis)


def torus_fn(center, axis, major, minor, origins, dirs):
    t = eqx.tree_at(lambda t: (t.center, t.axis, t.major, t.minor), cast_tree(TORUS, origins.dtype), (center, axis, major, minor))
    h = t.intersect(origins, dirs)
    return outputs(h) + (h.mask.astype(origins.dtype),)


def torus_rays(rng, n, min_cos=0.3):
    """Rays aimed at random surface points from 3 units away, kept where that point is the first
    hit and the incidence is not grazing (|cos| >= min_cos)."""
    out_o, out_d = [], []
    c, R, r = np.zeros(3), 1.0, 0.4
    axis = np.asarray(TORUS.axis)
    u, v = (np.asarray(x) for x in de.safemath.orthonormal_basis(jnp.asarray(axis)))
    for _ in range(40):
        phi = rng.uniform(0, 2 * np.pi, n)
        theta = rng.uniform(0, 2 * np.pi, n)
        radial = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
        nrm = np.cos(theta)[:, None] * radial + np.sin(theta)[:, None] * axis
        p = c + R * radial + r * nrm
        d = unit(-nrm + 0.8 * random_units(rng, n))
        d = np.where((np.sum(d * nrm, -1) > -min_cos)[:, None], -nrm, d)
        o = p - 3.0 * d
        t, _, _, mask = (np.asarray(x) for x in call(torus_fn, (c, AXIS, jnp.asarray(R), jnp.asarray(r), o, d)))
        ok = (mask > 0) & (np.abs(t - 3.0) < 1e-9)
        out_o.extend(o[ok])
        out_d.extend(d[ok])
        if len(out_o) >= n:
            return np.stack(out_o[:n]), np.stack(out_d[:n])
    raise AssertionError("could not find enough clean torus hits")


def test_torus_grads_match_fd():
    """d(t, position, normal) / d(centre, major, minor, rays): the implicit-function derivative of
    the polished root equals the FD of the re-solved intersection."""
    rng = np.random.default_rng(3)
    o, d = torus_rays(rng, NRAY)
    args = (np.zeros(3), AXIS, jnp.asarray(1.0), jnp.asarray(0.4), o, d)
    # FD of a bisection root: 56 halvings leave ~1e-16 relative error, far below eps*|dt|.
    # Each of centre x, y, z, major and minor on its own, plus random directions over all inputs
    # (the axis included).
    check_grads(torus_fn, args, **FD64, name="torus", basis=(0, 2, 3))


def grazing_torus_rays(eps=1e-7):
    """Rays along -z tangent to the outer equator and to the top of the tube (axis +y torus
    coordinates), exactly, within ``eps`` either side, and 1e-12 off."""
    rows_o = []
    for x, y in ((1.4, 0.0), (1.0, 0.4), (-1.4, 0.0), (0.6, 0.0)):
        for off in (0.0, eps, -eps, 1e-12):
            rows_o.append([x + (off if y == 0 else 0.0), y + (off if y != 0 else 0.0), 5.0])
    o = np.asarray(rows_o)
    return o, np.tile([0.0, 0.0, -1.0], (len(o), 1))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64], ids=["float32", "float64"])
def test_torus_grazing_rays_are_finite(dtype):
    """Grazing rays (dF/dt = 0 at the root): the unpolished root with zero t-derivative, finite."""
    o, d = grazing_torus_rays()
    axis_y = jnp.asarray([0.0, 1.0, 0.0], dtype)
    args = (jnp.zeros(3, dtype), axis_y, jnp.asarray(1.0, dtype), jnp.asarray(0.4, dtype), jnp.asarray(o, dtype), jnp.asarray(d, dtype))
    r = all_derivatives_finite(torus_fn, args, name=f"torus grazing rays ({dtype.__name__})", jac_argnums=(0, 1, 2, 3))
    assert r.value[0].dtype == dtype
    # An exactly tangent ray is a double root of the quartic (no sign change): the bisection may
    # report a miss there, unlike the sphere's tangent hit; either way nothing is NaN.
    # 1e-7 is many float64 ulps from the silhouette but under one float32 ulp at 1.4 (1.19e-7):
    # there the hit or miss is the rounding's (XLA's CPU emitters differ on rays 1 and 5), so
    # float32 checks the sides 1e-3 away (about 8000 of its ulps) instead.
    if dtype == jnp.float64:
        eps, mask = 1e-7, np.asarray(r.value[3])
    else:
        eps, (o3, d3) = 1e-3, grazing_torus_rays(1e-3)
        mask = np.asarray(jax.jit(torus_fn)(*args[:4], jnp.asarray(o3, dtype), jnp.asarray(d3, dtype))[-1])
    assert np.all(mask[[2, 6, 9]] == 1), f"{eps} inside the silhouette is a hit: {mask}"
    assert np.all(mask[[1, 5, 10]] == 0), f"{eps} outside the silhouette is a miss: {mask}"


@pytest.mark.slow
def test_torus_float32_matches_float64():
    rng = np.random.default_rng(4)
    o, d = torus_rays(rng, NRAY, min_cos=0.5)
    # k = 8: the float64 side shares test_torus_grads_match_fd's compiled computation.
    check_f32_against_f64(
        torus_fn, (np.zeros(3), AXIS, np.asarray(1.0), np.asarray(0.4), o, d), name="torus float32", rtol=2e-3, atol=2e-3, k=8
    )


# -- plane -------------------------------------------------------------------------------------
PLANE = de.Plane((0.0, -1.0, 0.0), (0.1, 1.0, -0.2))
SQUARE = de.Plane((0.0, -1.0, 0.0), (0.0, 1.0, 0.0), extent=2.0)


def plane_fn(point, normal, origins, dirs):
    p = eqx.tree_at(lambda p: (p.point, p.normal), PLANE, (point, normal))
    return outputs(p.intersect(origins, dirs))


def square_fn(point, origins, dirs):
    p = eqx.tree_at(lambda p: p.point, SQUARE, point)
    h = p.intersect(origins, dirs)
    return outputs(h) + (h.mask.astype(origins.dtype),)


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3])
def test_plane_grads_match_fd(scale):
    """d(t, position) / d(plane point, normal, rays), both sides of the plane, scales 1e-3..1e3."""
    rng = np.random.default_rng(5)
    point = np.array([0.0, -1.0, 0.0]) * scale
    normal = np.asarray(PLANE.normal)
    o = rng.uniform(-1, 1, (NRAY, 3)) * scale
    o[NRAY // 2 :, 1] = -3 * scale  # half the rays from below (back side)
    d = unit(rng.uniform(-0.5, 0.5, (NRAY, 3)) + np.where(o[:, 1:2] > point[1], [0, -1.0, 0], [0, 1.0, 0]))
    check_grads(plane_fn, (point, normal, o, d), eps=1e-6 * scale, rtol=1e-6, atol=1e-8 * max(scale, 1.0), name=f"plane (scale {scale})")
    check_grads(
        plane_fn,
        (point, normal, o, d),
        eps=1e-6 * scale,
        rtol=1e-6,
        atol=1e-8 * max(scale, 1.0),
        name="plane position",
        argnums=(0,),
        basis=True,
        n_random=0,
    )


def test_plane_parallel_rays_and_square_edges():
    """Rays parallel to the plane miss with finite (zero) derivatives; at the square's edge, each
    side: inside the derivative of t in the plane height is the analytic one, outside 0."""
    o = np.array([[0.0, 0.0, 0.0]] * 8 + [[2.0 - 1e-6, 1.0, 0.0]] * 4 + [[2.0 + 1e-6, 1.0, 0.0]] * 4)
    d = np.array([[1.0, 0.0, 0.0]] * 8 + [[0.0, -1.0, 0.0]] * 8)
    o[:8, 1] = [-1.0, -1.0, 0.0, 5.0, -1.0 + 1e-300, -1.0, 3.0, -2.0]  # parallel, some exactly in the plane
    args = (np.asarray(SQUARE.point), o, d)
    r = all_derivatives_finite(square_fn, args, name="square plane: parallel rays and edges")
    mask = np.asarray(r.value[3])
    assert np.all(mask[:8] == 0), "rays parallel to the plane miss"
    assert np.all(mask[8:12] == 1) and np.all(mask[12:] == 0)
    tangent = (np.array([0.0, 1.0, 0.0]), np.zeros_like(o), np.zeros_like(d))
    jv, _, fwd, bwd = one_sided_fds(square_fn, args, tangent, eps=1e-9)
    t_jv, t_fwd, t_bwd = jv[:16], fwd[:16], bwd[:16]
    # t = (o_y - p_y): dt/dp_y = -1 inside the square, 0 outside and for parallel rays.
    expect = np.array([0.0] * 8 + [-1.0] * 4 + [0.0] * 4)
    for what, x in (("JVP", t_jv), ("forward FD", t_fwd), ("backward FD", t_bwd)):
        assert_close(x, expect, rtol=0, atol=1e-6, what=f"square plane dt/dheight ({what})")


# -- mesh --------------------------------------------------------------------------------------
ICO = trimesh.creation.icosphere(subdivisions=1)


def mesh_template(backend, smooth=True):
    if backend == "embree" and not de.geometry.embree_available():
        pytest.skip("embreex not installed")
    return _mesh_template(backend, smooth)


@functools.lru_cache(maxsize=None)
def _mesh_template(backend, smooth):
    return de.Mesh.from_trimesh(ICO, smooth=smooth, backend=backend)


def mesh_fn(backend, smooth=True):
    """One function object per (backend, smooth), so that its compilations are shared."""
    mesh_template(backend, smooth)
    return _mesh_fn(backend, smooth)


@functools.lru_cache(maxsize=None)
def _mesh_fn(backend, smooth):
    template = _mesh_template(backend, smooth)

    def f(vertices, origins, dirs):
        m = eqx.tree_at(lambda m: m.vertices, cast_tree(template, vertices.dtype), vertices)
        h = m.intersect(origins, dirs)
        return outputs(h) + (h.prim.astype(origins.dtype),)

    return f


def mesh_rays(rng, n, vertices, faces, margin=0.15, scale=1.0):
    """Rays from outside aimed at points well inside random triangles (barycentrics >= margin).

    The icosphere is convex: a ray entering through a face from outside hits it first."""
    tri = rng.integers(0, len(faces), n)
    a = rng.uniform(margin, 1 - 2 * margin, n)
    b = rng.uniform(margin, 1 - margin - a)
    v0, v1, v2 = (vertices[faces[tri, i]] for i in range(3))
    p = (1 - a - b)[:, None] * v0 + a[:, None] * v1 + b[:, None] * v2
    nrm = unit(np.cross(v1 - v0, v2 - v0))
    d = unit(-nrm + 0.5 * random_units(rng, n))
    d = np.where((np.sum(d * nrm, -1) > -0.4)[:, None], -nrm, d)
    return p - 3.0 * scale * d, d, tri


# Each variant is one compilation: smooth normals with the jax search and flat ones with Embree by
# default, the other two under the slow marker.
MESH_CASES = [
    pytest.param("jax", True, id="jax-smooth"),
    pytest.param("embree", False, id="embree-flat"),
    pytest.param("jax", False, id="jax-flat", marks=pytest.mark.slow),
    pytest.param("embree", True, id="embree-smooth", marks=pytest.mark.slow),
]


@pytest.mark.parametrize("backend,smooth", MESH_CASES)
def test_mesh_grads_wrt_vertices_match_fd(backend, smooth):
    """d(t, position, normal) / d(vertices, rays) at hits away from triangle edges."""
    m = mesh_template(backend, smooth)
    verts, faces = np.asarray(m.vertices), np.asarray(m.faces)
    o, d, tri = mesh_rays(np.random.default_rng(6), NRAY, verts, faces)
    f = mesh_fn(backend, smooth)
    prim = np.asarray(call(f, (verts, o, d))[3])
    assert np.all(prim == tri), "each ray should hit the triangle it was aimed at"
    check_grads(f, (verts, o, d), **FD64, name=f"mesh[{backend}, {'smooth' if smooth else 'flat'}]")
    check_grads(f, (verts, o, d), **FD64, name=f"mesh[{backend}] wrt vertices", argnums=(0,), seed=1)


@pytest.mark.parametrize("scale", [1e-3, 1e3])
def test_mesh_grads_at_large_and_small_scale(scale):
    m = mesh_template("jax")
    verts, faces = np.asarray(m.vertices) * scale, np.asarray(m.faces)
    o, d, tri = mesh_rays(np.random.default_rng(7), NRAY, verts, faces, scale=scale)
    f = mesh_fn("jax")
    assert np.all(np.asarray(call(f, (verts, o, d))[3]) == tri)
    check_grads(f, (verts, o, d), eps=1e-6 * scale, rtol=1e-6, atol=1e-8 * max(scale, 1.0), name=f"mesh at scale {scale}")


@pytest.mark.parametrize("backend", MESH_BACKENDS)
def test_mesh_rays_through_edges_and_vertices_are_finite(backend):
    """Rays exactly through vertices and edge midpoints (either neighbour may be hit), and hits at
    t close to 0: values and all derivatives finite."""
    m = mesh_template(backend)
    verts, faces = np.asarray(m.vertices), np.asarray(m.faces)
    targets = [
        verts[faces[0, 0]],
        verts[faces[5, 1]],
        0.5 * (verts[faces[0, 0]] + verts[faces[0, 1]]),
        0.5 * (verts[faces[9, 1]] + verts[faces[9, 2]]),
    ]
    o, d = [], []
    for p in targets:
        n = unit(p)
        o += [p + 3.0 * n, p + 3.0 * unit(n + [0.1, 0.0, 0.0]), p + 1e-9 * n]  # the last: t ~ 1e-9
        d += [-n, unit(p - (p + 3.0 * unit(n + [0.1, 0.0, 0.0]))), -n]
    o = np.concatenate([np.stack(o), np.zeros((NRAY - len(o), 3))])
    d = np.concatenate([np.stack(d), random_units(np.random.default_rng(8), NRAY - len(d))])
    r = all_derivatives_finite(mesh_fn(backend), (verts, o, d), name=f"mesh[{backend}] at edges and vertices", jac_argnums=(1, 2))
    t = np.asarray(r.value[0])
    assert np.all(t[:12] > 0), f"every targeted ray hits: t = {t[:12]}"
    assert np.all(t[2:12:3] < 1e-8), "origins 1e-9 above the surface hit at t ~ 1e-9"


def test_mesh_float32_matches_float64():
    m = mesh_template("jax")
    verts, faces = np.asarray(m.vertices), np.asarray(m.faces)
    o, d, _ = mesh_rays(np.random.default_rng(9), NRAY, verts, faces, margin=0.2)
    check_f32_against_f64(mesh_fn("jax"), (verts, o, d), name="mesh float32", rtol=2e-3, atol=2e-3)
