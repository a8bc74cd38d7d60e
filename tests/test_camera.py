"""Pinhole camera: gluLookAt basis, pixel centres, ray directions, stratified supersampling."""

import _reference as ref
import numpy as np
import pytest

import diffenv
from diffenv import Camera

# float64 rays from the same closed forms: agreement to a few ulps.
TOL = 1e-12


def test_look_at_basis_is_glulookat():
    cam = Camera.look_at([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    r, u, b = np.asarray(cam.basis)
    f = -np.array([1.0, 2.0, 3.0]) / np.linalg.norm([1.0, 2.0, 3.0])
    s = np.cross(f, [0, 1, 0])
    s /= np.linalg.norm(s)
    np.testing.assert_allclose(r, s, atol=TOL)
    np.testing.assert_allclose(u, np.cross(s, f), atol=TOL)
    np.testing.assert_allclose(b, -f, atol=TOL)  # the camera looks along its own -z
    np.testing.assert_allclose(np.asarray(cam.basis) @ np.asarray(cam.basis).T, np.eye(3), atol=TOL)
    assert np.linalg.det(np.asarray(cam.basis)) == pytest.approx(1.0)  # right-handed


def test_default_camera_on_plus_z_has_world_axes():
    cam = Camera.look_at([0.0, 0.0, 5.0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(cam.basis), np.eye(3), atol=TOL)


def test_up_need_not_be_unit_or_orthogonal():
    a = Camera.look_at([0.0, 0.0, 5.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    b = Camera.look_at([0.0, 0.0, 5.0], [0.0, 0.0, 0.0], [0.0, 7.0, 3.0])
    np.testing.assert_allclose(np.asarray(a.basis), np.asarray(b.basis), atol=TOL)


def test_centre_ray_is_the_view_direction():
    eye, target = np.array([2.0, -1.0, 4.0]), np.array([0.5, 0.3, -0.2])
    cam = Camera.look_at(eye, target, [0.0, 1.0, 0.0], 50.0, 33, 21)  # odd sizes: a centre pixel exists
    o, d = (np.asarray(x) for x in cam.rays())
    assert d.shape == (1, 21, 33, 3) and o.shape == d.shape
    v = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(d[0, 10, 16], v, atol=TOL)
    np.testing.assert_allclose(o[0, 10, 16], eye, atol=0)


def test_ray_directions_are_unit_length():
    cam = Camera.look_at([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], fov_y=70.0, width=17, height=9, spp=4)
    d = np.asarray(cam.rays()[1])
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=TOL)


def test_pixel_centres_row_0_top_col_0_left():
    eye, target, up, fov = [0.3, 0.2, 4.0], [0.0, 0.1, 0.0], [0.0, 1.0, 0.0], 40.0
    W, H = 8, 6
    d = np.asarray(Camera.look_at(eye, target, up, fov, W, H).rays()[1])[0]
    for row, col in [(0, 0), (0, W - 1), (H - 1, 0), (H - 1, W - 1), (2, 5)]:
        np.testing.assert_allclose(d[row, col], ref.camera_ray(eye, target, up, fov, W, H, row, col), atol=TOL)
    # Row 0 looks up (+y here), column 0 looks left (-x here).
    assert d[0, 3, 1] > d[-1, 3, 1] and d[3, 0, 0] < d[3, -1, 0]


def test_field_of_view_is_vertical_and_spans_pixel_edges():
    # The top edge of row 0 is at +fov/2: row 0's centre is half a pixel below it.
    H, W, fov = 10, 20, 60.0
    d = np.asarray(Camera.look_at([0.0, 0.0, 0.0], [0.0, 0.0, -1.0], fov_y=fov, width=W, height=H).rays()[1])[0]
    th = np.tan(np.radians(fov / 2))
    np.testing.assert_allclose(d[0, W // 2, 1] / -d[0, W // 2, 2], th * (1 - 1 / H), atol=TOL)
    # Square pixels: horizontal spacing equals vertical spacing on the image plane.
    x = d[H // 2, :, 0] / -d[H // 2, :, 2]
    y = d[:, W // 2, 1] / -d[:, W // 2, 2]
    np.testing.assert_allclose(np.diff(x), 2 * th / H, atol=TOL)
    np.testing.assert_allclose(np.diff(y), -2 * th / H, atol=TOL)


@pytest.mark.parametrize("spp", [4, 9])
def test_square_spp_offsets_lie_in_their_grid_strata(spp):
    k = int(np.sqrt(spp))
    off = np.asarray(Camera.look_at([0.0, 0.0, 3.0], [0.0, 0.0, 0.0], width=5, height=4, spp=spp, seed=3).sample_offsets())
    assert off.shape == (spp, 4, 5, 2)
    assert np.all((off >= 0) & (off < 1))
    cells = np.floor(off * k).astype(int)
    for i in range(spp):
        # Sample i is in cell (i % k, i // k) of the k x k grid, at every pixel.
        assert np.all(cells[i, ..., 0] == i % k) and np.all(cells[i, ..., 1] == i // k)


def test_non_square_spp_offsets_are_n_rooks():
    n = 5
    off = np.asarray(Camera.look_at([0.0, 0.0, 3.0], [0.0, 0.0, 0.0], width=6, height=4, spp=n, seed=1).sample_offsets())
    assert np.all((off >= 0) & (off < 1))
    cx = np.floor(off[..., 0] * n).astype(int)
    cy = np.floor(off[..., 1] * n).astype(int)
    np.testing.assert_array_equal(cx, np.broadcast_to(np.arange(n)[:, None, None], cx.shape))
    # Every pixel uses each y stratum exactly once, in some per-pixel order.
    np.testing.assert_array_equal(np.sort(cy, axis=0), np.broadcast_to(np.arange(n)[:, None, None], cy.shape))
    assert len({tuple(cy[:, r, c]) for r in range(4) for c in range(6)}) > 1


def test_supersampling_is_deterministic_for_a_seed():
    make = lambda seed: Camera.look_at([0.0, 0.0, 3.0], [0.0, 0.0, 0.0], width=4, height=4, spp=4, seed=seed)  # noqa: E731
    a, b, c = (np.asarray(make(s).sample_offsets()) for s in (7, 7, 8))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_supersampled_rays_pass_through_their_pixel():
    eye, target, up, fov, W, H = [0.0, 0.0, 3.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], 45.0, 5, 4
    cam = Camera.look_at(eye, target, up, fov, W, H, spp=4, seed=2)
    off = np.asarray(cam.sample_offsets())
    d = np.asarray(cam.rays()[1])
    for i, (r, c) in enumerate([(0, 0), (3, 4), (1, 2), (2, 0)]):
        want = ref.camera_ray(eye, target, up, fov, W, H, r, c, off[i, r, c, 0], off[i, r, c, 1])
        np.testing.assert_allclose(d[i, r, c], want, atol=TOL)


def test_spp_1_uses_the_pixel_centre():
    off = np.asarray(Camera.look_at([0.0, 0.0, 3.0], [0.0, 0.0, 0.0], width=3, height=2).sample_offsets())
    np.testing.assert_array_equal(off, 0.5)


def test_with_size_and_with_spp_keep_the_view():
    cam = Camera.look_at([1.0, 1.0, 3.0], [0.0, 0.0, 0.0], fov_y=30.0, width=8, height=8)
    big = cam.with_size(16, 12)
    assert (big.width, big.height, big.fov_y) == (16, 12, 30.0)
    np.testing.assert_array_equal(np.asarray(big.basis), np.asarray(cam.basis))
    ss = cam.with_spp(4, seed=5)
    assert (ss.spp, ss.seed, ss.width) == (4, 5, 8)


@pytest.mark.parametrize(
    "kwargs,field,what",
    [
        (dict(eye=[0, 0, 1], target=[0, 0, 1]), "camera.target", "coincide"),
        (dict(eye=[0, 0, 1], target=[0, 0, 0], up=[0, 0, 0]), "camera.up", "zero length"),
        (dict(eye=[0, 0, 1], target=[0, 0, 0], up=[0, 0, 2]), "camera.up", "parallel"),
        (dict(eye=[0, 0, 1], target=[0, 0, 0], up=[0, 0, -1]), "camera.up", "parallel"),
        (dict(eye=[0, 0, np.nan], target=[0, 0, 0]), "camera.eye", "finite"),
        (dict(eye=[0, 0, 1], target=[0, 0, 0], fov_y=0.0), "camera.fov_y", "degrees"),
        (dict(eye=[0, 0, 1], target=[0, 0, 0], fov_y=180.0), "camera.fov_y", "180"),
        (dict(eye=[0, 0, 1], target=[0, 0, 0], width=0), "camera.width", "positive"),
        (dict(eye=[0, 0, 1], target=[0, 0, 0], height=-3), "camera.height", "positive"),
        (dict(eye=[0, 0, 1], target=[0, 0, 0], spp=0), "camera.spp", "positive"),
    ],
)
def test_bad_camera_input_raises_input_error_naming_the_field(kwargs, field, what):
    with pytest.raises(diffenv.InputError, match=what) as e:
        Camera.look_at(**kwargs)
    assert field in str(e.value)
    assert isinstance(e.value, ValueError)  # callers catching ValueError also catch it


# -- limits (issue 14) --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs,field,what",
    [
        (dict(eye=[0, 0, 1e300]), "camera.eye", "|x| <= 1e6, got [0, 0, 1e300]"),
        (dict(target=[2e6, 0, 0]), "camera.target", "|x| <= 1e6, got [2e6, 0, 0]"),
        (dict(target=[np.inf, 0, 0]), "camera.target", "expected 3 finite numbers"),
        (dict(up=[0, 1]), "camera.up", "expected 3 finite numbers, got [0, 1]"),
        (dict(eye="here"), "camera.eye", "expected 3 finite numbers"),
        (dict(fov_y=179.9999), "camera.fov_y", "[0.001, 179.999] degrees"),
        (dict(fov_y=np.nan), "camera.fov_y", "degrees"),
        (dict(fov_y="40"), "camera.fov_y", "expected a number"),
        (dict(width=8.5), "camera.width", "expected an integer, got 8.5"),
        (dict(width=64.0), "camera.width", "expected an integer"),
        (dict(height=True), "camera.height", "expected an integer"),
        (dict(width=16385), "camera.width", "at most 16384"),
        (dict(spp=4097), "camera.spp", "at most 4096"),
        (dict(seed=-1), "camera.seed", "[0, 4294967295]"),
        (dict(seed=2**32), "camera.seed", "[0, 4294967295]"),
    ],
)
def test_camera_values_are_bounded(kwargs, field, what):
    args = dict(eye=[0, 0, 4], target=[0, 0, 0])
    args.update(kwargs)
    with pytest.raises(diffenv.InputError) as e:
        Camera.look_at(**args)
    assert str(e.value).startswith(field + ":") and what in str(e.value), str(e.value)


def test_camera_limits_apply_to_with_size_and_with_spp():
    cam = Camera.look_at([0, 0, 4], [0, 0, 0])
    with pytest.raises(diffenv.InputError, match="camera.width: must be a positive integer at most 16384, got 100000"):
        cam.with_size(100000, 8)
    with pytest.raises(diffenv.InputError, match="camera.spp: expected an integer"):
        cam.with_spp(2.5)


def test_extreme_but_valid_directions_give_an_orthonormal_basis():
    for up, eye in (([1e300, 1e300, 0.0], [0.0, 0.0, 4.0]), ([0.0, 1e-320, 0.0], [0.0, 0.0, 4.0]), ([0.0, 1.0, 0.0], [0.0, 0.0, 1e-300])):
        b = np.asarray(Camera.look_at(eye, [0.0, 0.0, 0.0], up).basis)
        np.testing.assert_allclose(b @ b.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(b[2], [0.0, 0.0, 1.0], atol=1e-12)


def test_camera_memory_estimate(monkeypatch):
    from diffenv import limits

    monkeypatch.setattr(limits, "physical_memory", lambda: 2 * 10**9)  # 1 GB allowed
    # 512 x 512 rays x 1536 B (float32) x 2 (the tests run in float64) = 805 MB: fits.
    Camera.look_at([0, 0, 4], [0, 0, 0], width=512, height=512)
    with pytest.raises(diffenv.InputError) as e:
        Camera.look_at([0, 0, 4], [0, 0, 0], width=512, height=512, spp=2)
    assert str(e.value) == (
        "camera: a 512x512 render at 2 spp (524,288 rays) would need about 1.6 GB of memory, "
        "more than the 1.0 GB allowed (50% of this machine's 2.0 GB)"
    )
    Camera.look_at([0, 0, 4], [0, 0, 0], width=512, height=512, spp=2, dtype=np.float32)  # half the bytes per ray


@pytest.mark.parametrize(
    "model,kw",
    [
        ("fresnel", dict(interfaces=2)),
        pytest.param("dispersion", dict(interfaces=2, filter="trilinear"), marks=pytest.mark.slow),  # the worst case; 7 s to compile
    ],
)
def test_render_memory_per_ray_is_within_the_documented_estimate(model, kw):
    # XLA's own count of a jitted render's buffers (temporaries and output) per primary ray, against
    # RENDER_BYTES_PER_RAY (given for float32; the tests run in float64). The environment is tiny so
    # that the per-ray arrays dominate.
    import jax

    from diffenv import limits

    cam = Camera.look_at([0, 0, 4], [0, 0, 0], fov_y=40.0, width=64, height=64)
    scene = diffenv.Scene(cam, diffenv.Sphere(), diffenv.procedural_envmap(4), model, **kw)
    ma = jax.jit(lambda p: diffenv.render(scene, p)).lower(diffenv.make_params(model)).compile().memory_analysis()
    per_ray = (ma.temp_size_in_bytes + ma.output_size_in_bytes) / (64 * 64)
    assert 0 < per_ray <= limits.RENDER_BYTES_PER_RAY * np.dtype(cam.basis.dtype).itemsize / 4
