"""The dielectric model: the exact Fresnel reflectance, the chain of internal reflections, and its eta-derivatives.

The reflectance is checked against the textbook formulas in n1 and n2 written out in numpy
float64 (and against energy conservation with the textbook transmittance), the renderer against
a white furnace (a constant environment gives every pixel the constant; with ``tir="black"``
the loss is the analytic weight left after ``max_bounces``), against the normal-incidence series
on a sphere's centre pixel, and against an independent numpy tracer of the same chain. The
derivatives in eta (forward and reverse) are compared with central finite differences in float64
on a sphere, a torus, a smooth icosphere and a glass box (internal TIR).
"""

from __future__ import annotations

import _reference as ref
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from helpers import FD64, FD64_RENDER, all_derivatives_finite, check_grads, smooth_cubemap, unit

import diffenv
from diffenv.materials import Dielectric
from diffenv.optics import fresnel_dielectric, refract
from diffenv.shading import trace_through

render = eqx.filter_jit(diffenv.render)
geometry_pass = eqx.filter_jit(diffenv.geometry_pass)
fresnel = jax.jit(fresnel_dielectric)
EYE = (0.4, 0.7, 3.0)


# -- numpy references ----------------------------------------------------------------------------
def np_fresnel(cos_i, n1, n2):
    """Unpolarised reflectance from the textbook amplitude coefficients (Hecht, Optics, §4.6.2), in n1 and n2.

    ``rs = (n1 cos_i - n2 cos_t) / (n1 cos_i + n2 cos_t)``, ``rp = (n2 cos_i - n1 cos_t) /
    (n2 cos_i + n1 cos_t)``, Snell ``n1 sin_i = n2 sin_t``; ``sin_t > 1`` is TIR (reflectance 1).
    Also returns the textbook transmittance ``(n2 cos_t) / (n1 cos_i) (ts^2 + tp^2) / 2``.
    """
    cos_i, n1, n2 = np.broadcast_arrays(*(np.asarray(x, np.float64) for x in (cos_i, n1, n2)))
    sin_t = n1 / n2 * np.sqrt(1.0 - cos_i**2)
    tir = sin_t > 1.0
    cos_t = np.sqrt(np.where(tir, 0.0, 1.0 - sin_t**2))
    rs = (n1 * cos_i - n2 * cos_t) / (n1 * cos_i + n2 * cos_t)
    rp = (n2 * cos_i - n1 * cos_t) / (n2 * cos_i + n1 * cos_t)
    ts = 2 * n1 * cos_i / (n1 * cos_i + n2 * cos_t)
    tp = 2 * n1 * cos_i / (n2 * cos_i + n1 * cos_t)
    R = np.where(tir, 1.0, (rs**2 + rp**2) / 2)
    T = np.where(tir, 0.0, n2 * cos_t / (n1 * cos_i) * (ts**2 + tp**2) / 2)
    return R, T


def np_far_root(o, d, center, radius):
    """The larger root of ``|o + t d - c| = r`` (the next hit of a ray leaving a sphere from inside)."""
    oc = o - center
    b = oc @ d
    c = oc @ oc - radius**2
    return -b + np.sqrt(max(b * b - c, 0.0))


def np_dielectric_pixel(faces, eye, d, center, radius, eta, interfaces, max_bounces, tir, channel):
    """One primary ray through a dielectric sphere, one colour channel: the chain of conventions.md §4.4."""
    env = lambda v: ref.sample_one(faces, v)[channel]  # noqa: E731
    t = ref.sphere_hit(eye, d, center, radius)
    if t is None:
        return env(d)
    P = eye + t * d
    n = (P - center) / radius
    inside = d @ n > 0
    N = -n if inside else n
    e = 1 / eta if inside else eta
    cos_i = -(N @ d)
    F = np_fresnel(cos_i, e, 1.0)[0]  # n1 / n2 = e
    R = ref.reflect(d, N)
    T = ref.refract(d, N, e)
    T = T / np.linalg.norm(T) if np.any(T != 0) else T
    if interfaces == 1:
        return F * env(R) + ((1 - F) * env(T) if F < 1 else 0.0)
    col, pos, cur, w = (F * env(R), P, T, 1 - F) if not inside else ((1 - F) * env(T) if F < 1 else 0.0, P, R, F)
    for _ in range(max_bounces + 1):
        if w == 0:
            break
        q = pos + np_far_root(pos, cur, center, radius) * cur
        N = -(q - center) / radius  # inward: facing the ray
        Fk = np_fresnel(-(N @ cur), 1 / eta, 1.0)[0]
        if Fk < 1:
            ex = ref.refract(cur, N, 1 / eta)
            col += w * (1 - Fk) * env(ex / np.linalg.norm(ex))
        w *= Fk
        pos, cur = q, ref.reflect(cur, N)
    return col + (w * env(cur) if tir == "reflect" else 0.0)


def camera(W=8, H=8, eye=EYE, fov=40.0):
    return diffenv.Camera.look_at(eye, (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), fov, W, H)


def constant_env(c=0.7, size=4):
    return diffenv.CubeMap.from_faces(np.full((6, size, size, 3), c))


def icosphere(subdivisions=2, smooth=True):
    return diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0), smooth=smooth)


def glass_box():
    return diffenv.Mesh.from_trimesh(trimesh.creation.box(extents=(2.0, 2.0, 2.0)), smooth=False)


def torus():
    return diffenv.Torus((0.0, 0.0, 0.0), (0.2, 1.0, 0.1), 0.9, 0.35)


# -- the reflectance -----------------------------------------------------------------------------
def test_reference_conserves_energy():
    # The reference itself: R + T = 1 from the independent textbook transmittance.
    rng = np.random.default_rng(0)
    cos_i = rng.uniform(0.01, 1.0, 2000)
    n1, n2 = rng.uniform(1.0, 2.5, 2000), rng.uniform(1.0, 2.5, 2000)
    R, T = np_fresnel(cos_i, n1, n2)
    np.testing.assert_allclose(R + T, 1.0, atol=1e-13)


def test_fresnel_matches_the_textbook_reference_with_tir():
    rng = np.random.default_rng(1)
    n = 4000
    N = unit(rng.standard_normal((n, 3)))
    I = unit(rng.standard_normal((n, 3)))
    I = np.where(np.sum(I * N, -1, keepdims=True) > 0, -I, I)  # N faces the ray
    eta = np.exp(rng.uniform(np.log(0.3), np.log(3.0), n))
    got = np.asarray(fresnel(I, N, eta))
    want, _ = np_fresnel(-np.sum(N * I, -1), eta, 1.0)
    tir = want == 1.0
    assert 0.1 * n < tir.sum() < 0.5 * n, "the sample must hold TIR and non-TIR cases"
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert np.all(got[tir] == 1.0)


@pytest.mark.parametrize("n", [1.0, 1.2, 1.333, 1.5, 2.417])
def test_fresnel_normal_incidence(n):
    I, N = np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0])
    want = ((1 - n) / (1 + n)) ** 2
    assert float(fresnel(I, N, 1 / n)) == pytest.approx(want, abs=1e-15)  # entering the denser medium
    assert float(fresnel(I, N, n)) == pytest.approx(want, abs=1e-15)  # leaving it


def test_fresnel_is_the_same_for_a_ray_and_its_refraction():
    # Stokes reciprocity: the inside of a sphere sees the entry's F (the white-furnace loss uses it).
    rng = np.random.default_rng(2)
    N = np.tile([0.0, 0.0, 1.0], (500, 1))
    th = rng.uniform(0, 1.5, 500)
    I = np.stack([np.sin(th), np.zeros(500), -np.cos(th)], -1)
    eta = rng.uniform(0.4, 0.95, 500)
    T = np.asarray(refract(I, N, eta))
    np.testing.assert_allclose(np.asarray(fresnel(T, N, 1 / eta)), np.asarray(fresnel(I, N, eta)), atol=1e-13)


def test_fresnel_degenerate_cases():
    z, x = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    assert float(fresnel(x, z, 0.667)) == 1.0  # grazing
    assert float(fresnel(x, z, 1.0)) == 1.0  # grazing with eta = 1 (a vanishing denominator)
    assert float(fresnel(unit([0.3, 0.1, -0.9]), z, 1.0)) == pytest.approx(0.0, abs=1e-15)  # no interface
    assert float(fresnel(-z, z, 0.0)) == 1.0
    assert float(fresnel(z, z, 0.667)) == float(fresnel(-z, z, 0.667))  # a normal facing away: the flipped one's value
    assert float(fresnel(-z * (1 + 1e-15), z, 0.667)) == pytest.approx(0.04, abs=1e-3)  # cos_i rounded past 1


def _fresnel_of_angle(th, eta):
    I = jnp.stack([jnp.sin(th), jnp.zeros_like(th), -jnp.cos(th)], -1)
    return fresnel_dielectric(I, jnp.array([0.0, 0.0, 1.0]), eta)


def test_fresnel_derivatives_match_finite_differences():
    rng = np.random.default_rng(3)
    eta = rng.uniform(0.4, 1.6, 64)
    # Angles at least 0.02 rad from the critical one (where the derivative is unbounded).
    crit = np.arcsin(np.minimum(1 / eta, 1.0))
    th = rng.uniform(0.0, 1.5, 64)
    th = np.where(np.abs(th - crit) < 0.02, th - 0.05, th)
    check_grads(_fresnel_of_angle, (th, eta), **FD64, name="fresnel_dielectric", basis=False, n_random=3)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_fresnel_derivatives_finite_at_tir_onset_grazing_and_normal_incidence(dtype):
    dt = jnp.dtype(dtype)
    crit = np.arcsin(1 / 1.5)
    th = np.array([crit, crit - 1e-9, crit + 1e-9, crit - 1e-7, np.pi / 2, np.pi / 2 - 1e-9, 0.0, 0.3, np.pi / 2])
    eta = np.array([1.5, 1.5, 1.5, 1.5, 0.667, 1.0, 1.0, 1e-3, 1.0])
    d = all_derivatives_finite(_fresnel_of_angle, (jnp.asarray(th, dt), jnp.asarray(eta, dt)), name=f"fresnel_dielectric {dtype}")
    assert np.all((np.asarray(d.value) >= 0) & (np.asarray(d.value) <= 1))


# -- the renderer: white furnace ----------------------------------------------------------------
FURNACE = [
    pytest.param(("sphere", 1, 0.667, EYE), id="sphere-1-interface"),
    pytest.param(("sphere", 2, 0.667, EYE), id="sphere-2-interfaces"),
    pytest.param(("sphere", 2, 1.3, EYE), id="sphere-less-dense-entry-tir"),
    pytest.param(("sphere", 2, (0.6, 0.667, 0.74), EYE), id="sphere-rgb-eta"),
    pytest.param(("sphere", 2, 0.667, (0.1, 0.2, 0.3)), id="sphere-camera-inside"),
    pytest.param(("mesh", 2, 0.667, EYE), id="icosphere-2-interfaces"),
    pytest.param(("box", 2, 0.667, (1.5, 3.0, 2.5)), id="box-internal-tir"),
    pytest.param(("torus", 2, 0.667, EYE), id="torus-2-interfaces", marks=pytest.mark.slow),
]
GEOMETRY = {"sphere": lambda: diffenv.Sphere(), "mesh": icosphere, "box": glass_box, "torus": torus}


@pytest.mark.parametrize("case", FURNACE)
def test_white_furnace_with_tir_reflect_gives_the_environment(case):
    geo, interfaces, eta, eye = case
    c = 0.7
    sc = diffenv.Scene(camera(eye=eye), GEOMETRY[geo](), constant_env(c), "dielectric", interfaces=interfaces, max_bounces=3)
    assert bool(jnp.any(geometry_pass(sc).hits.mask)), "the object must be in view"
    img = np.asarray(render(sc, Dielectric(jnp.asarray(eta, float))))
    err = np.abs(img - c).max()
    print(f"{geo} interfaces={interfaces} eta={eta}: max |pixel - {c}| = {err:.2e}")
    assert err <= 1e-12


@pytest.mark.parametrize("max_bounces", [0, 3])
def test_white_furnace_loss_with_tir_black_is_the_weight_left_after_max_bounces(max_bounces):
    # A sphere: every internal hit of a ray meets the surface at its entry angle (the chord is
    # symmetric), and F is the same for a ray and its refraction, so the weight left after
    # max_bounces + 1 internal hits is (1 - F0) F0^(max_bounces + 1), F0 the entry reflectance.
    c, eta, W = 0.7, 0.667, 8
    kw = dict(interfaces=2, max_bounces=max_bounces)
    cam = camera(W, W)
    env = constant_env(c)
    black = np.asarray(render(diffenv.Scene(cam, diffenv.Sphere(), env, "dielectric", tir="black", **kw), Dielectric(eta)))
    want = np.full((W, W), c)
    for r in range(W):
        for col in range(W):
            d = ref.camera_ray(EYE, (0, 0, 0), (0, 1, 0), 40.0, W, W, r, col)
            t = ref.sphere_hit(np.array(EYE), d, np.zeros(3), 1.0)
            if t is None:
                continue
            n = np.array(EYE) + t * d
            F0 = np_fresnel(-(n @ d), eta, 1.0)[0]
            want[r, col] = c * (1 - (1 - F0) * F0 ** (max_bounces + 1))
    assert np.any(want < c), "some pixels must hit the sphere"
    err = np.abs(black - want[..., None]).max()
    print(f"max_bounces={max_bounces}: largest loss {c - want.min():.3e}, max |render - analytic| = {err:.2e}")
    assert err <= 1e-12


@pytest.mark.parametrize("interfaces", [1, 2])
def test_centre_pixel_at_normal_incidence(interfaces):
    # The environment is black except the +Z face, behind the camera on the +z axis. The centre
    # ray (9x9: a pixel centre on the axis) meets the sphere at normal incidence, so its
    # reflection goes straight back to +Z: F = ((1 - n)/(1 + n))^2. Inside, the light exiting at
    # the back goes to the black -Z, and what exits at the front (after 1, 3, ... internal
    # reflections) and the remainder (reflected back towards +z by the last, back, hit) are white.
    n, mb = 1.5, 4
    F = ((1 - n) / (1 + n)) ** 2
    faces = np.zeros((6, 4, 4, 3))
    faces[4] = 1.0
    cam = diffenv.Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 30.0, 9, 9)
    out = {}
    for tir in ("reflect", "black"):
        sc = diffenv.Scene(
            cam, diffenv.Sphere(), diffenv.CubeMap.from_faces(faces), "dielectric", interfaces=interfaces, max_bounces=mb, tir=tir
        )
        out[tir] = np.asarray(render(sc, Dielectric(1 / n)))[4, 4]
    if interfaces == 1:
        want = {"reflect": F, "black": F}
    else:
        front = (1 - F) ** 2 * (F + F**3)  # exits at internal hits 2 and 4
        want = {"reflect": F + front + (1 - F) * F ** (mb + 1), "black": F + front}
    for tir in out:
        print(f"interfaces={interfaces} tir={tir}: centre {out[tir]} vs {want[tir]:.17g}")
        np.testing.assert_allclose(out[tir], want[tir], rtol=0, atol=1e-12)


# -- the renderer against an independent numpy tracer --------------------------------------------
@pytest.mark.parametrize(
    "case",
    [
        pytest.param((2, 0.7, EYE, "reflect"), id="2-interfaces"),
        pytest.param((2, (0.62, 0.7, 0.78), EYE, "black"), id="rgb-eta-tir-black"),
        pytest.param((1, 0.7, EYE, "reflect"), id="1-interface"),
        pytest.param((2, 0.7, (0.2, -0.1, 0.35), "reflect"), id="camera-inside"),
    ],
)
def test_sphere_render_matches_a_numpy_tracer_of_the_chain(case):
    interfaces, eta, eye, tir = case
    W, mb = 8, 3
    center, radius = np.array([0.05, -0.02, 0.0]), 1.0
    faces = np.random.default_rng(4).uniform(0, 1, (6, 8, 8, 3))
    sc = diffenv.Scene(
        camera(W, W, eye=eye),
        diffenv.Sphere(center, radius),
        diffenv.CubeMap.from_faces(faces),
        "dielectric",
        interfaces=interfaces,
        max_bounces=mb,
        tir=tir,
    )
    img = np.asarray(render(sc, Dielectric(jnp.asarray(eta, float))))
    etas = np.broadcast_to(np.asarray(eta, float), (3,))
    want = np.zeros((W, W, 3))
    for r in range(W):
        for col in range(W):
            d = ref.camera_ray(eye, (0, 0, 0), (0, 1, 0), 40.0, W, W, r, col)
            for ch in range(3):
                want[r, col, ch] = np_dielectric_pixel(faces, np.array(eye, float), d, center, radius, etas[ch], interfaces, mb, tir, ch)
    err = np.abs(img - want).max()
    print(f"max |render - numpy chain| = {err:.2e}")
    assert err <= 1e-10


def test_rgb_eta_channels_equal_scalar_renders():
    etas = (0.6, 0.667, 0.75)
    sc = diffenv.Scene(camera(), diffenv.Sphere(), smooth_cubemap(8), "dielectric", interfaces=2, max_bounces=1)
    rgb = np.asarray(render(sc, Dielectric(jnp.asarray(etas))))
    for c, e in enumerate(etas):
        np.testing.assert_allclose(rgb[..., c], np.asarray(render(sc, Dielectric(e)))[..., c], rtol=0, atol=1e-14)


# -- derivatives in eta ---------------------------------------------------------------------------
def _eta_fn(scene):
    gp = geometry_pass(scene)  # the primary hits do not depend on eta
    tex = diffenv.prepare_texture(scene)
    return lambda eta: render(scene, Dielectric(eta), gp, tex)


def _check_eta(scene, etas, name):
    f = _eta_fn(scene)
    for eta in etas:
        check_grads(f, (jnp.asarray(eta, float),), **FD64_RENDER, name=f"{name} eta={eta}")


def _internal_tir_seen(scene, eta):
    """Whether some primary ray meets internal TIR inside the object (the glass path's bounce count)."""
    gp = geometry_pass(scene)
    h = jax.tree_util.tree_map(lambda x: x[0], gp.hits)
    T = refract(gp.directions[0], h.normal, eta)
    th = jax.jit(lambda p, t: trace_through(scene.geometry, p, t, eta, max_bounces=scene.max_bounces))(h.position, T)
    return bool(jnp.any(h.mask & (th.bounces > 0)))


@pytest.mark.parametrize("interfaces", [1, 2])
def test_sphere_eta_derivatives_match_finite_differences(interfaces):
    rng = np.random.default_rng(5)
    etas = [*rng.uniform(0.6, 0.85, 2).tolist(), 0.999, 1.001]  # random, and either side of eta = 1
    sc = diffenv.Scene(
        camera(), diffenv.Sphere((0.05, -0.02, 0.0), 1.0), smooth_cubemap(16), "dielectric", interfaces=interfaces, max_bounces=1
    )
    _check_eta(sc, etas, f"sphere interfaces={interfaces}")


@pytest.mark.slow
def test_sphere_rgb_eta_derivatives_match_finite_differences():
    sc = diffenv.Scene(camera(), diffenv.Sphere(), smooth_cubemap(16), "dielectric", interfaces=2, max_bounces=2)
    _check_eta(sc, [(0.62, 0.667, 0.71)], "sphere rgb")


@pytest.mark.slow  # mesh eta derivatives stay in the default run in test_interfaces
def test_glass_box_eta_derivatives_with_internal_tir():
    # Flat faces: the value jumps only where a path crosses a box edge (none within the FD step
    # at these pixels); rays entering the top and meeting a side are totally reflected there.
    sc = diffenv.Scene(camera(eye=(1.5, 3.0, 2.5)), glass_box(), smooth_cubemap(16), "dielectric", interfaces=2, max_bounces=1)
    assert _internal_tir_seen(sc, 0.667), "the scene must show internal TIR"
    _check_eta(sc, [0.667, 0.7], "glass box")


@pytest.mark.slow
def test_icosphere_eta_derivatives_match_finite_differences():
    # Smooth normals: continuous in eta (kinks only where a path crosses a triangle edge).
    sc = diffenv.Scene(camera(), icosphere(1), smooth_cubemap(16), "dielectric", interfaces=2, max_bounces=2)
    _check_eta(sc, [0.7, 0.999], "icosphere")


@pytest.mark.slow
def test_torus_eta_derivatives_with_internal_tir():
    sc = diffenv.Scene(camera(), torus(), smooth_cubemap(16), "dielectric", interfaces=2, max_bounces=1)
    assert _internal_tir_seen(sc, 0.667), "the scene must show internal TIR"
    _check_eta(sc, [0.667, 0.999], "torus")


@pytest.mark.parametrize("dtype", ["float64", pytest.param("float32", marks=pytest.mark.slow)])
def test_eta_derivatives_finite_at_grazing_and_tir_onset(dtype):
    # A wide view of a sphere: silhouette (grazing) pixels; eta = 1.5 is a less dense sphere
    # whose rim totally reflects on entry, with its onset inside the image; eta = 1 exactly.
    dt = jnp.dtype(dtype)
    cam = camera(8, 8, eye=(0.0, 0.3, 2.2), fov=70.0)
    sc = diffenv.Scene(cam, diffenv.Sphere(), smooth_cubemap(8), "dielectric", interfaces=2, max_bounces=1)
    sc = jax.tree_util.tree_map(lambda x: x.astype(dt) if eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.floating) else x, sc)
    f = _eta_fn(sc)
    for eta in (1.5, 1.0, 0.667):
        d = all_derivatives_finite(f, (jnp.asarray(eta, dt),), name=f"dielectric render {dtype} eta={eta}", jac_argnums=())
        assert np.asarray(d.value).dtype == dt


# -- scene checks ---------------------------------------------------------------------------------
def test_scene_checks():
    env = constant_env()
    with pytest.raises(diffenv.InputError, match="closed object"):
        diffenv.Scene(camera(), diffenv.Plane(), env, "dielectric")
    ico = trimesh.creation.icosphere(1)
    open_mesh = diffenv.Mesh.from_trimesh(trimesh.Trimesh(ico.vertices, ico.faces[1:]))  # one triangle missing
    with pytest.raises(diffenv.InputError, match="not watertight"):
        diffenv.Scene(camera(), open_mesh, env, "dielectric")
    with pytest.raises(diffenv.InputError, match="exit='fresnel'"):
        diffenv.Scene(camera(), diffenv.Sphere(), env, "dielectric", exit="fresnel")
    assert np.asarray(diffenv.make_params("dielectric", {"eta": [0.6, 0.65, 0.7]}).eta).shape == (3,)
    with pytest.raises(diffenv.InputError, match="no parameter"):
        diffenv.make_params("dielectric", {"bias": 0.1})
