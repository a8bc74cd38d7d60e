"""Rendered images against a per-pixel numpy float64 reference, and the orientation of reflections.

The reference (``_reference.py`` plus the loop below) traces each pixel on its own: camera ray,
closed-form sphere hit (or numpy.roots for the torus), outward normal, GLSL reflect / refract,
and a bilinear cube lookup written from docs/conventions.md. Every render here uses one 33x33
camera shape (odd, so the middle pixel looks straight at the target) to share compilations.
"""

import _reference as ref
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffenv
from diffenv import Camera, CubeMap, Light, Scene, Sphere, Torus, kernel

W = H = 33
EYE, TARGET, UP, FOV = np.array([0.3, 0.5, 4.0]), np.array([0.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), 40.0
CENTER, RADIUS = np.array([0.05, -0.05, 0.0]), 1.0
# float64 on both sides; lookups are bilinear blends of the same texels, so the images agree to
# ~1e-14. Near-tangent pixels can round differently; 1e-9 still flags any real discrepancy (the
# texel values are O(1) and neighbouring texels differ by O(0.1)).
TOL = 1e-9

_render_jit = eqx.filter_jit(diffenv.render)


def render(scene, params=None, geometry_pass=None):
    """Jitted render. Parameters become the model's pytree of arrays first: filter_jit treats
    Python floats as static (a recompile per value) and dicts, None and pytrees as different
    structures, so this keeps one compilation per model and option set."""
    return _render_jit(scene, diffenv.make_params(scene.model, params), geometry_pass)


@pytest.fixture(scope="module")
def env():
    # Random texels: every lookup direction matters; seamless edges exercise the face padding.
    return CubeMap.from_faces(np.random.default_rng(41).uniform(size=(6, 8, 8, 3)))


@pytest.fixture(scope="module")
def cam():
    return Camera.look_at(EYE, TARGET, UP, FOV, W, H)


def _scene(cam, env, model, geometry=None, **kw):
    geometry = Sphere(CENTER, RADIUS) if geometry is None else geometry
    return Scene(cam, geometry, env, model, **{"edges": "seamless", **kw})


def _ref_colour(faces, model, params, d, o=EYE, edges="seamless", tir="reflect", lights=()):
    """Reference colour of one primary ray against the sphere (CENTER, RADIUS)."""
    look = lambda v: ref.sample_one(faces, v, "bilinear", edges)  # noqa: E731
    t = ref.sphere_hit(o, d, CENTER, RADIUS)
    if t is None or model == "skybox":
        return look(d)
    p = o + t * d
    N = (p - CENTER) / RADIUS
    R = ref.reflect(d, N)
    A = look(R)
    if model == "mirror":
        return A
    if model == "glossy":
        ph = ref.phong(p, N, -d, lights, params["ambient"], params["diffuse"], params["specular"], params["shininess"])
        return params["w"] * A + (1 - params["w"]) * ph
    eta = np.broadcast_to(np.asarray(params["eta"], float), (3,))
    refr = np.zeros(3)
    for c in range(3):
        T = ref.refract(d, N, eta[c])
        if not np.any(T):  # k < 0: total internal reflection
            refr[c] = A[c] if tir == "reflect" else 0.0
        else:
            refr[c] = look(T)[c]
    if model == "glass":
        return refr
    w = ref.fresnel_weight(d, N, params["bias"], params["scale"], params["power"])
    return w * A + (1 - w) * refr


def _ref_image(faces, model, params=None, **kw):
    faces = np.asarray(faces)
    out = np.zeros((H, W, 3))
    for r in range(H):
        for c in range(W):
            out[r, c] = _ref_colour(faces, model, params, ref.camera_ray(EYE, TARGET, UP, FOV, W, H, r, c), **kw)
    return out


def _sphere_mask():
    return np.array(
        [
            [ref.sphere_hit(EYE, ref.camera_ray(EYE, TARGET, UP, FOV, W, H, r, c), CENTER, RADIUS) is not None for c in range(W)]
            for r in range(H)
        ]
    )


def _check(img, want, mask=None):
    img = np.asarray(img)
    assert img.shape == (H, W, 3)
    err = np.abs(img - want)
    assert err.max() < TOL, f"max |render - reference| = {err.max():.3g} at {np.unravel_index(err.argmax(), err.shape)} (threshold {TOL})"


def test_sphere_covers_part_of_the_image():
    m = _sphere_mask()
    assert 0.2 < m.mean() < 0.8  # hits and misses are both exercised by the tests below


def test_skybox_render_is_the_environment_along_camera_rays(cam, env):
    img = render(Scene(cam, None, env, "skybox", edges="seamless"))
    _check(img, _ref_image(env.faces, "skybox"))


def test_mirror_sphere_matches_reference(cam, env):
    _check(render(_scene(cam, env, "mirror")), _ref_image(env.faces, "mirror"))


def test_mirror_sphere_with_clamp_edges_matches_reference(cam, env):
    _check(render(_scene(cam, env, "mirror", edges="clamp")), _ref_image(env.faces, "mirror", edges="clamp"))


@pytest.mark.parametrize("eta", [0.667, [0.62, 0.667, 0.71]], ids=["scalar", "rgb"])
def test_glass_sphere_matches_reference(cam, env, eta):
    params = {"eta": eta}
    _check(render(_scene(cam, env, "glass"), params), _ref_image(env.faces, "glass", params))


@pytest.mark.parametrize("tir", ["reflect", "black"])
def test_glass_sphere_tir_policy(cam, env, tir):
    # eta = 1.5 > 1 (e.g. glass to air): rays past the critical angle, near the rim, are TIR.
    params = {"eta": 1.5}
    img = np.asarray(render(_scene(cam, env, "glass", tir=tir), params))
    want = _ref_image(env.faces, "glass", params, tir=tir)
    _check(img, want)
    mirror = _ref_image(env.faces, "mirror")
    tir_px = np.zeros((H, W), bool)
    for r in range(H):
        for c in range(W):
            d = ref.camera_ray(EYE, TARGET, UP, FOV, W, H, r, c)
            t = ref.sphere_hit(EYE, d, CENTER, RADIUS)
            if t is not None:
                tir_px[r, c] = not np.any(ref.refract(d, (EYE + t * d - CENTER) / RADIUS, 1.5))
    assert tir_px.sum() > 20
    if tir == "black":
        np.testing.assert_array_equal(img[tir_px], 0.0)
    else:
        np.testing.assert_allclose(img[tir_px], mirror[tir_px], atol=TOL)
    assert np.all(img[~tir_px].sum(-1) > 0)


def test_glass_seen_from_inside_uses_the_inverse_eta(env):
    # The camera inside the sphere: the hit is the far root, the facing normal is the inward
    # one, and refraction uses 1/eta (0.667 -> 1.5, so off-axis rays are TIR and reflect).
    eye, c, rad, eta = np.array([2.2, 0.0, 0.0]), np.zeros(3), 3.0, 0.667
    tgt = eye + [0.0, 0.0, -1.0]
    cam_in = Camera.look_at(eye, tgt, UP, 60.0, W, H)
    img = np.asarray(render(Scene(cam_in, Sphere(c, rad), env, "glass", edges="seamless"), {"eta": eta}))
    faces = np.asarray(env.faces)
    want = np.zeros_like(img)
    n_tir = 0
    for r in range(H):
        for col in range(W):
            d = ref.camera_ray(eye, tgt, UP, 60.0, W, H, r, col)
            p = eye + ref.sphere_hit(eye, d, c, rad) * d
            N = -(p - c) / rad
            T = ref.refract(d, N, 1 / eta)
            n_tir += not np.any(T)
            want[r, col] = ref.sample_one(faces, T if np.any(T) else ref.reflect(d, N), "bilinear", "seamless")
    assert 0 < n_tir < H * W
    _check(img, want)


def test_fresnel_sphere_matches_reference(cam, env):
    params = {"eta": 0.667, "bias": 0.1, "scale": 0.9, "power": 2.0}
    _check(render(_scene(cam, env, "fresnel"), params), _ref_image(env.faces, "fresnel", params))


def test_fresnel_sphere_with_clamped_weight_matches_reference(cam, env):
    # bias + scale > 1: the weight saturates at 1 near the rim (pure reflection there).
    params = {"eta": 0.7, "bias": 0.3, "scale": 1.5, "power": 1.0}
    _check(render(_scene(cam, env, "fresnel"), params), _ref_image(env.faces, "fresnel", params))


@pytest.mark.parametrize("eta", [(0.65, 0.67, 0.69), (1.2, 1.35, 1.5)], ids=["air-glass", "with-tir"])
@pytest.mark.parametrize("tir", ["reflect", "black"])
def test_dispersion_sphere_matches_reference(cam, env, eta, tir):
    params = {"eta": list(eta), "bias": 0.05, "scale": 0.95, "power": 2.5}
    img = render(_scene(cam, env, "dispersion", tir=tir), params)
    _check(img, _ref_image(env.faces, "dispersion", params, tir=tir))


def test_dispersion_channels_refract_differently(cam, env):
    params = {"eta": [0.6, 0.67, 0.74], "bias": 0.0, "scale": 0.0, "power": 1.0}  # w = 0: refraction only
    img = np.asarray(render(_scene(cam, env, "dispersion"), params))
    for c, e in enumerate(params["eta"]):
        single = np.asarray(render(_scene(cam, env, "glass"), {"eta": e}))
        np.testing.assert_allclose(img[..., c], single[..., c], atol=TOL)
    assert not np.allclose(img[..., 0], np.asarray(render(_scene(cam, env, "glass"), {"eta": 0.67}))[..., 0])


def test_glossy_sphere_with_lights_matches_reference(cam, env):
    lights_ref = [("point", [3.0, 4.0, 5.0], [1.0, 0.9, 0.8]), ("directional", [-1.0, 1.0, 0.5], [0.3, 0.3, 0.4])]
    lights = tuple(Light(v, c, k) for k, v, c in lights_ref)
    params = {"w": 0.3, "ambient": [0.05, 0.06, 0.07], "diffuse": [0.6, 0.5, 0.4], "specular": [0.4, 0.4, 0.4], "shininess": 24.0}
    img = render(_scene(cam, env, "glossy", lights=lights), params)
    _check(img, _ref_image(env.faces, "glossy", params, lights=lights_ref))


def test_misses_show_the_environment_for_every_model(cam, env):
    miss = ~_sphere_mask()
    sky = _ref_image(env.faces, "skybox")
    for model, params in [("mirror", None), ("glass", {"eta": 1.5}), ("fresnel", None), ("glossy", None)]:
        img = np.asarray(render(_scene(cam, env, model), params))
        np.testing.assert_allclose(img[miss], sky[miss], atol=TOL)


def test_geometry_pass_reuse_gives_the_same_image(cam, env):
    scene = _scene(cam, env, "fresnel")
    gp = eqx.filter_jit(diffenv.geometry_pass)(scene)
    assert gp.hits.mask.shape == (1, H, W)
    a = np.asarray(render(scene, {"eta": 0.7}))
    b = np.asarray(render(scene, {"eta": 0.7}, gp))
    np.testing.assert_allclose(a, b, atol=1e-14)  # same arithmetic, fused differently by XLA


def test_supersampled_render_is_the_mean_over_samples(env):
    cam4 = Camera.look_at(EYE, TARGET, UP, FOV, W, H, spp=4, seed=3)
    img = np.asarray(render(_scene(cam4, env, "mirror")))
    off = np.asarray(cam4.sample_offsets())
    faces = np.asarray(env.faces)
    for r, c in [(16, 16), (5, 20), (25, 9), (0, 0), (10, 26)]:
        cols = [_ref_colour(faces, "mirror", None, ref.camera_ray(EYE, TARGET, UP, FOV, W, H, r, c, *off[i, r, c])) for i in range(4)]
        np.testing.assert_allclose(img[r, c], np.mean(cols, axis=0), atol=TOL)


# -- orientation with the ramp environment ---------------------------------------------------------


RAMP_FOV = 25.0  # the unit sphere at distance 5 fills most of the 33x33 image


@pytest.fixture(scope="module")
def ramp_mirror():
    """A mirror sphere at the origin seen from +z (looking at -z), in the ramp environment.

    Red = face/5, green = s, blue = t (bilinear reproduces the ramps exactly away from edges).
    """
    cam = Camera.look_at([0.0, 0.0, 5.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], RAMP_FOV, W, H)
    img = np.asarray(render(Scene(cam, Sphere([0.0, 0.0, 0.0], 1.0), diffenv.ramp_envmap(16), "mirror")))
    return img


def _reflection_angle(row, col):
    """Angle of the reflected ray from +z, in the plane of the view axis (hand geometry: 2*alpha + beta)."""
    d = ref.camera_ray([0, 0, 5], [0, 0, 0], [0, 1, 0], RAMP_FOV, W, H, row, col)
    t = ref.sphere_hit(np.array([0.0, 0.0, 5.0]), d, [0, 0, 0], 1.0)
    p = np.array([0.0, 0.0, 5.0]) + t * d
    alpha = np.arccos(p[2])  # normal's angle from +z (unit sphere: N = p)
    beta = np.arccos(-d[2])  # incident ray's angle from -z
    return 2 * alpha + beta


def test_ramp_mirror_centre_reflects_the_face_behind_the_camera(ramp_mirror):
    # I = -z, N = +z: R = +z, face 4 (+Z) at its centre.
    np.testing.assert_allclose(ramp_mirror[16, 16], [4 / 5, 0.5, 0.5], atol=1e-12)


def test_ramp_mirror_top_reflects_plus_y(ramp_mirror):
    # Above the centre, R = (0, sin phi, cos phi) with phi = 2 alpha + beta in (45, 90) degrees:
    # +Y (face 2), sc = rx = 0 -> s = 0.5, tc = rz -> t = (cot(phi) + 1)/2 > 0.5.
    row = 7
    phi = _reflection_angle(row, 16)
    assert np.radians(45) < phi < np.radians(90)
    np.testing.assert_allclose(ramp_mirror[row, 16], [2 / 5, 0.5, (1 / np.tan(phi) + 1) / 2], atol=1e-9)


def test_ramp_mirror_bottom_reflects_minus_y(ramp_mirror):
    # -Y (face 3): sc = rx = 0 -> s = 0.5, tc = -rz -> t = (1 - cot(phi))/2 < 0.5.
    row = H - 1 - 7
    phi = _reflection_angle(row, 16)
    np.testing.assert_allclose(ramp_mirror[row, 16], [3 / 5, 0.5, (1 - 1 / np.tan(phi)) / 2], atol=1e-9)


def test_ramp_mirror_right_reflects_plus_x(ramp_mirror):
    # +X (face 0): sc = -rz -> s = (1 - cot(phi))/2 < 0.5, tc = -ry = 0 -> t = 0.5.
    col = W - 1 - 7
    phi = _reflection_angle(16, col)
    np.testing.assert_allclose(ramp_mirror[16, col], [0.0, (1 - 1 / np.tan(phi)) / 2, 0.5], atol=1e-9)


def test_ramp_mirror_left_reflects_minus_x(ramp_mirror):
    # -X (face 1): sc = +rz -> s = (1 + cot(phi))/2 > 0.5, t = 0.5.
    phi = _reflection_angle(16, 7)
    np.testing.assert_allclose(ramp_mirror[16, 7], [1 / 5, (1 + 1 / np.tan(phi)) / 2, 0.5], atol=1e-9)


def test_ramp_mirror_rim_reflects_the_back_face(ramp_mirror):
    # Near the top rim phi > 135 degrees: R points mostly to -z, face 5 (-Z): sc = -rx = 0 ->
    # s = 0.5, tc = -ry < 0 -> t < 0.5.
    row = next(
        r
        for r in range(H)
        if ref.sphere_hit(np.array([0.0, 0.0, 5.0]), ref.camera_ray([0, 0, 5], [0, 0, 0], [0, 1, 0], RAMP_FOV, W, H, r, 16), [0, 0, 0], 1.0)
    )
    phi = _reflection_angle(row, 16)
    assert phi > np.radians(135)
    px = ramp_mirror[row, 16]
    assert px[0] == pytest.approx(1.0) and px[1] == pytest.approx(0.5, abs=1e-12) and px[2] < 0.5


def test_ramp_background_corner_shows_minus_z_unflipped(ramp_mirror):
    # Top-left corner ray (x < 0, y > 0, mostly -z): face 5, s = (-rx/|rz| + 1)/2 > 0.5 and
    # t = (-ry/|rz| + 1)/2 < 0.5: the image is not mirrored.
    d = ref.camera_ray([0, 0, 5], [0, 0, 0], [0, 1, 0], RAMP_FOV, W, H, 0, 0)
    want = [1.0, (-d[0] / -d[2] + 1) / 2, (-d[1] / -d[2] + 1) / 2]
    np.testing.assert_allclose(ramp_mirror[0, 0], want, atol=1e-9)
    assert want[1] > 0.5 > want[2]


# -- torus ------------------------------------------------------------------------------------------

TORUS = dict(center=[0.0, 0.0, 0.0], axis=[0.0, 1.0, 0.0], major=1.0, minor=0.35)


def _torus_ref(eye, faces):
    """Reference mask, mirror colours and a 'well-conditioned' flag per pixel."""
    mask = np.zeros((H, W), bool)
    ok = np.ones((H, W), bool)
    col = np.zeros((H, W, 3))
    P = np.polynomial.polynomial
    for r in range(H):
        for c in range(W):
            d = ref.camera_ray(eye, TARGET, UP, FOV, W, H, r, c)
            real, gap, quartic = ref.torus_roots(eye, d, TORUS["center"], TORUS["axis"], TORUS["major"], TORUS["minor"])
            pos = real[real > 0]
            if pos.size:
                t = pos[0]
                mask[r, c] = True
                # A near-double root (grazing ray) can round either way: leave it out.
                ok[r, c] = abs(P.polyval(t, P.polyder(quartic))) > 1e-2 and (pos.size < 2 or pos[1] - pos[0] > 1e-3)
                p = eye + t * d
                col[r, c] = ref.sample_one(
                    faces, ref.reflect(d, ref.torus_normal(p, TORUS["center"], TORUS["axis"], TORUS["major"])), "bilinear", "seamless"
                )
            else:
                ok[r, c] = gap > 1e-3
                col[r, c] = ref.sample_one(faces, d, "bilinear", "seamless")
    return mask, col, ok


@pytest.mark.parametrize("eye", [[0.0, 2.5, 3.5], [0.0, 0.0, 4.0]], ids=["above", "side-view"])
def test_torus_render_hit_mask_and_mirror_colours_match_reference(env, eye):
    eye = np.asarray(eye)
    cam = Camera.look_at(eye, TARGET, UP, FOV, W, H)
    scene = Scene(cam, Torus(**TORUS), env, "mirror", edges="seamless")
    gp = eqx.filter_jit(diffenv.geometry_pass)(scene)
    mask = np.asarray(gp.hits.mask[0])
    img = np.asarray(render(scene, None, gp))
    want_mask, want_col, ok = _torus_ref(eye, np.asarray(env.faces))
    assert ok.mean() > 0.97 and 0.15 < want_mask.mean() < 0.8
    np.testing.assert_array_equal(mask[ok], want_mask[ok])
    # Colours: the normal from the numpy root is good to ~1e-12, so the lookups agree closely.
    err = np.abs(img - want_col)[ok]
    assert err.max() < 1e-7, f"max colour error {err.max():.3g} (threshold 1e-7)"


def test_render_accepts_material_pytrees_and_rejects_unknown_parameters(cam, env):
    scene = _scene(cam, env, "glass")
    a = np.asarray(render(scene, diffenv.Glass(0.7)))
    b = np.asarray(render(scene, {"eta": 0.7}))
    np.testing.assert_array_equal(a, b)
    with pytest.raises(diffenv.InputError, match="power"):
        diffenv.render(scene, {"eta": 0.7, "power": 2.0})


def test_render_output_is_finite_everywhere(cam, env):
    # Grazing, TIR and zero-direction paths must never make NaNs.
    for model, params in [("glass", {"eta": 1.5}), ("dispersion", {"eta": [1.3, 1.4, 1.5]}), ("fresnel", {"eta": 1.2})]:
        assert np.all(np.isfinite(np.asarray(render(_scene(cam, env, model), params))))


def test_scene_rejects_bad_options(cam, env):
    with pytest.raises(diffenv.InputError, match="scene.tir"):
        Scene(cam, Sphere(), env, "glass", tir="absorb")
    with pytest.raises(diffenv.InputError, match="scene.geometry"):
        Scene(cam, None, env, "mirror")
    with pytest.raises(diffenv.InputError, match="scene.interfaces"):
        Scene(cam, diffenv.Plane(), env, "glass", interfaces=2)


def test_trace_is_a_deprecated_alias_of_geometry_pass():
    env = diffenv.procedural_envmap(8)
    cam = Camera.look_at(eye=(0, 0, 3), target=(0, 0, 0), width=6, height=5)
    scene = diffenv.Scene(cam, diffenv.Sphere((0, 0, 0), 1.0), env, "mirror")
    with pytest.warns(DeprecationWarning, match="geometry_pass"):
        old = eqx.filter_jit(diffenv.trace)(scene)  # compiled: op by op it took seconds
    new = eqx.filter_jit(diffenv.geometry_pass)(scene)
    assert all(bool(jnp.array_equal(a, b)) for a, b in zip(jax.tree.leaves(old), jax.tree.leaves(new), strict=True))


def _shapes(jaxpr):
    """Every variable shape in a (closed) jaxpr and its sub-jaxprs."""
    out = []
    for eqn in jaxpr.eqns:
        out += [tuple(v.aval.shape) for v in eqn.outvars]
        for p in eqn.params.values():
            for sub in p if isinstance(p, (tuple, list)) else [p]:
                if hasattr(sub, "jaxpr"):
                    out += _shapes(sub.jaxpr if hasattr(sub.jaxpr, "eqns") else sub.jaxpr.jaxpr)
    return out


@pytest.mark.parametrize("path", ["kernel", "jax"])
def test_render_computes_the_pass_and_texture_once_and_vmap_over_cameras_pads_the_cube_map_once(cam, env, path, monkeypatch):
    """render() computes the geometry pass and the cube map's texture as their own steps (a
    conditional each, so that XLA does not fuse them into the shading); under vmap over cameras the
    texture must stay unbatched: a batched one becomes a select over operands broadcast to the
    batch, one copy per view. The pure-JAX path pads the cube map; the kernel reads the faces as
    they are and gathers only their one-texel borders (6 (4 S + 4) texels)."""
    if path == "kernel" and not kernel.active():
        pytest.skip("the kernel is not built here")
    if path == "jax":
        monkeypatch.setenv(kernel.ENV, "jax")
    scene = Scene(cam, Sphere(), env, "fresnel", edges="seamless")
    params = diffenv.Fresnel()
    S, C = env.faces.shape[1], env.faces.shape[-1]
    built = (6 * (4 * S + 4), C) if path == "kernel" else diffenv.prepare_texture(scene).table.shape
    eyes = jnp.stack([cam.eye, cam.eye + jnp.asarray([0.2, 0.0, 0.0], cam.eye.dtype)])

    def one(eye):
        return diffenv.render(eqx.tree_at(lambda s: s.camera.eye, scene, eye), params)

    closed = jax.make_jaxpr(jax.vmap(one))(eyes)
    # The reference's pass and texture are conditionals; the kernel computes the sphere's hits
    # itself and gathers the border outside any conditional.
    conds = sum(e.primitive.name == "cond" for e in closed.jaxpr.eqns)
    assert conds >= 1 if path == "jax" else conds == 0
    shapes = _shapes(closed.jaxpr)
    assert built in shapes  # built once ...
    assert (2, *built) not in shapes  # ... not per view
    if path == "kernel":
        assert diffenv.prepare_texture(scene).table.shape not in shapes  # no padded copy at all
    # The values (render_views against per-view renders: tests/test_parallel.py): here only the trace.
