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
        (dict(eye=[0, 0, 1], target=[0, 0, 0], fov_y=0.0), "camera.fov_y", "180"),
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
