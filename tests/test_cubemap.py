"""The cube-map face table (docs/conventions.md §2) and the CubeMap loaders / exporters."""

import struct
import zlib

import _reference as ref
import imageio.v3 as iio
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffenv
from diffenv import CubeMap
from diffenv.cubemap import FACE_NAMES, LECTURE_NAMES, face_st_to_direction

cube_face_st = jax.jit(diffenv.cube_face_st)  # one compile per shape instead of op-by-op dispatch


def _st(d):
    f, s, t = cube_face_st(jnp.asarray(d, float))
    return int(f), float(s), float(t)


# -- face table ------------------------------------------------------------------------------

AXES = [((1, 0, 0), 0), ((-1, 0, 0), 1), ((0, 1, 0), 2), ((0, -1, 0), 3), ((0, 0, 1), 4), ((0, 0, -1), 5)]


@pytest.mark.parametrize("d,face", AXES)
def test_axis_directions_select_their_face_at_its_centre(d, face):
    assert _st(d) == (face, 0.5, 0.5)


# One direction inside each quadrant of each face, worked out by hand from the face table of docs/conventions.md.
# The component that becomes sc has magnitude 1 and the one that becomes tc magnitude 0.5, with
# |ma| = 2, so s is 0.25 or 0.75 and t is 0.375 or 0.625: a swapped s/t or a wrong sign shows.
QUADRANTS = [
    # +X: sc = -rz, tc = -ry
    ((2, -0.5, -1), 0, 0.75, 0.625),
    ((2, -0.5, 1), 0, 0.25, 0.625),
    ((2, 0.5, -1), 0, 0.75, 0.375),
    ((2, 0.5, 1), 0, 0.25, 0.375),
    # -X: sc = +rz, tc = -ry
    ((-2, -0.5, 1), 1, 0.75, 0.625),
    ((-2, -0.5, -1), 1, 0.25, 0.625),
    ((-2, 0.5, 1), 1, 0.75, 0.375),
    ((-2, 0.5, -1), 1, 0.25, 0.375),
    # +Y: sc = +rx, tc = +rz
    ((1, 2, 0.5), 2, 0.75, 0.625),
    ((-1, 2, 0.5), 2, 0.25, 0.625),
    ((1, 2, -0.5), 2, 0.75, 0.375),
    ((-1, 2, -0.5), 2, 0.25, 0.375),
    # -Y: sc = +rx, tc = -rz
    ((1, -2, -0.5), 3, 0.75, 0.625),
    ((-1, -2, -0.5), 3, 0.25, 0.625),
    ((1, -2, 0.5), 3, 0.75, 0.375),
    ((-1, -2, 0.5), 3, 0.25, 0.375),
    # +Z: sc = +rx, tc = -ry
    ((1, -0.5, 2), 4, 0.75, 0.625),
    ((-1, -0.5, 2), 4, 0.25, 0.625),
    ((1, 0.5, 2), 4, 0.75, 0.375),
    ((-1, 0.5, 2), 4, 0.25, 0.375),
    # -Z: sc = -rx, tc = -ry
    ((-1, -0.5, -2), 5, 0.75, 0.625),
    ((1, -0.5, -2), 5, 0.25, 0.625),
    ((-1, 0.5, -2), 5, 0.75, 0.375),
    ((1, 0.5, -2), 5, 0.25, 0.375),
]


@pytest.mark.parametrize("d,face,s,t", QUADRANTS)
def test_face_quadrants_match_hand_derived_table(d, face, s, t):
    assert _st(d) == (face, s, t)


def test_face_table_batch_matches_scalar_reference_on_random_directions():
    rng = np.random.default_rng(5)
    d = rng.normal(size=(2000, 3))
    f, s, t = (np.asarray(x) for x in cube_face_st(d))
    want = np.array([ref.face_st(x) for x in d])
    np.testing.assert_array_equal(f, want[:, 0].astype(int))
    np.testing.assert_allclose(s, want[:, 1], atol=1e-15)  # float64 division, one rounding each
    np.testing.assert_allclose(t, want[:, 2], atol=1e-15)


def test_face_table_ignores_direction_length():
    rng = np.random.default_rng(6)
    d = rng.normal(size=(100, 3))
    a = [np.asarray(x) for x in cube_face_st(d)]
    b = [np.asarray(x) for x in cube_face_st(d * 7.5)]
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_allclose(a[1], b[1], atol=1e-15)
    np.testing.assert_allclose(a[2], b[2], atol=1e-15)


TIES = [
    ((1, 1, 0), (0, 0.5, 0.0)),  # |x| = |y|: X wins
    ((1, 0, 1), (0, 0.0, 0.5)),  # |x| = |z|: X wins
    ((1, 1, 1), (0, 0.0, 0.0)),  # all equal: X wins
    ((-1, 1, 1), (1, 1.0, 0.0)),
    ((1, -1, 0), (0, 0.5, 1.0)),
    ((0, 1, 1), (2, 0.5, 1.0)),  # |y| = |z|: Y wins
    ((0, 1, -1), (2, 0.5, 0.0)),
    ((0, -1, -1), (3, 0.5, 1.0)),
    ((0, -1, 1), (3, 0.5, 0.0)),
]


@pytest.mark.parametrize("d,want", TIES)
def test_face_ties_go_x_before_y_before_z(d, want):
    assert _st(d) == want


def test_zero_direction_selects_face_0_at_centre():
    assert _st((0.0, 0.0, 0.0)) == (0, 0.5, 0.5)
    # -0.0 compares >= 0 (the positive face), so the all-negative-zero direction is the same.
    assert _st((-0.0, -0.0, -0.0)) == (0, 0.5, 0.5)


def test_negative_zero_minor_components_count_as_positive():
    # >= 0 is positive: -0.0 in a minor component does not change face, s or t.
    assert _st((-0.0, 1.0, 0.0)) == (2, 0.5, 0.5)
    assert _st((0.0, -0.0, -1.0)) == (5, 0.5, 0.5)


def test_face_st_to_direction_inverts_the_face_table():
    rng = np.random.default_rng(8)
    face = rng.integers(0, 6, size=500)
    s, t = rng.uniform(0.01, 0.99, size=(2, 500))
    d = face_st_to_direction(face, s, t)
    f2, s2, t2 = (np.asarray(x) for x in cube_face_st(d))
    np.testing.assert_array_equal(f2, face)
    np.testing.assert_allclose(s2, s, atol=1e-14)
    np.testing.assert_allclose(t2, t, atol=1e-14)


# -- loaders -----------------------------------------------------------------------------------


def _faces_u8(S=8, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(6, S, S, 3), dtype=np.uint8)


def _write_faces(folder, faces, names, prefix="", ext=".png"):
    folder.mkdir(parents=True, exist_ok=True)
    for name, img in zip(names, faces, strict=True):
        iio.imwrite(folder / f"{prefix}{name}{ext}", img)
    return folder


def test_from_faces_scales_integers_and_keeps_face_order():
    u8 = _faces_u8()
    cm = CubeMap.from_faces(u8)
    assert cm.faces.shape == (6, 8, 8, 3) and cm.size == 8
    assert cm.faces.dtype == jnp.float64  # x64 is on in the tests: JAX's default float
    np.testing.assert_allclose(np.asarray(cm.faces), u8 / 255.0, atol=0)


def test_from_files_accepts_a_list_in_face_order(tmp_path):
    u8 = _faces_u8(seed=1)
    _write_faces(tmp_path, u8, FACE_NAMES)
    cm = CubeMap.from_files([tmp_path / f"{n}.png" for n in FACE_NAMES])
    np.testing.assert_array_equal(np.asarray(cm.faces), u8 / 255.0)


@pytest.mark.parametrize("names", [FACE_NAMES, LECTURE_NAMES], ids=["posx", "lecture"])
def test_from_files_accepts_a_mapping_with_either_name_set(tmp_path, names):
    u8 = _faces_u8(seed=2)
    _write_faces(tmp_path, u8, names)
    # Shuffled mapping order: the names, not the order, decide the faces.
    mapping = {n.upper() if i % 2 else n: tmp_path / f"{n}.png" for i, n in reversed(list(enumerate(names)))}
    cm = CubeMap.from_files(mapping)
    np.testing.assert_array_equal(np.asarray(cm.faces), u8 / 255.0)


@pytest.mark.parametrize("names", [FACE_NAMES, LECTURE_NAMES], ids=["posx", "lecture"])
@pytest.mark.parametrize("prefix", ["", "cm_"])
def test_from_folder_reads_both_name_sets_with_optional_prefix(tmp_path, names, prefix):
    u8 = _faces_u8(seed=3)
    _write_faces(tmp_path, u8, names, prefix=prefix)
    (tmp_path / "notes.txt").write_text("not an image")
    cm = CubeMap.from_folder(tmp_path)  # prefix detected
    np.testing.assert_array_equal(np.asarray(cm.faces), u8 / 255.0)
    cm2 = CubeMap.from_folder(tmp_path, prefix=prefix)  # prefix given
    np.testing.assert_array_equal(np.asarray(cm2.faces), u8 / 255.0)


def test_from_folder_lecture_names_map_to_gl_faces(tmp_path):
    # right/left/top/bottom/front/back are +X/-X/+Y/-Y/+Z/-Z: constant faces make the mapping visible.
    for i, name in enumerate(LECTURE_NAMES):
        iio.imwrite(tmp_path / f"cm_{name}.png", np.full((4, 4, 3), 40 * i, np.uint8))
    cm = CubeMap.from_folder(tmp_path)
    np.testing.assert_array_equal(np.asarray(cm.faces)[:, 0, 0, 0], 40 * np.arange(6) / 255.0)


def test_png_8_bit_values_scale_by_255(tmp_path):
    img = np.arange(64 * 3, dtype=np.uint8).reshape(8, 8, 3)
    faces = np.stack([img] * 6)
    _write_faces(tmp_path, faces, FACE_NAMES)
    np.testing.assert_array_equal(np.asarray(CubeMap.from_folder(tmp_path).faces), faces / 255.0)


def _paeth(a, b, c):
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def _write_png16(path, img):
    """A minimal 16-bit PNG encoder (no interlace), so the test controls the file exactly.

    Row r uses PNG filter type r % 5 (None, Sub, Up, Average, Paeth), so every filter a real
    encoder may choose is exercised on decode.
    """
    img = np.asarray(img, dtype=">u2")
    h, w, c = img.shape
    bpp = 2 * c
    rows = [np.frombuffer(img[r].tobytes(), np.uint8).astype(np.int64) for r in range(h)]
    raw = b""
    for r, x in enumerate(rows):
        b = rows[r - 1] if r else np.zeros_like(x)
        a = np.concatenate([np.zeros(bpp, np.int64), x[:-bpp]])
        cc = np.concatenate([np.zeros(bpp, np.int64), b[:-bpp]])
        pred = [np.zeros_like(x), a, b, (a + b) // 2, _paeth(a, b, cc)][r % 5]
        raw += bytes([r % 5]) + ((x - pred) & 255).astype(np.uint8).tobytes()

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 16, {1: 0, 3: 2, 4: 6}[c], 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def test_png_16_bit_rgb_keeps_full_precision(tmp_path):
    # Regression: Pillow decodes 16-bit colour PNGs to 8 bits; values must keep 16-bit precision.
    rng = np.random.default_rng(4)
    faces = rng.integers(0, 65536, size=(6, 8, 8, 3)).astype(np.uint16)
    for name, img in zip(FACE_NAMES, faces, strict=True):
        _write_png16(tmp_path / f"{name}.png", img)
    # The test file is a valid PNG for an independent decoder (Pillow, which keeps the high byte).
    pil = iio.imread(tmp_path / "posx.png")
    np.testing.assert_array_equal(pil, faces[0] >> 8 if pil.dtype == np.uint8 else faces[0])
    got = np.asarray(CubeMap.from_folder(tmp_path).faces)
    np.testing.assert_allclose(got, faces / 65535.0, atol=1e-15)


def test_png_16_bit_rgba_drops_alpha_and_keeps_precision(tmp_path):
    rng = np.random.default_rng(14)
    faces = rng.integers(0, 65536, size=(6, 4, 4, 4)).astype(np.uint16)
    for name, img in zip(FACE_NAMES, faces, strict=True):
        _write_png16(tmp_path / f"{name}.png", img)
    got = np.asarray(CubeMap.from_folder(tmp_path).faces)
    np.testing.assert_allclose(got, faces[..., :3] / 65535.0, atol=1e-15)


def test_png_16_bit_grey_repeats_to_rgb(tmp_path):
    rng = np.random.default_rng(9)
    faces = rng.integers(0, 65536, size=(6, 8, 8)).astype(np.uint16)
    for name, img in zip(FACE_NAMES, faces, strict=True):
        iio.imwrite(tmp_path / f"{name}.png", img)
    got = np.asarray(CubeMap.from_folder(tmp_path).faces)
    np.testing.assert_allclose(got, np.repeat(faces[..., None], 3, -1) / 65535.0, atol=1e-15)


def _srgb_decode(c):
    # IEC 61966-2-1, written out independently.
    return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4


def test_linear_option_decodes_srgb(tmp_path):
    img = np.arange(64 * 3, dtype=np.uint8).reshape(8, 8, 3)
    _write_faces(tmp_path, np.stack([img] * 6), FACE_NAMES)
    stored = np.asarray(CubeMap.from_folder(tmp_path).faces)
    lin = np.asarray(CubeMap.from_folder(tmp_path, linear=True).faces)
    want = np.vectorize(_srgb_decode)(img / 255.0)
    np.testing.assert_allclose(lin[2], want, atol=1e-14)
    np.testing.assert_allclose(stored[2], img / 255.0, atol=0)  # default: values as stored
    assert lin[0, 0, 0, 0] == 0.0 and lin[0, -1, -1, -1] < stored[0, -1, -1, -1] < 1


def _smooth_cubemap(S):
    return CubeMap.from_faces(ref.smooth_colour(ref.texel_directions(S)))


@pytest.mark.parametrize("layout,shape", [("horizontal", (24, 32, 3)), ("vertical", (32, 24, 3))])
def test_cross_round_trips_through_array_and_file(tmp_path, layout, shape):
    u8 = _faces_u8(seed=11)
    cm = CubeMap.from_faces(u8)
    cross = cm.to_cross(layout)
    assert cross.shape == shape
    np.testing.assert_array_equal(np.asarray(CubeMap.from_cross(cross).faces), np.asarray(cm.faces))
    p = tmp_path / f"{layout}.png"
    iio.imwrite(p, np.round(cross * 255).astype(np.uint8))
    np.testing.assert_array_equal(np.asarray(CubeMap.from_cross(p).faces), np.asarray(cm.faces))


def test_horizontal_cross_layout_cells():
    # Constant faces: the value in each cell names the face placed there.
    faces = np.broadcast_to((np.arange(6) + 1.0)[:, None, None, None] / 10, (6, 4, 4, 3))
    cross = CubeMap.from_faces(faces).to_cross("horizontal")[::4, ::4, 0] * 10
    np.testing.assert_allclose(cross, [[0, 3, 0, 0], [2, 5, 1, 6], [0, 4, 0, 0]], atol=1e-12)


def test_cross_layouts_are_continuous_across_inner_boundaries():
    # A smooth function of direction: neighbouring cells must meet with matching values, which
    # checks the layout against the face table (and the 180-degree turn of -Z in the vertical cross).
    S = 16
    cm = _smooth_cubemap(S)
    h = cm.to_cross("horizontal")
    v = cm.to_cross("vertical")
    pairs = []
    for cr, cc in [(1, 0), (1, 1), (1, 2)]:  # -X|+Z, +Z|+X, +X|-Z
        pairs.append((h[cr * S : (cr + 1) * S, (cc + 1) * S - 1], h[cr * S : (cr + 1) * S, (cc + 1) * S]))
    for img in (h, v):
        pairs.append((img[S - 1, S : 2 * S], img[S, S : 2 * S]))  # +Y over +Z
        pairs.append((img[2 * S - 1, S : 2 * S], img[2 * S, S : 2 * S]))  # +Z over -Y
    pairs.append((v[3 * S - 1, S : 2 * S], v[3 * S, S : 2 * S]))  # -Y over (rotated) -Z
    # Adjacent texels are 1/S of a face apart; smooth_colour changes by at most ~0.6 per unit of
    # direction, so a correct neighbour differs by < 0.05, a wrong one typically by 0.1-0.5.
    for a, b in pairs:
        assert np.max(np.abs(a - b)) < 0.05


def test_to_cross_rejects_unknown_layout():
    with pytest.raises(ValueError, match="layout"):
        _smooth_cubemap(4).to_cross("diagonal")


def _latlong_of(fn, H, W):
    # conventions.md §2.9 mapping: columns at u = (col + 0.5)/W, rows at v = row/(H - 1).
    phi = 2 * np.pi * (np.arange(W) + 0.5) / W
    theta = np.pi * np.arange(H) / (H - 1)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    d = np.stack([np.sin(ph) * np.sin(th), np.cos(th), -np.cos(ph) * np.sin(th)], axis=-1)
    return fn(d), d


def test_from_equirect_samples_the_function_at_texel_directions():
    img, _ = _latlong_of(ref.smooth_colour, 129, 256)
    cm = CubeMap.from_equirect(img, size=8)
    want = ref.smooth_colour(ref.texel_directions(8))
    # Bilinear resampling of a smooth function on a 129x256 grid: error ~ h^2 f''/8 < 1e-3.
    np.testing.assert_allclose(np.asarray(cm.faces), want, atol=1e-3)


def test_from_equirect_default_size_is_a_quarter_of_the_width():
    img, _ = _latlong_of(ref.smooth_colour, 17, 32)
    assert CubeMap.from_equirect(img).size == 8


def test_to_equirect_samples_the_cube_map_along_latlong_directions():
    cm = _smooth_cubemap(16)
    img = cm.to_equirect(33, 64)
    want, _ = _latlong_of(ref.smooth_colour, 33, 64)
    # Seamless bilinear lookups into a 16^2-per-face sampling of the smooth function: the
    # interpolation error is about h^2 |f''| / 8 per axis, with texels h <= 0.125 rad and
    # |f''| <= 1.5 (green: 0.3 sin(2x + z)), i.e. up to ~6e-3 (measured 4.6e-3).
    np.testing.assert_allclose(img, want, atol=6e-3)


def test_to_equirect_orientation_hand_checked():
    # Constant faces: row 0 is the +y pole, the middle row the horizon; u = 0 is -z, u = 0.25 is
    # +x, u = 0.5 is +z, u = 0.75 is -x (phi = 2 pi u, direction (sin phi, 0, -cos phi) there).
    faces = np.broadcast_to((np.arange(6) / 5.0)[:, None, None, None], (6, 4, 4, 3))
    img = CubeMap.from_faces(faces).to_equirect(33, 64, filter="nearest")[..., 0] * 5
    assert round(img[0, 20]) == 2 and round(img[-1, 20]) == 3
    np.testing.assert_allclose(img[16, [0, 16, 32, 48, 63]], [5, 0, 4, 1, 5], atol=1e-12)


def test_equirect_round_trip_of_a_smooth_cube_map():
    cm = _smooth_cubemap(16)
    back = CubeMap.from_equirect(cm.to_equirect(33, 64), size=16)
    np.testing.assert_allclose(np.asarray(back.faces), np.asarray(cm.faces), atol=5e-3)


def test_from_equirect_reads_a_file(tmp_path):
    img, _ = _latlong_of(ref.smooth_colour, 33, 64)
    q = np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)
    iio.imwrite(tmp_path / "env.png", q)
    a = np.asarray(CubeMap.from_equirect(tmp_path / "env.png", size=8).faces)
    b = np.asarray(CubeMap.from_equirect(q / 255.0, size=8).faces)
    np.testing.assert_allclose(a, b, atol=1e-15)


@pytest.mark.parametrize(
    "shape,what",
    [((6, 4, 5, 3), "square"), ((5, 4, 4, 3), "shape"), ((6, 4, 4, 2), "channels"), ((4, 4, 3), "shape")],
)
def test_cubemap_rejects_bad_face_arrays(shape, what):
    with pytest.raises(diffenv.InputError, match=what) as e:
        CubeMap(np.zeros(shape))
    assert "CubeMap.faces" in str(e.value)


def test_cubemap_rejects_empty_faces():
    # Regression: a 0x0 face (e.g. "size": 0 in a scene file) used to be accepted.
    with pytest.raises(diffenv.InputError, match="CubeMap.faces"):
        CubeMap(np.zeros((6, 0, 0, 3)))


# -- bad input (issue 14) --------------------------------------------------------------------------


def test_from_folder_mixing_name_sets_is_fine_but_a_face_twice_is_not(tmp_path):
    u8 = _faces_u8(seed=4)
    names = list(FACE_NAMES[:3]) + list(LECTURE_NAMES[3:])  # posx negx posy bottom front back
    _write_faces(tmp_path, u8, names)
    np.testing.assert_array_equal(np.asarray(CubeMap.from_folder(tmp_path).faces), u8 / 255.0)
    iio.imwrite(tmp_path / "top.png", u8[2])
    with pytest.raises(diffenv.InputError, match=r"2 files for face posy: posy\.png and top\.png"):
        CubeMap.from_folder(tmp_path)


def test_from_folder_names_the_missing_face_in_the_name_set_used(tmp_path):
    _write_faces(tmp_path, _faces_u8()[:5], LECTURE_NAMES[:5])
    with pytest.raises(diffenv.InputError, match=r"missing face file\(s\) for \['back'\]"):
        CubeMap.from_folder(tmp_path)


def test_from_folder_on_a_file(tmp_path):
    (tmp_path / "x.png").write_bytes(b"")
    with pytest.raises(diffenv.InputError, match="x.png: not a folder"):
        CubeMap.from_folder(tmp_path / "x.png")


def test_nan_texels_are_an_error_naming_the_file(tmp_path):
    _write_faces(tmp_path, _faces_u8()[:5], FACE_NAMES[:5])
    face = np.full((8, 8, 3), 0.5)
    face[2, 3, 1] = np.nan
    face[0, 0, 0] = np.inf
    np.save(tmp_path / "negz.npy", face)
    with pytest.raises(diffenv.InputError) as e:
        CubeMap.from_folder(tmp_path)
    assert str(e.value) == f"{tmp_path / 'negz.npy'}: texel values must be finite, found NaN and Inf in 2 value(s)"
    with pytest.raises(diffenv.InputError, match="CubeMap.faces: texel values must be finite, found NaN"):
        CubeMap.from_faces(np.full((6, 2, 2, 3), np.nan))


@pytest.mark.parametrize("shape", [(10, 12, 3), (16, 16, 3), (8, 17, 3), (9, 15, 3)])
def test_from_equirect_rejects_an_image_that_is_not_2_to_1(shape):
    with pytest.raises(diffenv.InputError) as e:
        CubeMap.from_equirect(np.zeros(shape), 4)
    assert "2:1 lat-long image" in str(e.value) and f"got {shape[1]}x{shape[0]}" in str(e.value)


@pytest.mark.parametrize("shape", [(8, 16, 3), (9, 16, 3)])
def test_from_equirect_accepts_both_2_to_1_forms(shape):
    assert CubeMap.from_equirect(np.full(shape, 0.25), 2).size == 2


@pytest.mark.parametrize("size,what", [(0, "positive"), (-4, "positive"), (8.5, "integer"), (True, "integer"), (10**9, "at most 8192")])
def test_from_equirect_size_is_checked(size, what):
    with pytest.raises(diffenv.InputError, match=f"size: .*{what}"):
        CubeMap.from_equirect(np.zeros((8, 16, 3)), size)


@pytest.mark.parametrize("size,what", [(10**9, "at most 8192"), (0, "positive"), (8.0, "integer"), (None, "integer")])
@pytest.mark.parametrize("kind", ["studio", "checker", "ramp"])
def test_procedural_size_is_capped(kind, size, what):
    with pytest.raises(diffenv.InputError, match=f"^size: .*{what}"):
        diffenv.procedural_envmap(size, kind)


def test_procedural_unknown_kind_is_an_input_error():
    with pytest.raises(diffenv.InputError, match="^kind: expected one of"):
        diffenv.procedural_envmap(8, "beach")


def test_memory_estimate_before_allocating(monkeypatch):
    from diffenv import limits

    monkeypatch.setattr(limits, "physical_memory", lambda: 2 * 10**9)  # a 2 GB machine: 1 GB allowed
    with pytest.raises(diffenv.InputError) as e:
        diffenv.procedural_envmap(1024, "studio")  # 6 * 1024^2 * 256 B = 1.6 GB
    assert str(e.value) == (
        "size: a 'studio' environment of 1024x1024 faces would need about 1.6 GB of memory, "
        "more than the 1.0 GB allowed (50% of this machine's 2.0 GB)"
    )
    with pytest.raises(diffenv.InputError, match=r"^size: a cube map of 2048x2048 faces would need about 3.2 GB of memory"):
        CubeMap.from_equirect(np.zeros((4, 8, 3)), 2048)  # checked before anything is allocated
    assert CubeMap.from_equirect(np.zeros((4, 8, 3)), 64).size == 64
    # No physical memory figure: a fixed cap.
    monkeypatch.setattr(limits, "physical_memory", lambda: None)
    assert limits.memory_budget() == limits.FALLBACK_MEMORY
    limits.check_allocation(limits.FALLBACK_MEMORY, "exactly the cap")
    with pytest.raises(diffenv.InputError, match="more than the 8.6 GB allowed \\(the fixed cap\\)"):
        limits.check_allocation(limits.FALLBACK_MEMORY + 1, "one byte more")


@pytest.mark.parametrize(
    "args,what",
    [
        ((1,), "height: must be an integer in [2, 16384], got 1"),
        ((8, 0), "width: must be a positive"),
        ((8.0,), "height: expected an integer"),
    ],
)
def test_to_equirect_sizes_are_checked(args, what):
    # Regression: height 1 divided by height - 1 = 0 (NaN rows).
    with pytest.raises(diffenv.InputError) as e:
        diffenv.procedural_envmap(4).to_equirect(*args)
    assert str(e.value).startswith(what), str(e.value)
