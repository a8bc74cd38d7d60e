"""Cube-map lookups: filters, texel centres, edges (clamp / seamless), mip chain, zero directions."""

import _reference as ref
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffenv
from diffenv import CubeMap, cube_face_st
from diffenv.faces import face_st_to_direction
from diffenv.sampling import lookup, mip_chain, pad_faces, prepare

# One compile per input shape is much cheaper than op-by-op dispatch of the eager path. (Pass
# lod as an array: filter_jit treats Python floats as static, one compile per value.)
sample = eqx.filter_jit(diffenv.sample)
footprint_lod = eqx.filter_jit(diffenv.sampling.footprint_lod)

S = 8
# Bilinear weights are exact binary fractions at texel centres and half-way points, and the
# face table is exact for face-plane directions, so float64 results match to a few ulps.
TOL = 1e-12


@pytest.fixture(scope="module")
def rand_cm():
    return CubeMap.from_faces(np.random.default_rng(21).uniform(size=(6, S, S, 3)))


@pytest.fixture(scope="module")
def smooth_cm():
    return CubeMap.from_faces(ref.smooth_colour(ref.texel_directions(16)))


def _dirs(face, s, t):
    return jnp.asarray(face_st_to_direction(np.asarray(face), np.asarray(s, float), np.asarray(t, float)))


def _texel_centres(size):
    f, r, c = np.meshgrid(np.arange(6), np.arange(size), np.arange(size), indexing="ij")
    return _dirs(f, (c + 0.5) / size, (r + 0.5) / size)


@pytest.mark.parametrize("filter", ["nearest", "bilinear"])
@pytest.mark.parametrize("edges", ["clamp", "seamless"])
def test_value_at_texel_centre_equals_the_texel(rand_cm, filter, edges):
    got = np.asarray(sample(rand_cm, _texel_centres(S), filter, edges))
    np.testing.assert_allclose(got, np.asarray(rand_cm.faces), atol=TOL)


def test_face_row_0_is_t_0_and_column_0_is_s_0(rand_cm):
    # No flips: the texel at row r, column c is hit by (s, t) inside [c/S, (c+1)/S) x [r/S, (r+1)/S).
    d = _dirs(4, 0.2 / S, (S - 0.7) / S)  # s in column 0, t in the last row
    np.testing.assert_allclose(np.asarray(sample(rand_cm, d, "nearest")), np.asarray(rand_cm.faces)[4, S - 1, 0], atol=0)


@pytest.mark.parametrize("edges", ["clamp", "seamless"])
def test_bilinear_halfway_between_texel_centres_is_their_mean(rand_cm, edges):
    f = np.asarray(rand_cm.faces)
    r, c = np.meshgrid(np.arange(S - 1), np.arange(S - 1), indexing="ij")
    for face in range(6):
        horiz = _dirs(face, (c + 1.0) / S, (r + 0.5) / S)  # between (r, c) and (r, c+1)
        vert = _dirs(face, (c + 0.5) / S, (r + 1.0) / S)  # between (r, c) and (r+1, c)
        centre = _dirs(face, (c + 1.0) / S, (r + 1.0) / S)  # between four texels
        np.testing.assert_allclose(np.asarray(sample(rand_cm, horiz, "bilinear", edges)), (f[face, r, c] + f[face, r, c + 1]) / 2, atol=TOL)
        np.testing.assert_allclose(np.asarray(sample(rand_cm, vert, "bilinear", edges)), (f[face, r, c] + f[face, r + 1, c]) / 2, atol=TOL)
        quad = (f[face, r, c] + f[face, r, c + 1] + f[face, r + 1, c] + f[face, r + 1, c + 1]) / 4
        np.testing.assert_allclose(np.asarray(sample(rand_cm, centre, "bilinear", edges)), quad, atol=TOL)


def test_bilinear_weights_follow_floor_of_u(rand_cm):
    # u = s*S - 0.5 = 2.25 -> 3/4 of texel 2 and 1/4 of texel 3 (same row).
    f = np.asarray(rand_cm.faces)
    d = _dirs(0, 2.75 / S, 3.5 / S)
    np.testing.assert_allclose(np.asarray(sample(rand_cm, d)), 0.75 * f[0, 3, 2] + 0.25 * f[0, 3, 3], atol=TOL)


def test_clamp_edges_repeat_the_edge_texel_inside_each_face(rand_cm):
    f = np.asarray(rand_cm.faces)
    rows = np.arange(S)
    for face in range(6):
        for s in (1e-9, 0.25 / S, 0.5 / S):  # between the edge and the first texel centre
            got = np.asarray(sample(rand_cm, _dirs(face, np.full(S, s), (rows + 0.5) / S), "bilinear", "clamp"))
            np.testing.assert_allclose(got, f[face, :, 0], atol=TOL)
            got = np.asarray(sample(rand_cm, _dirs(face, np.full(S, 1 - s), (rows + 0.5) / S), "bilinear", "clamp"))
            np.testing.assert_allclose(got, f[face, :, -1], atol=TOL)
        corner = np.asarray(sample(rand_cm, _dirs(face, 1e-9, 1 - 1e-9), "bilinear", "clamp"))
        np.testing.assert_allclose(corner, f[face, -1, 0], atol=TOL)


@pytest.mark.parametrize("filter", ["nearest", "bilinear"])
@pytest.mark.parametrize("edges", ["clamp", "seamless"])
def test_lookups_match_numpy_reference_on_random_directions(rand_cm, filter, edges):
    d = np.random.default_rng(22).normal(size=(400, 3))
    # Include directions right at face edges and cube corners, where seamless padding matters.
    corner = np.array([[1, 1, 1], [-1, 1, -1], [1, -1, 1], [-1, -1, -1]]) * (1 - np.array([[1e-3, 2e-3, 0]]))
    d = np.concatenate([d, corner, d[:50] * [1, 1, 0] + [0, 0, 1] * np.abs(d[:50]).max(axis=1, keepdims=True)])
    got = np.asarray(sample(rand_cm, d, filter, edges))
    np.testing.assert_allclose(got, ref.sample(rand_cm.faces, d, filter, edges), atol=TOL)


def test_lookup_of_one_channel_matches_full_lookup(rand_cm):
    d = jnp.asarray(np.random.default_rng(23).normal(size=(50, 3)))
    tex = eqx.filter_jit(prepare)(rand_cm, "bilinear", "seamless")
    jlookup = eqx.filter_jit(lookup)
    full = np.asarray(jlookup(tex, d))
    for c in range(3):
        # Same weights and texels; XLA may fuse the two gathers differently (1 ulp).
        np.testing.assert_allclose(np.asarray(jlookup(tex, d, channel=c)), full[:, c : c + 1], atol=1e-15)


def test_lookup_batch_shape_is_preserved(rand_cm):
    d = jnp.asarray(np.random.default_rng(24).normal(size=(2, 3, 4, 3)))
    assert sample(rand_cm, d).shape == (2, 3, 4, 3)


# -- mip chain and trilinear ---------------------------------------------------------------------


def test_mip_chain_averages_2x2_blocks(rand_cm):
    levels = mip_chain(rand_cm.faces)
    assert [lv.shape[1] for lv in levels] == [8, 4, 2, 1]
    for fine, coarse in zip(levels[:-1], levels[1:], strict=True):
        fine, coarse = np.asarray(fine), np.asarray(coarse)
        want = (fine[:, 0::2, 0::2] + fine[:, 1::2, 0::2] + fine[:, 0::2, 1::2] + fine[:, 1::2, 1::2]) / 4
        np.testing.assert_allclose(coarse, want, atol=TOL)
    np.testing.assert_allclose(np.asarray(levels[-1])[:, 0, 0], np.asarray(rand_cm.faces).mean(axis=(1, 2)), atol=TOL)


def test_mip_chain_stops_at_the_first_odd_size():
    levels = mip_chain(jnp.zeros((6, 12, 12, 3)))
    assert [lv.shape[1] for lv in levels] == [12, 6, 3]


@pytest.mark.parametrize("edges", ["clamp", "seamless"])
def test_trilinear_at_lod_0_equals_bilinear(rand_cm, edges):
    d = jnp.asarray(np.random.default_rng(25).normal(size=(300, 3)))
    np.testing.assert_allclose(
        np.asarray(sample(rand_cm, d, "trilinear", edges, lod=jnp.asarray(0.0))),
        np.asarray(sample(rand_cm, d, "bilinear", edges)),
        atol=TOL,
    )


def test_trilinear_at_last_level_equals_the_face_mean(rand_cm):
    d = np.random.default_rng(26).normal(size=(300, 3))
    faces = np.asarray(cube_face_st(d)[0])
    means = np.asarray(rand_cm.faces).mean(axis=(1, 2))
    for lod in (3.0, 10.0):  # the last level of an 8^2 chain is 3; larger values clamp to it
        got = np.asarray(sample(rand_cm, d, "trilinear", "clamp", lod=jnp.asarray(lod)))
        np.testing.assert_allclose(got, means[faces], atol=TOL)


def test_trilinear_fractional_lod_blends_neighbouring_levels(rand_cm):
    d = jnp.asarray(np.random.default_rng(27).normal(size=(100, 3)))
    lv = mip_chain(rand_cm.faces)
    a = np.asarray(sample(CubeMap(lv[1]), d, "bilinear", "seamless"))
    b = np.asarray(sample(CubeMap(lv[2]), d, "bilinear", "seamless"))
    got = np.asarray(sample(rand_cm, d, "trilinear", "seamless", lod=jnp.asarray(1.25)))
    np.testing.assert_allclose(got, 0.75 * a + 0.25 * b, atol=TOL)
    # Per-lookup lod arrays are honoured too.
    lods = np.where(np.arange(100) % 2, 1.0, 2.0)
    got = np.asarray(sample(rand_cm, d, "trilinear", "seamless", lod=jnp.asarray(lods)))
    np.testing.assert_allclose(got, np.where((lods == 1.0)[:, None], a, b), atol=TOL)


def test_footprint_lod_is_log2_of_texels_per_pixel():
    # A 6x6 grid of lookups on the +Z face, 4 texels apart in s and t: lod = log2(4) = 2.
    size = 64
    i, j = np.meshgrid(np.arange(6), np.arange(6), indexing="ij")
    d = _dirs(4, (10 + 4 * j + 0.5) / size, (10 + 4 * i + 0.5) / size)
    np.testing.assert_allclose(np.asarray(footprint_lod(d, size)), 2.0, atol=1e-9)
    # Denser than one texel per pixel: lod 0 (magnification).
    d = _dirs(4, (10 + 0.25 * j) / size, (10 + 0.25 * i) / size)
    np.testing.assert_allclose(np.asarray(footprint_lod(d, size)), 0.0, atol=0)


# -- degenerate input -----------------------------------------------------------------------------


@pytest.mark.parametrize("filter", ["nearest", "bilinear", "trilinear"])
@pytest.mark.parametrize("edges", ["clamp", "seamless"])
def test_zero_direction_samples_to_zero(rand_cm, filter, edges):
    d = jnp.array([[0.0, 0.0, 0.0], [-0.0, -0.0, -0.0], [1.0, 0.0, 0.0]])
    out = np.asarray(sample(rand_cm, d, filter, edges, lod=jnp.asarray(0.0) if filter == "trilinear" else None))
    np.testing.assert_array_equal(out[:2], 0.0)
    assert np.all(out[2] > 0) and np.all(np.isfinite(out))


def test_sample_rejects_unknown_filter_or_edges(rand_cm):
    with pytest.raises(ValueError, match="filter"):
        diffenv.sample(rand_cm, jnp.ones(3), filter="cubic")
    with pytest.raises(ValueError, match="edges"):
        diffenv.sample(rand_cm, jnp.ones(3), edges="wrap")


# -- seamless edges ---------------------------------------------------------------------------------


def _edge_pairs(size, delta):
    """For every face and each of its four sides, directions ``delta`` texels inside and outside.

    The outside point lies in the face's plane past the edge, i.e. on the neighbouring face.
    Returns (inside, outside, neighbour-face pairs).
    """
    k = (np.arange(size) + 0.5) / size
    e = delta / size
    ins, outs = [], []
    for f in range(6):
        for s_in, t_in, s_out, t_out in [
            (1 - e, k, 1 + e, k),
            (e, k, -e, k),
            (k, 1 - e, k, 1 + e),
            (k, e, k, -e),
        ]:
            ins.append(face_st_to_direction(np.full(size, f), np.broadcast_to(s_in, (size,)), np.broadcast_to(t_in, (size,))))
            outs.append(face_st_to_direction(np.full(size, f), np.broadcast_to(s_out, (size,)), np.broadcast_to(t_out, (size,))))
    return np.stack(ins), np.stack(outs)


def test_edge_pairs_cover_all_12_cube_edges():
    ins, outs = _edge_pairs(4, 0.5)
    fi = np.asarray(cube_face_st(ins)[0])
    fo = np.asarray(cube_face_st(outs)[0])
    assert np.all(fi != fo)
    assert len({tuple(sorted(p)) for p in zip(fi.ravel().tolist(), fo.ravel().tolist(), strict=True)}) == 12


def test_seamless_bilinear_is_continuous_across_all_12_edges(smooth_cm):
    size = smooth_cm.size
    diffs = []
    for delta in (0.5, 0.1, 1e-2, 1e-4):
        ins, outs = _edge_pairs(size, delta)
        a = np.asarray(sample(smooth_cm, ins, "bilinear", "seamless"))
        b = np.asarray(sample(smooth_cm, outs, "bilinear", "seamless"))
        diffs.append(np.abs(a - b).reshape(24, -1).max(axis=1))  # worst texel per (face, side)
    diffs = np.array(diffs)
    # The difference shrinks with the distance to the edge on every side of every face: the
    # interpolant is continuous (and piecewise linear, so the gap is proportional to delta).
    assert np.all(diffs[-1] < 1e-5)
    assert np.all(diffs[1:] <= diffs[:-1] + 1e-12)


def test_clamp_edges_are_not_continuous_across_edges(smooth_cm):
    # Control for the test above: clamp-to-edge keeps a gap of about one texel's change.
    ins, outs = _edge_pairs(smooth_cm.size, 1e-4)
    a = np.asarray(sample(smooth_cm, ins, "bilinear", "clamp"))
    b = np.asarray(sample(smooth_cm, outs, "bilinear", "clamp"))
    assert np.abs(a - b).max() > 1e-2


def _corner_texels(faces, f, corner_r, corner_c):
    """The three texels that meet at the cube corner of face f's texel (corner_r, corner_c)."""
    size = faces.shape[1]
    s = 0.0 if corner_c == 0 else 1.0
    t = 0.0 if corner_r == 0 else 1.0
    c = np.array(ref.face_point(f, s, t))  # a cube corner: all three components are +-1
    out = []
    for axis in range(3):
        p = c * 0.999  # step off the corner into the face of this axis
        p[axis] = c[axis]
        g, ss, tt = ref.face_st(p)
        out.append(faces[g, min(int(tt * size), size - 1), min(int(ss * size), size - 1)])
    return out


def test_seamless_corner_padding_is_average_of_the_three_texels(rand_cm):
    faces = np.asarray(rand_cm.faces)
    padded = np.asarray(pad_faces(rand_cm.faces, "seamless"))
    P = S + 2
    for f in range(6):
        for pr, pc, rr, cc in [(0, 0, 0, 0), (0, P - 1, 0, S - 1), (P - 1, 0, S - 1, 0), (P - 1, P - 1, S - 1, S - 1)]:
            three = _corner_texels(faces, f, rr, cc)
            np.testing.assert_allclose(padded[f, pr, pc], np.mean(three, axis=0), atol=TOL)
            # The face's own corner texel is one of the three.
            assert any(np.array_equal(x, faces[f, rr, cc]) for x in three)


def test_clamp_padding_repeats_each_faces_edge_texels(rand_cm):
    """Clamp-to-edge inside each face: numpy's edge padding of every face, exactly, and its
    derivative sends each border texel's cotangent to the edge texel it repeats."""
    faces = np.asarray(rand_cm.faces)
    want = np.pad(faces, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    np.testing.assert_array_equal(np.asarray(pad_faces(rand_cm.faces, "clamp")), want)
    ct = np.random.default_rng(3).normal(size=want.shape)
    (pulled,) = jax.vjp(lambda f: pad_faces(f, "clamp"), rand_cm.faces)[1](jnp.asarray(ct))
    # The adjoint of edge padding: a corner texel collects its row's, its column's and the corner's.
    acc = ct[:, 1:-1, 1:-1].copy()
    acc[:, 0, :] += ct[:, 0, 1:-1]
    acc[:, -1, :] += ct[:, -1, 1:-1]
    acc[:, :, 0] += ct[:, 1:-1, 0]
    acc[:, :, -1] += ct[:, 1:-1, -1]
    for r, c, pr, pc in [(0, 0, 0, 0), (0, -1, 0, -1), (-1, 0, -1, 0), (-1, -1, -1, -1)]:
        acc[:, r, c] += ct[:, pr, pc]
    np.testing.assert_allclose(np.asarray(pulled), acc, rtol=0, atol=1e-12)


def test_seamless_padding_edges_hold_the_neighbouring_faces_texels(rand_cm):
    # +Z's right border column is +X's left column (same rows: both have tc = -ry).
    padded = np.asarray(pad_faces(rand_cm.faces, "seamless"))
    faces = np.asarray(rand_cm.faces)
    np.testing.assert_array_equal(padded[4, 1:-1, -1], faces[0, :, 0])
    # +Z's top border row is +Y's bottom row (both have sc = +rx).
    np.testing.assert_array_equal(padded[4, 0, 1:-1], faces[2, -1, :])
    # +Y's top border row is -Z's top row reversed (+Y: sc = rx, -Z: sc = -rx).
    np.testing.assert_array_equal(padded[2, 0, 1:-1], faces[5, 0, ::-1])


def _edge_mean_abs_diff(cm, delta=0.5):
    ins, outs = _edge_pairs(cm.size, delta)
    a = np.asarray(sample(cm, ins, "bilinear", "seamless"))
    b = np.asarray(sample(cm, outs, "bilinear", "seamless"))
    return float(np.abs(a - b).mean())


def test_real_skybox_is_seamless_under_the_face_table(skybox_dir):
    # Runs on the shipped 32 px synthetic skybox (one continuous function of direction) and on the real
    # 256 px Yokohama faces when the shared data is there. Both load unflipped under the face table.
    cm = CubeMap.from_folder(skybox_dir)
    assert cm.size >= 32
    faces = np.asarray(cm.faces)
    # The step across each edge: samples half a texel either side, i.e. the two edge texels' centres.
    across = _edge_mean_abs_diff(cm)
    # Like for like inside the faces: the step from each edge texel to its inward neighbour, on the
    # same 24 sides (the 12 edges seen from both faces). For a continuous image the two pairs of texels
    # are about as far apart in angle (the across pair slightly less: (1 + (1 - 2/size)^2) / 2, i.e.
    # 0.94 at 32 px, 0.99 at 256 px), so the ratio is about 1; measured 0.93 (shipped) and 0.86 (real).
    # A wrongly oriented face puts unrelated texels side by side: flipping any one shipped face upside
    # down gives 2.5 (-Y) to 13 (+-X, +-Z), the real faces 2.3-2.6, except the nearly uniform night
    # ground of the real -Y face (1.07). The bound is the continuous image's own ratio, 1: both data
    # sets are deterministic and pass with room (0.93, 0.86), and every single-face flip fails it.
    inner = np.mean(
        [
            np.abs(faces[:, :, -1] - faces[:, :, -2]).mean(),  # s = 1 side (last column)
            np.abs(faces[:, :, 0] - faces[:, :, 1]).mean(),  # s = 0 side
            np.abs(faces[:, -1] - faces[:, -2]).mean(),  # t = 1 side (last row)
            np.abs(faces[:, 0] - faces[:, 1]).mean(),  # t = 0 side
        ]
    )
    assert across < inner, (across, inner)
    # Control: with +Z and -Z swapped the seams are clearly wrong (measured 7.3x worse on the shipped
    # faces, 4.4x on the real ones).
    swapped = CubeMap(cm.faces[jnp.array([0, 1, 2, 3, 5, 4])])
    assert _edge_mean_abs_diff(swapped) > 3 * across
