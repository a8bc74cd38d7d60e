"""Gradient checks for diffenv.sample: texels, directions and lod; seams, corners, zero directions.

``sample`` is linear in the texels (so its texel derivative is checked at any direction) and
piecewise bilinear in the face coordinates: kinks at every texel centre and at every face seam.
Direction derivatives are checked at random directions a margin away from those kinks; the
kinks themselves get one-sided checks and finiteness checks.

Compilation dominates the cost, so every check of one (filter, edges) mode uses the same
function ``sampler(filter, edges)`` with the same input shapes (``NDIR`` directions): the
FD checks share one compiled JVP/VJP/FD computation per mode.
"""

import functools

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    EDGES,
    FD64,
    FILTERS,
    SMOOTH_FILTERS,
    all_derivatives_finite,
    assert_close,
    assert_zero,
    check_f32_against_f64,
    check_grads,
    check_one_sided,
    random_cubemap,
    random_units,
    unit,
)

import diffenv as de

S = 8  # face size: mip chain 8, 4, 2, 1
FACES = np.asarray(random_cubemap(S, seed=0).faces)
NDIR = 40
MODES = [(f, e) for f in FILTERS for e in EDGES]
SMOOTH_MODES = [(f, e) for f in SMOOTH_FILTERS for e in EDGES]


@functools.lru_cache(maxsize=None)
def sampler(filter, edges):
    """``sample(CubeMap(faces), dirs, filter, edges, lod)``, one function object per mode."""

    def f(faces, dirs, lod):
        return de.sample(de.CubeMap(faces), dirs, filter, edges, lod=lod)

    return f


def smooth_directions(rng, n, filter, lod, margin=0.03):
    """Random non-unit directions at least ``margin`` texels from texel centres and seams.

    For trilinear filtering every mip level that ``lod`` (scalar or per direction) blends is
    kept clear of its texel centres.
    """
    m = 60 * n
    d = random_units(rng, m) * rng.uniform(0.5, 2.0, (m, 1))
    a = np.sort(np.abs(d), axis=-1)
    keep = a[:, 1] < (1 - margin) * a[:, 2]  # not near a seam (two components of equal magnitude)
    _, s, t = (np.asarray(x) for x in de.cube_face_st(jnp.asarray(d)))
    lods = np.broadcast_to(np.asarray(lod, float), (n,))
    levels = sorted({0} if filter != "trilinear" else {int(np.floor(x)) for x in lods} | {min(int(np.floor(x)) + 1, 3) for x in lods})
    for level in levels:
        size = S >> level
        for c in (s, t):
            u = c * size - 0.5
            keep &= np.abs(u - np.round(u)) > margin
    idx = np.flatnonzero(keep)[:n]
    assert idx.size == n, f"only {idx.size} directions clear of the kinks"
    return d[idx]


# -- texels, directions, lod: central FDs in float64 -------------------------------------------
@pytest.mark.parametrize("filter,edges", MODES)
def test_sample_grad_wrt_texels_matches_fd(filter, edges):
    """Linear in the texels: FD is exact up to rounding at any direction, seams and corners included."""
    rng = np.random.default_rng(0)
    dirs = np.concatenate([random_units(rng, NDIR - 4), [[1.0, 1.0, 1.0], [-1.0, 1.0, 0.3], [0.0, 0.0, 0.0], [1e-7, 1.0, 1.0 - 1e-7]]])
    lod = rng.uniform(0.0, 3.0, NDIR)  # used by trilinear only
    f = sampler(filter, edges)
    check_grads(f, (FACES, dirs, lod), **FD64, name=f"sample[{filter}, {edges}] wrt texels", argnums=(0,))
    # Linear with weights summing to 1 (0 for the zero direction): with all texels 1 the value is 1.
    ones = f(np.ones_like(FACES), dirs, lod)
    expect = np.where(np.all(dirs == 0, axis=-1), 0.0, 1.0)[:, None] * np.ones(3)
    assert_close(ones, expect, rtol=0, atol=1e-12, what=f"sample[{filter}, {edges}] texel weights sum to 1")


@pytest.mark.parametrize(
    "filter,edges", [pytest.param(f, e, marks=pytest.mark.slow) if (f, e) == ("trilinear", "clamp") else (f, e) for f, e in SMOOTH_MODES]
)
def test_sample_grad_wrt_directions_matches_fd(filter, edges):
    rng = np.random.default_rng(1)
    lod = rng.uniform(0.1, 2.9, NDIR)
    dirs = smooth_directions(rng, NDIR, filter, lod)
    f = sampler(filter, edges)
    check_grads(f, (FACES, dirs, lod), **FD64, name=f"sample[{filter}, {edges}] wrt directions", argnums=(1,))
    check_grads(f, (FACES, dirs, lod), **FD64, name=f"sample[{filter}, {edges}] wrt texels, directions and lod", seed=1)


@pytest.mark.parametrize("edges", EDGES)
def test_sample_grad_wrt_lod_matches_fd(edges):
    """Trilinear with an explicit lod: linear in lod between integer levels (kinks at integers)."""
    rng = np.random.default_rng(2)
    dirs = random_units(rng, NDIR)
    lod = rng.uniform(0.05, 0.95, NDIR) + rng.integers(0, 3, NDIR)
    f = sampler("trilinear", edges)
    check_grads(f, (FACES, dirs, lod), **FD64, name=f"sample[trilinear, {edges}] wrt lod", argnums=(2,))
    # lod below 0 or above the last level is clamped: d/dlod = 0 there.
    clamped = np.where(np.arange(NDIR) % 2 == 0, -1.0, 5.0)
    check_grads(f, (FACES, dirs, clamped), **FD64, name=f"sample[trilinear, {edges}] wrt a clamped lod", argnums=(2,))
    r = all_derivatives_finite(f, (FACES, dirs, clamped), name="clamped lod", jac_argnums=(1, 2))
    assert_zero(r.jac[1], f"sample[trilinear, {edges}] d/dlod outside the mip chain")


@pytest.mark.parametrize("edges", EDGES)
def test_sample_nearest_has_zero_direction_gradient(edges):
    rng = np.random.default_rng(4)
    dirs = random_units(rng, NDIR)
    r = all_derivatives_finite(sampler("nearest", edges), (FACES, dirs, np.zeros(NDIR)), name=f"nearest[{edges}]", jac_argnums=(1, 2))
    assert_zero(r.jac, f"nearest[{edges}] derivative in the directions and lod")


# -- seams -------------------------------------------------------------------------------------
SEAMS = {
    # point on the edge, tangent crossing it from the face that wins the tie to the other one
    "+X|+Z": (np.array([1.0, 0.37, 1.0]), np.array([-1.0, 0.0, 1.0]), 0),
    "+X|+Y": (np.array([1.0, 1.0, -0.21]), np.array([-1.0, 1.0, 0.0]), 0),
    "+Y|-Z": (np.array([0.43, 1.0, -1.0]), np.array([0.0, -1.0, -1.0]), 2),
    "-X|-Y": (np.array([-1.0, -1.0, 0.58]), np.array([1.0, -1.0, 0.0]), 1),
}


@pytest.mark.parametrize("filter,edges", SMOOTH_MODES)
def test_sample_seam_each_side(filter, edges):
    """Across cube edges: each side's derivative matches its one-sided FDs (no hidden jump)."""
    f = sampler(filter, edges)
    lod = np.full(NDIR, 0.4)
    rng = np.random.default_rng(3)
    for side in (-1.0, 1.0):
        # 3e-3 of a face (~0.01 texel) from the seam; the FD step 1e-8 stays on this side.
        pts = np.stack([p + side * 3e-3 * v for p, v, _ in SEAMS.values()])
        tang = np.stack([v for _, v, _ in SEAMS.values()])
        # Pad the batch to NDIR with smooth directions (shared compilation with the other checks).
        pad = smooth_directions(rng, NDIR - len(pts), filter, 0.4)
        dirs = np.concatenate([pts, pad])
        t = np.concatenate([tang, np.zeros_like(pad)])
        check_one_sided(
            f,
            (FACES, dirs, lod),
            (np.zeros_like(FACES), t, np.zeros(NDIR)),
            eps=1e-8,
            rtol=1e-5,
            atol=1e-6,
            name=f"sample[{filter}, {edges}] seams, side {side:+}",
        )


# -- extremes: corners, edges, zero and tiny directions, in float32 and float64 ----------------
CORNERS = [np.array([sx, sy, sz]) for sx in (1.0, -1.0) for sy in (1.0, -1.0) for sz in (1.0, -1.0)]
TINY = {jnp.float32: (1e-20, 1e-30), jnp.float64: (1e-160, 1e-200)}


def extreme_directions(dtype):
    """NDIR directions: zero, corners (exactly and 1e-7 off), seams (exactly, 1e-7 off and 1e-9
    either side), other edges (exactly and 1e-7 off), tiny directions and their unit versions."""
    rng = np.random.default_rng(11)
    rows, tags = [], []

    def add(d, tag):
        rows.append(np.asarray(d, np.float64))
        tags.append(tag)

    add([0.0, 0.0, 0.0], "zero")
    add([-0.0, 0.0, -0.0], "zero")
    for c in CORNERS:
        add(c, "corner")
    for c in CORNERS[:4]:
        add(c + 1e-7 * rng.choice([-1.0, 1.0], 3), "near corner")
    for name, (p, v, _) in SEAMS.items():
        add(p, f"seam {name}")
        add(p - 1e-9 * v, f"seam {name} first side")
        add(p + 1e-9 * v, f"seam {name} second side")
        add(p + 1e-7 * v, "near seam")
    for e in ([1.0, 1.0, 0.0], [0.0, -1.0, 1.0], [-1.0, 0.0, -1.0], [1.0, -1.0, 0.25]):
        add(e, "edge")
    for e in ([1.0, 1.0, 0.0], [0.0, -1.0, 1.0]):
        add(np.asarray(e) + 1e-7 * rng.choice([-1.0, 1.0], 3), "near edge")
    u = unit(smooth_directions(rng, 2, "trilinear", [0.5, 0.5]))
    for mag, d in zip(TINY[dtype], u, strict=True):
        add(d * mag, f"tiny {mag}")
    for d in u:
        add(d, "unit of tiny")
    assert len(rows) == NDIR
    return np.stack(rows), tags


# float64 in every mode; float32 in two modes by default (each is one more compilation), the
# other four under the slow marker.
F32_DEFAULT = {("bilinear", "seamless"), ("trilinear", "clamp")}
EXTREME_CASES = [pytest.param(f, e, jnp.float64, id=f"{f}-{e}-float64") for f, e in MODES] + [
    pytest.param(f, e, jnp.float32, id=f"{f}-{e}-float32", marks=() if (f, e) in F32_DEFAULT else pytest.mark.slow) for f, e in MODES
]


@pytest.mark.parametrize("filter,edges,dtype", EXTREME_CASES)
def test_sample_extreme_directions_are_finite(filter, edges, dtype):
    """On and within 1e-7 of corners and edges, zero and tiny directions: values, JVP, VJP and
    jacfwd (directions, lod) are finite; the zero direction gives 0 with zero derivatives; seam
    ties go to the documented face; seamless filtering is continuous at seams and corners."""
    dirs, tags = extreme_directions(dtype)
    tags = np.asarray(tags)
    f = sampler(filter, edges)
    lod = jnp.full(len(dirs), 0.5, dtype)
    args = (jnp.asarray(FACES, dtype), jnp.asarray(dirs, dtype), lod)
    r = all_derivatives_finite(f, args, name=f"sample[{filter}, {edges}, {dtype.__name__}] at extreme directions", jac_argnums=(1, 2))
    val = np.asarray(r.value, np.float64)
    assert r.value.dtype == dtype
    zero = tags == "zero"
    assert_zero(val[zero], "sample of the zero direction")
    assert_zero(np.asarray(r.jvp)[zero], "JVP at the zero direction")
    assert_zero(np.asarray(r.vjp[1])[zero], "VJP wrt the zero direction")
    jac_d = np.asarray(r.jac[0], np.float64).reshape(len(dirs), 3, len(dirs), 3)
    assert_zero(jac_d[zero][:, :, zero], "jacfwd wrt the zero direction")
    # Regression (tiny directions gave NaN derivatives): the derivative scales like 1/|d|.
    tiny = np.flatnonzero(np.char.startswith(tags, "tiny"))
    units = np.flatnonzero(tags == "unit of tiny")
    for i, j, mag in zip(tiny, units, TINY[dtype], strict=True):
        assert_close(val[i], val[j], rtol=0, atol=1e-5, what=f"sample at |d| = {mag:g} equals the unit direction's")
        if filter != "nearest":
            assert_close(jac_d[i, :, i] * mag, jac_d[j, :, j], rtol=1e-3, atol=1e-3, what=f"jacfwd at |d| = {mag:g} times |d|")
    # Seam ties: the X face before Y before Z; the value is the limit from the winning face.
    for name, (p, _, first) in SEAMS.items():
        face = int(de.cube_face_st(jnp.asarray(p))[0])
        assert face == first, f"tie on the {name} seam should pick face {first} (X before Y before Z), got {face}"
        at, near_first, near_second = (val[tags == t][0] for t in (f"seam {name}", f"seam {name} first side", f"seam {name} second side"))
        tol = 1e-5 if dtype == jnp.float32 else 1e-7
        assert_close(at, near_first, rtol=0, atol=tol, what=f"{name}: value at the tie is the limit from face {first}")
        if edges == "seamless" and filter != "nearest":
            assert_close(near_second, at, rtol=0, atol=tol, what=f"{name}: seamless filtering is continuous across the seam")
    if edges == "seamless" and filter != "nearest":
        corner = val[tags == "corner"]
        near = val[tags == "near corner"]
        assert_close(near, corner[:4], rtol=0, atol=1e-5, what="seamless: one value at a corner, from every face")


@pytest.mark.parametrize("filter,edges", [("bilinear", "seamless"), ("trilinear", "clamp")])
def test_sample_float32_derivatives_match_float64(filter, edges):
    rng = np.random.default_rng(8)
    lod = rng.uniform(0.1, 2.9, NDIR)
    dirs = smooth_directions(rng, NDIR, filter, lod, margin=0.05)
    check_f32_against_f64(sampler(filter, edges), (FACES, dirs, lod), name=f"sample[{filter}, {edges}] float32")


@pytest.mark.parametrize("scale", [1e-3, 1e3])
def test_sample_directions_of_large_and_small_length_match_fd(scale):
    """Only the direction matters: lengths 1e-3 and 1e3 give the same values and scaled derivatives."""
    rng = np.random.default_rng(9)
    dirs = unit(smooth_directions(rng, NDIR, "bilinear", 0.0))
    f = sampler("bilinear", "seamless")
    lod = np.zeros(NDIR)
    y = check_grads(
        f, (FACES, dirs * scale, lod), eps=1e-6 * scale, rtol=1e-6, atol=1e-8 / scale, name=f"sample at |d| = {scale}", argnums=(1,)
    )
    assert_close(y, f(FACES, dirs, lod), rtol=0, atol=1e-13, what=f"sample at |d| = {scale} vs |d| = 1")
