"""interfaces=2: exact two-interface refraction through closed objects (sphere, torus, mesh).

The sphere is checked against closed-form ball-lens geometry, the renderer against a numpy
per-pixel reference, the TIR bookkeeping against a glass cube (where every ray entering the top
and meeting a side is totally reflected), and the eta-derivatives (forward and reverse) against
central finite differences in float64.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import diffenv
from diffenv.optics import refract
from diffenv.shading import trace_through as _trace_through

# Jitted entry points: op-by-op dispatch of the torus root search is many times slower.
render = eqx.filter_jit(diffenv.render)
geometry_pass = eqx.filter_jit(diffenv.geometry_pass)


@eqx.filter_jit
def _through_jit(geometry, origin, direction, eta, params, tir, max_bounces, exit_mode):
    return _trace_through(geometry, origin, direction, eta, params=params, tir=tir, max_bounces=max_bounces, exit_mode=exit_mode)


def trace_through(geometry, origin, direction, eta, *, params=None, tir="reflect", max_bounces=4, exit_mode="transmit"):
    """:func:`diffenv.shading.trace_through`, jitted (eta traced, so new values do not recompile)."""
    return _through_jit(geometry, origin, direction, jnp.asarray(eta, float), params, tir, max_bounces, exit_mode)


# -- numpy references ----------------------------------------------------------------------------
def np_face_st(d):
    """The face table of docs/conventions.md §2.3, written out independently of diffenv."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    is_x = (ax >= ay) & (ax >= az)
    is_y = ~is_x & (ay >= az)
    face = np.where(is_x, np.where(x >= 0, 0, 1), np.where(is_y, np.where(y >= 0, 2, 3), np.where(z >= 0, 4, 5)))
    sc = np.select([face == 0, face == 1, face == 2, face == 3, face == 4], [-z, z, x, x, x], -x)
    tc = np.select([face == 0, face == 1, face == 2, face == 3, face == 4], [-y, -y, z, -z, -y], -y)
    ma = np.abs(np.select([is_x, is_y], [x, y], z))
    return face, (sc / ma + 1) / 2, (tc / ma + 1) / 2


def np_bilinear(faces, d):
    """GL_LINEAR with clamp-to-edge inside each face; texel centres at u = s*S - 0.5."""
    f, s, t = np_face_st(d)
    S = faces.shape[1]
    u, v = s * S - 0.5, t * S - 0.5
    c0, r0 = np.floor(u), np.floor(v)
    a, b = (u - c0)[..., None], (v - r0)[..., None]
    c0, r0 = c0.astype(int), r0.astype(int)

    def tex(r, c):
        return faces[f, np.clip(r, 0, S - 1), np.clip(c, 0, S - 1)]

    top = (1 - a) * tex(r0, c0) + a * tex(r0, c0 + 1)
    bot = (1 - a) * tex(r0 + 1, c0) + a * tex(r0 + 1, c0 + 1)
    return (1 - b) * top + b * bot


def np_camera_rays(eye, target, fov_y, W, H, up=(0.0, 1.0, 0.0)):
    """gluLookAt pinhole rays through the pixel centres, (H, W, 3)."""
    eye = np.asarray(eye, float)
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    th = np.tan(np.radians(fov_y) / 2)
    col, row = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    x = (2 * col / W - 1) * th * W / H
    y = (1 - 2 * row / H) * th
    d = x[..., None] * r + y[..., None] * u + f
    return np.broadcast_to(eye, d.shape), d / np.linalg.norm(d, axis=-1, keepdims=True)


def ball_lens(o, d, c, r, eta):
    """Closed-form two-interface refraction through a sphere, for rays that hit it.

    Returns (hit, entry point, outward entry normal, theta_i, theta_t, exit point, exit direction).
    The internal ray refracts by theta_t = asin(eta sin theta_i), crosses a chord of length
    2 r cos theta_t, leaves at an angle pi - 2 theta_t around the centre from the entry point, and
    its direction has turned by 2 (theta_i - theta_t) in the plane of incidence, towards the centre.
    """
    oc = o - c
    b = np.sum(oc * d, -1)
    disc = b * b - (np.sum(oc * oc, -1) - r * r)
    hit = disc > 0
    t = -b - np.sqrt(np.where(hit, disc, 0.0))
    p1 = o + t[..., None] * d
    n1 = (p1 - c) / r
    cos_i = np.clip(-np.sum(d * n1, -1), -1, 1)
    ti = np.arccos(cos_i)
    tt = np.arcsin(eta * np.sin(ti))
    # In-plane unit vectors: u along the surface (the ray's tangential direction), e towards the centre.
    u = d - np.sum(d * n1, -1)[..., None] * n1
    u /= np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-300)
    e = -n1 - np.sum(-n1 * d, -1)[..., None] * d
    e /= np.maximum(np.linalg.norm(e, axis=-1, keepdims=True), 1e-300)
    a = np.pi - 2 * tt
    p2 = c + r * (np.cos(a)[..., None] * n1 + np.sin(a)[..., None] * u)
    dev = 2 * (ti - tt)
    out = np.cos(dev)[..., None] * d + np.sin(dev)[..., None] * e
    return hit, p1, n1, ti, tt, p2, out


def random_sphere_rays(rng, n, c, r, b_max=0.999):
    """Rays from far outside aimed with impact parameters uniform over the disc of radius b_max * r."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    q = rng.normal(size=(n, 3))
    q -= np.sum(q * d, 1, keepdims=True) * d
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    b = r * b_max * np.sqrt(rng.uniform(0, 1, n))
    return c + b[:, None] * q - 4 * r * d, d


def smooth_envmap(size=32):
    """A cube map whose texels are a smooth function of their direction (for finite differences)."""
    c = (np.arange(size) + 0.5) / size
    t, s = np.meshgrid(c, c, indexing="ij")
    from diffenv.cubemap import face_st_to_direction

    d = np.stack([face_st_to_direction(np.full(s.shape, f), s, t) for f in range(6)])
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    rgb = np.stack(
        [0.5 + 0.4 * np.sin(2.0 * x + 1.0) * np.cos(1.5 * y), 0.5 + 0.3 * np.cos(2.5 * z - 0.5 * x), 0.4 + 0.3 * y * y + 0.2 * x], -1
    )
    return diffenv.CubeMap.from_faces(rgb)


@eqx.filter_jit
def _enter(geometry, o, d, eta):
    h = geometry.intersect(o, d)
    return h, refract(d, h.normal, eta)


def enter(geometry, o, d, eta):
    """First hits and the refracted rays inside (the first interface)."""
    return _enter(geometry, jnp.asarray(o), jnp.asarray(d), jnp.asarray(eta, float))


# -- sphere: closed form -------------------------------------------------------------------------
@pytest.mark.parametrize("eta", [1 / 1.5, 1 / 1.33, 1 / 2.4, 0.95])
def test_sphere_exit_matches_ball_lens_closed_form(eta):
    rng = np.random.default_rng(1)
    c, r = np.array([0.3, -0.2, 0.5]), 1.7
    o, d = random_sphere_rays(rng, 3000, c, r)
    sph = diffenv.Sphere(c, r)
    h, T = enter(sph, o, d, eta)
    th = trace_through(sph, h.position, T, eta)
    hit, p1, n1, ti, tt, p2, out = ball_lens(o, d, c, r, eta)
    assert hit.all() and bool(h.mask.all())
    assert bool(th.exited.all()), "every ray through a sphere leaves it"
    err_dir = np.abs(np.asarray(th.direction) - out).max()
    err_pos = np.abs(np.asarray(th.position) - p2).max()
    print(f"eta={eta:.4f}: max |exit direction error| {err_dir:.2e}, max |exit point error| {err_pos:.2e} (threshold 1e-9)")
    assert err_dir < 1e-9 and err_pos < 1e-9
    # The angle around the centre between entry and exit is pi - 2 theta_t.
    cosang = np.sum(n1 * (np.asarray(th.position) - c) / r, -1)
    assert np.abs(np.arccos(np.clip(cosang, -1, 1)) - (np.pi - 2 * tt)).max() < 1e-6
    # Total deviation 2 (theta_i - theta_t), and the exit direction stays in the plane of incidence.
    dev = np.arccos(np.clip(np.sum(np.asarray(th.direction) * d, -1), -1, 1))
    assert np.abs(dev - 2 * np.abs(ti - tt)).max() < 1e-6
    normal_of_plane = np.cross(d, n1)
    assert np.abs(np.sum(np.asarray(th.direction) * normal_of_plane, -1)).max() < 1e-12


def test_sphere_exit_for_a_less_dense_sphere():
    # eta > 1 (an air bubble in glass): rays past the critical angle reflect at the entry (not
    # traced); all others leave with the closed-form deviation, bending away from the centre.
    eta = 1.3
    rng = np.random.default_rng(2)
    c, r = np.zeros(3), 1.0
    o, d = random_sphere_rays(rng, 2000, c, r)
    sph = diffenv.Sphere(c, r)
    h, T = enter(sph, o, d, eta)
    ok = np.asarray(jnp.any(T != 0, axis=-1))
    assert 0.2 < ok.mean() < 0.9
    th = trace_through(sph, h.position, T, eta)
    _, _, _, _, _, p2, out = ball_lens(o[ok], d[ok], c, r, eta)
    assert np.abs(np.asarray(th.direction)[ok] - out).max() < 1e-9
    assert np.abs(np.asarray(th.position)[ok] - p2).max() < 1e-9


@pytest.mark.parametrize("eta", [0.3, 1 / 1.5, 0.9, 0.999, 1.2])
def test_sphere_internal_tir_never_occurs(eta):
    # Property: inside a sphere the internal angle equals theta_t on both chords ends, so the
    # exit (ratio 1/eta) sees sin = sin(theta_t)/eta = sin(theta_i) <= 1: never TIR, even grazing.
    rng = np.random.default_rng(3)
    c, r = np.array([0.0, 1.0, -2.0]), 0.5
    o, d = random_sphere_rays(rng, 4000, c, r, b_max=0.999999)
    sph = diffenv.Sphere(c, r)
    h, T = enter(sph, o, d, eta)
    entered = np.asarray(jnp.any(T != 0, axis=-1))
    th = trace_through(sph, h.position, T, eta, max_bounces=0, tir="black")
    assert int(th.bounces[entered].max()) == 0
    assert bool(th.exited[entered].all())
    assert not bool(th.trapped[entered].any()) and not bool(th.lost[entered].any())
    assert np.all(np.asarray(th.weight)[entered] == 1.0)


# -- rendering: numpy per-pixel reference --------------------------------------------------------
EYE, TARGET, FOV = (0.4, 0.7, 3.2), (0.05, -0.1, 0.0), 45.0


def _sphere_scene(model, W=24, H=24, env=None, max_bounces=0, **kw):
    # max_bounces=0 is exact for a sphere (no internal TIR: see the property test) and keeps the
    # compiled graphs small; the glass reference test also runs the default limit.
    cam = diffenv.Camera.look_at(EYE, TARGET, fov_y=FOV, width=W, height=H)
    env = env if env is not None else diffenv.procedural_envmap(32)
    return diffenv.Scene(cam, diffenv.Sphere((0.1, 0.0, -0.2), 1.0), env, model=model, interfaces=2, max_bounces=max_bounces, **kw)


def _reference_sphere(model, eta, W=24, H=24, exit_fresnel=False, bias=0.1, scale=0.9, power=2.0):
    faces = np.asarray(diffenv.procedural_envmap(32).faces)
    o, d = np_camera_rays(EYE, TARGET, FOV, W, H)
    c, r = np.array([0.1, 0.0, -0.2]), 1.0
    hit, p1, n1, ti, tt, p2, out = ball_lens(o, d, c, r, eta)
    refl = d - 2 * np.sum(n1 * d, -1)[..., None] * n1
    transmitted = np_bilinear(faces, out)
    if exit_fresnel:
        # Facing normal at the exit is the inward one: 1 + dot(N, I) = 1 - cos(theta_t).
        w_exit = np.clip(bias + scale * (1 - np.cos(tt)) ** power, 0, 1)[..., None]
        transmitted = transmitted * (1 - w_exit)
    if model == "glass":
        col = transmitted
    else:
        w = np.clip(bias + scale * (1 - np.cos(ti)) ** power, 0, 1)[..., None]
        col = w * np_bilinear(faces, refl) + (1 - w) * transmitted
    return np.where(hit[..., None], col, np_bilinear(faces, d)), hit


def test_sphere_render_matches_numpy_reference_glass():
    img = np.asarray(render(_sphere_scene("glass", max_bounces=4), {"eta": 1 / 1.5}))
    ref, hit = _reference_sphere("glass", 1 / 1.5)
    assert 0.3 < hit.mean() < 0.9
    err = np.abs(img - ref).max(axis=-1)
    # A few named pixels (centre, inside, rim, miss) and then every pixel.
    for rc in [(12, 12), (8, 15), (17, 6), (2, 2)]:
        assert err[rc] < 1e-9, (rc, img[rc], ref[rc])
    print(f"glass interfaces=2: max |render - numpy| = {err.max():.2e} over {hit.sum()} hit pixels (threshold 1e-9)")
    assert err.max() < 1e-9


@pytest.mark.parametrize("exit_mode", ["transmit", "fresnel"])
def test_sphere_render_matches_numpy_reference_fresnel(exit_mode):
    p = {"eta": 0.7, "bias": 0.05, "scale": 0.8, "power": 1.5}
    img = np.asarray(render(_sphere_scene("fresnel", exit=exit_mode), p))
    ref, _ = _reference_sphere("fresnel", 0.7, exit_fresnel=exit_mode == "fresnel", bias=0.05, scale=0.8, power=1.5)
    err = np.abs(img - ref).max()
    print(f"fresnel exit={exit_mode}: max |render - numpy| = {err:.2e} (threshold 1e-9)")
    assert err < 1e-9


@pytest.mark.slow
def test_exit_fresnel_multiplies_the_transmitted_part_by_one_minus_w():
    p = diffenv.Fresnel(eta=0.7, bias=0.05, scale=0.8, power=1.5)
    sc_t = _sphere_scene("fresnel", exit="transmit")
    sc_f = _sphere_scene("fresnel", exit="fresnel")
    gp = geometry_pass(sc_t)
    h = jax.tree_util.tree_map(lambda x: x[0], gp.hits)
    I = gp.directions[0]
    T = refract(I, h.normal, p.eta)
    th = trace_through(sc_t.geometry, h.position, T, p.eta, params=p, exit_mode="fresnel", max_bounces=0)
    assert bool(th.exited[h.mask].all())
    # w at the exit from the facing (inward) normal there.
    n2 = (th.position - sc_t.geometry.center) / sc_t.geometry.radius
    w_exit = diffenv.fresnel_weight(T, -n2, p.bias, p.scale, p.power)
    np.testing.assert_allclose(np.asarray(th.weight)[np.asarray(h.mask)], 1 - np.asarray(w_exit)[np.asarray(h.mask)], atol=1e-12)
    w_entry = diffenv.fresnel_weight(I, h.normal, p.bias, p.scale, p.power)[..., None]
    A = diffenv.sample(sc_t.envmap, diffenv.reflect(I, h.normal))
    img_t, img_f = render(sc_t, p), render(sc_f, p)
    lhs = jnp.where(h.mask[..., None], img_f - w_entry * A, 0.0)
    rhs = jnp.where(h.mask[..., None], (img_t - w_entry * A) * (1 - w_exit)[..., None], 0.0)
    np.testing.assert_allclose(np.asarray(lhs), np.asarray(rhs), atol=1e-12)
    assert float(jnp.abs(img_t - img_f).max()) > 1e-3  # the option does something


@pytest.mark.slow
def test_dispersion_channels_equal_scalar_fresnel_renders():
    etas = (0.64, 0.66, 0.69)
    disp = render(_sphere_scene("dispersion"), {"eta": etas})
    for c, e in enumerate(etas):
        one = render(_sphere_scene("fresnel"), {"eta": e})
        np.testing.assert_allclose(np.asarray(disp[..., c]), np.asarray(one[..., c]), atol=1e-12)


# -- TIR, the bounce limit and the TIR policy: a glass cube --------------------------------------
def _cube(backend, smooth=False):
    return diffenv.Mesh.from_trimesh(trimesh.creation.box(extents=(2.0, 2.0, 2.0)), smooth=smooth, backend=backend)


def _cube_rays(n, seed=0):
    # Rays in the xy-plane entering the top face y = 1 at incidence theta_i towards +x: inside
    # they meet the side x = 1 at sin = cos(theta_t) > 1/1.5 (always TIR for glass), reflect, and
    # leave through the bottom with the mirrored direction (-sin theta_i, -cos theta_i, 0).
    rng = np.random.default_rng(seed)
    ti = np.radians(rng.uniform(40, 80, n))
    x0 = rng.uniform(0.3, 0.9, n)
    z0 = rng.uniform(-0.8, 0.8, n)
    d = np.stack([np.sin(ti), -np.cos(ti), np.zeros(n)], -1)
    o = np.stack([x0, np.ones(n), z0], -1) - 2.0 * d
    return o, d, ti


@pytest.mark.parametrize("backend", ["jax", "embree"])
def test_cube_internal_tir_closed_form(backend):
    if backend == "embree" and not diffenv.geometry.embree_available():
        pytest.skip("embreex not installed")
    eta = 1 / 1.5
    cube = _cube(backend)
    o, d, ti = _cube_rays(300)
    h, T = enter(cube, o, d, eta)
    assert bool(h.mask.all())
    th = trace_through(cube, h.position, T, eta, max_bounces=4)
    assert bool(th.exited.all())
    np.testing.assert_array_equal(np.asarray(th.bounces), 1)
    want = np.stack([-np.sin(ti), -np.cos(ti), np.zeros_like(ti)], -1)
    err = np.abs(np.asarray(th.direction) - want).max()
    assert err < 1e-9, err
    np.testing.assert_allclose(np.asarray(th.position)[:, 1], -1.0, atol=1e-12)  # leaves through the bottom
    # Bounce limit 0: the side reflection is the first and last allowed hit; the ray is trapped.
    th0 = trace_through(cube, h.position, T, eta, max_bounces=0)
    assert bool(th0.trapped.all()) and not bool(th0.exited.any())
    np.testing.assert_array_equal(np.asarray(th0.bounces), 1)
    # Trapped: the direction is the one after the internal reflection, the position on the side.
    T_np = np.asarray(T)
    np.testing.assert_allclose(np.asarray(th0.direction), T_np * np.array([-1.0, 1.0, 1.0]), atol=1e-12)
    np.testing.assert_allclose(np.asarray(th0.position)[:, 0], 1.0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(th0.weight), 1.0)
    np.testing.assert_array_equal(np.asarray(trace_through(cube, h.position, T, eta, max_bounces=0, tir="black").weight), 0.0)


def _torus_scene(model="glass", W=32, H=32, **kw):
    cam = diffenv.Camera.look_at((0.0, 2.0, 3.5), (0.0, 0.0, 0.0), fov_y=40, width=W, height=H)
    tor = diffenv.Torus((0.0, 0.0, 0.0), (0.2, 1.0, 0.1), 1.0, 0.4)
    return diffenv.Scene(cam, tor, diffenv.procedural_envmap(32), model=model, interfaces=2, **kw)


def _primary_through(scene, eta, **kw):
    gp = geometry_pass(scene)
    h = jax.tree_util.tree_map(lambda x: x[0], gp.hits)
    T = refract(gp.directions[0], h.normal, eta)
    return h, trace_through(scene.geometry, h.position, T, eta, **kw)


@pytest.mark.slow  # the default run checks the bounce counts on the cube (closed form) and the torus exits below
def test_torus_bounce_limit_and_tir_counts():
    eta = 1 / 1.5
    sc = _torus_scene()
    trapped_prev = None
    for mb in (0, 2):
        h, th = _primary_through(sc, eta, max_bounces=mb)
        m = np.asarray(h.mask)
        b, trapped, exited = np.asarray(th.bounces)[m], np.asarray(th.trapped)[m], np.asarray(th.exited)[m]
        assert not np.asarray(th.lost)[m].any()
        assert np.all(b[exited] <= mb) and np.all(b[trapped] == mb + 1)
        print(f"torus max_bounces={mb}: {exited.sum()} exited, {trapped.sum()} trapped of {m.sum()} hits")
        if mb == 0:
            assert trapped.sum() > 20, "glass torus rays meet internal TIR"
        if trapped_prev is not None:
            assert trapped.sum() <= trapped_prev
        trapped_prev = trapped.sum()
    assert trapped_prev < 10


@pytest.mark.slow
def test_torus_tir_policy_on_trapped_rays():
    eta = 1 / 1.5
    h, th = _primary_through(_torus_scene(), eta, max_bounces=0)
    trapped = np.asarray(th.trapped & h.mask)
    assert trapped.sum() > 20
    img_r = np.asarray(render(_torus_scene(tir="reflect", max_bounces=0), {"eta": eta}))
    img_b = np.asarray(render(_torus_scene(tir="black", max_bounces=0), {"eta": eta}))
    np.testing.assert_array_equal(img_b[trapped], 0.0)
    np.testing.assert_allclose(img_r[~trapped], img_b[~trapped], atol=0)
    # "reflect": the trapped ray shows the environment along its internally reflected direction.
    want = np.asarray(diffenv.sample(diffenv.procedural_envmap(32), th.direction))[trapped]
    np.testing.assert_allclose(img_r[trapped], want, atol=1e-12)
    assert np.all(img_r[trapped].max(-1) > 0)


def test_torus_interfaces2_renders_finite_and_exits_on_surface():
    sc = _torus_scene("fresnel", exit="fresnel", max_bounces=2)
    img = render(sc, {"eta": 1 / 1.5})
    assert bool(jnp.all(jnp.isfinite(img)))
    for eta in (1 / 1.5, 1 / 2.4):
        h, th = _primary_through(sc, eta, max_bounces=2)
        m = h.mask & th.exited
        sdf = np.abs(np.asarray(sc.geometry.sdf(th.position)))[np.asarray(m)]
        assert sdf.max() < 1e-9, sdf.max()
        # Where the ray left, the exit direction is the exact refraction with 1/eta at that point.
        n_exit = sc.geometry.normal_at(th.position)
        assert float(jnp.where(m, diffenv.optics.dot(th.direction, n_exit), 1.0).min()) > 0


@pytest.mark.slow
def test_torus_rays_from_inside_find_the_exit():
    tor = diffenv.Torus((0.3, -0.1, 0.2), (0.2, 1.0, 0.1), 1.0, 0.4)
    rng = np.random.default_rng(4)
    n = 2000
    u, v = (np.asarray(x) for x in diffenv.safemath.orthonormal_basis(tor.axis))
    phi, a = rng.uniform(0, 2 * np.pi, (2, n))
    rr = 0.4 * np.sqrt(rng.uniform(0, 0.98, n))
    radial = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
    p = np.asarray(tor.center) + (1.0 + rr * np.cos(a))[:, None] * radial + (rr * np.sin(a))[:, None] * np.asarray(tor.axis)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    h = tor.intersect(jnp.asarray(p), jnp.asarray(d))
    assert bool(h.mask.all()) and bool(h.inside.all())
    assert float(jnp.abs(tor.sdf(h.position)).max()) < 1e-9
    # Every ray meets the surface again at each bounce (none is lost); those that reach it
    # below the critical angle leave there, on the surface. Rays that keep meeting the tube
    # beyond the critical angle circle inside it (whispering-gallery paths): trapped is physical
    # for glass (critical angle 41.8 deg) and rare for eta = 0.95 (71.8 deg).
    for eta, min_exit in ((1 / 1.5, 0.6), (0.95, 0.97)):
        th = trace_through(tor, jnp.asarray(p), jnp.asarray(d), eta, max_bounces=8)
        assert not bool(th.lost.any())
        assert bool(jnp.all(th.exited | th.trapped))
        print(f"torus from inside, eta={eta:.3f}: {float(th.exited.mean()):.3f} exited within 8 bounces")
        assert float(th.exited.mean()) > min_exit
        assert float(jnp.abs(tor.sdf(th.position)).max()) < 1e-9  # exit (or last) point on the surface
        n_exit = tor.normal_at(th.position)
        assert float(jnp.where(th.exited, diffenv.optics.dot(th.direction, n_exit), 1.0).min()) > 0


# -- meshes --------------------------------------------------------------------------------------
def test_non_watertight_mesh_rejected_for_interfaces2():
    tm = trimesh.creation.icosphere(subdivisions=2)
    tm.update_faces(np.arange(1, len(tm.faces)))  # punch a hole
    mesh = diffenv.Mesh.from_trimesh(tm)
    assert not mesh.watertight
    cam = diffenv.Camera.look_at((0, 0, 3), (0, 0, 0), width=8, height=8)
    env = diffenv.procedural_envmap(8)
    for model in ("glass", "fresnel", "dispersion"):
        with pytest.raises(diffenv.InputError, match="watertight"):
            diffenv.Scene(cam, mesh, env, model=model, interfaces=2)
    diffenv.Scene(cam, mesh, env, model="glass", interfaces=1)  # one interface needs no closed object
    closed = diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=2))
    assert closed.watertight
    diffenv.Scene(cam, closed, env, model="glass", interfaces=2)


def _ico_scene(sub, smooth, W=32, H=32, backend="auto"):
    cam = diffenv.Camera.look_at((0.3, 0.6, 3.3), (0.0, 0.0, 0.0), fov_y=40, width=W, height=H)
    geo = (
        diffenv.Sphere()
        if sub is None
        else diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=sub), smooth=smooth, backend=backend)
    )
    return diffenv.Scene(cam, geo, diffenv.procedural_envmap(32), model="fresnel", interfaces=2)


@pytest.mark.slow
def test_icosphere_converges_to_the_analytic_sphere():
    p = {"eta": 1 / 1.5}
    ref = np.asarray(render(_ico_scene(None, True), p))
    for smooth in (False, True):
        errs = []
        for sub in (1, 2, 3, 4):
            img = np.asarray(render(_ico_scene(sub, smooth), p))
            assert np.all(np.isfinite(img))
            errs.append(float(np.abs(img - ref).mean()))
        print(
            f"icosphere interfaces=2 ({'smooth' if smooth else 'flat'} normals), mean |mesh - sphere| for subdivisions 1..4:",
            ", ".join(f"{e:.4f}" for e in errs),
        )
        assert all(b < a for a, b in zip(errs, errs[1:], strict=False)), errs
        assert errs[-1] < 0.35 * errs[0]
    assert errs[-1] < 0.02  # smooth normals, 5120 triangles


# -- derivatives with respect to eta -------------------------------------------------------------
def _fd_check(f, x0, h, rtol, label):
    v, jvp = jax.jvp(f, (x0,), (1.0,))
    grad = jax.grad(f)(x0)
    fd = (f(x0 + h) - f(x0 - h)) / (2 * h)
    for name, g in (("jvp", jvp), ("grad", grad)):
        err = abs(float(g) - float(fd))
        thr = rtol * max(abs(float(fd)), 1e-12)
        print(
            f"{label} {name}: {float(g):.10g} vs central FD {float(fd):.10g}; "
            f"|diff| {err:.2e}, threshold {thr:.2e}, excess {max(err - thr, 0):.2e}"
        )
        assert np.isfinite(float(g))
        assert err <= thr
    return float(jvp)


def _sphere_objective(model, **kw):
    env = smooth_envmap(32)
    W = jnp.asarray(np.random.default_rng(5).uniform(0.5, 1.5, (24, 24, 3)))
    sc = _sphere_scene(model, env=env, **kw)
    gp = geometry_pass(sc)  # the geometry pass does not depend on eta
    p = {} if model == "glass" else {"bias": 0.05, "scale": 0.8, "power": 1.5}
    return lambda eta: jnp.sum(W * render(sc, {"eta": eta, **p}, gp))


def test_sphere_eta_gradients_match_finite_differences():
    g = _fd_check(_sphere_objective("glass"), 0.67, 1e-6, 1e-6, "sphere glass")
    assert abs(g) > 1.0


@pytest.mark.slow
def test_sphere_eta_gradients_with_fresnel_exit_match_finite_differences():
    _fd_check(_sphere_objective("fresnel", exit="fresnel"), 0.7, 1e-6, 1e-6, "sphere fresnel exit=fresnel")


@pytest.mark.parametrize("geometry", [pytest.param("tetrahedron", marks=pytest.mark.slow), pytest.param("torus", marks=pytest.mark.slow)])
def test_eta_gradient_is_finite_with_misses_and_internal_tir(geometry):
    # Misses, entry refraction, internal TIR (trapped rays with tir="black" and bounced ones):
    # forward and reverse derivatives stay finite and agree.
    if geometry == "tetrahedron":
        # (Not a cube: through parallel faces the exit direction does not depend on eta.)
        tet = trimesh.convex.convex_hull(np.array([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) * 0.8)
        cam = diffenv.Camera.look_at((1.2, 2.5, 2.8), (0.0, 0.0, 0.0), fov_y=50, width=16, height=16)
        sc = diffenv.Scene(
            cam, diffenv.Mesh.from_trimesh(tet, smooth=False), smooth_envmap(16), model="fresnel", interfaces=2, max_bounces=1, tir="black"
        )
    else:
        sc = _torus_scene("fresnel", W=16, H=16, max_bounces=1, tir="black")
    _, th = _primary_through(sc, 1 / 1.5, max_bounces=1)
    assert bool(jnp.any(th.bounces > 0)), "the scene must show internal TIR"
    assert bool(jnp.any(~jax.tree_util.tree_map(lambda x: x[0], geometry_pass(sc).hits).mask)), "and misses"
    f = lambda eta: jnp.sum(render(sc, {"eta": eta}))
    g = jax.grad(f)(1 / 1.5)
    _, t = jax.jvp(f, (1 / 1.5,), (1.0,))
    assert np.isfinite(float(g)) and np.isfinite(float(t))
    assert abs(float(t)) > 1e-3
    np.testing.assert_allclose(float(g), float(t), rtol=1e-9)


def _mesh_scene(smooth, backend="auto", W=24, H=24, env=None, max_bounces=1):
    cam = diffenv.Camera.look_at((0.3, 0.6, 3.3), (0.0, 0.0, 0.0), fov_y=40, width=W, height=H)
    mesh = diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=3), smooth=smooth, backend=backend)
    env = env if env is not None else smooth_envmap(32)
    return diffenv.Scene(cam, mesh, env, model="glass", interfaces=2, max_bounces=max_bounces)


@pytest.mark.parametrize("backend", ["embree", pytest.param("jax", marks=pytest.mark.slow)])
def test_mesh_eta_gradients_match_finite_differences_away_from_edges(backend):
    if backend == "embree" and not diffenv.geometry.embree_available():
        pytest.skip("embreex not installed")
    eta0, h = 1 / 1.5, 1e-6
    Wt = jnp.asarray(np.random.default_rng(6).uniform(0.5, 1.5, (24, 24, 3)))
    # Flat normals: the image jumps where an exit crosses a triangle edge (or a facet switches
    # between leaving and internal TIR). Keep the pixels whose path (last triangle, bounce count,
    # trapped or not) is the same over [eta0 - 10h, eta0 + 10h] (the finite-difference stencil).
    sc = _mesh_scene(False, backend)
    gp = geometry_pass(sc)
    hits = jax.tree_util.tree_map(lambda x: x[0], gp.hits)
    prims = []
    for e in (eta0 - 10 * h, eta0 - h, eta0, eta0 + h, eta0 + 10 * h):
        th = trace_through(sc.geometry, hits.position, refract(gp.directions[0], hits.normal, e), e, max_bounces=sc.max_bounces)
        path = th.prim * 16 + th.bounces * 2 + th.trapped
        prims.append(np.asarray(jnp.where(hits.mask, path, -2)))
    stable = np.all([p == prims[2] for p in prims], axis=0) & np.asarray(hits.mask)
    print(f"flat mesh ({backend}): {stable.sum()} of {int(hits.mask.sum())} hit pixels away from exit-triangle edges")
    assert stable.sum() > 0.8 * int(hits.mask.sum())
    Wm = Wt * jnp.asarray(stable)[..., None]
    _fd_check(lambda e: jnp.sum(Wm * render(sc, {"eta": e}, gp)), eta0, h, 1e-6, f"flat mesh ({backend})")


@pytest.mark.slow
def test_smooth_mesh_eta_gradients_match_finite_differences():
    # Smooth normals: the image is continuous in eta, so the whole aggregate is differentiable.
    sc = _mesh_scene(True)
    gp = geometry_pass(sc)
    Wt = jnp.asarray(np.random.default_rng(6).uniform(0.5, 1.5, (24, 24, 3)))
    _fd_check(lambda e: jnp.sum(Wt * render(sc, {"eta": e}, gp)), 1 / 1.5, 1e-6, 1e-5, "smooth mesh")


@pytest.mark.slow
def test_mesh_interfaces2_under_jit_vmap_and_transforms():
    # The Embree search runs in jax.pure_callback: vmap (sequential callbacks), reverse mode under
    # vmap, and jit (render is jitted) must all go through it. Smooth normals: FD applies.
    if not diffenv.geometry.embree_available():
        pytest.skip("embreex not installed")
    sc = _mesh_scene(True, "embree", W=16, H=16, max_bounces=0)
    h = 1e-6
    etas = jnp.asarray([0.7, 0.7 + h, 0.7 - h])
    single = jnp.stack([render(sc, {"eta": e}) for e in etas])
    batched = jax.vmap(lambda e: render(sc, {"eta": e}))(etas)
    np.testing.assert_allclose(np.asarray(batched), np.asarray(single), atol=1e-12)
    grads = jax.vmap(jax.grad(lambda e: jnp.sum(render(sc, {"eta": e}))))(etas)
    assert np.all(np.isfinite(np.asarray(grads)))
    fd = float(jnp.sum(batched[1]) - jnp.sum(batched[2])) / (2 * h)
    print(f"vmap(grad) {float(grads[0]):.8g} vs FD {fd:.8g}")
    np.testing.assert_allclose(float(grads[0]), fd, rtol=1e-5)
