"""Differentiable cube-map lookups: nearest, bilinear and trilinear; clamp or seamless edges.

Each face (and each mip level) is padded by one texel on every side before lookup: with
``edges="clamp"`` the border repeats the face's edge texels (clamp-to-edge inside each face);
with ``edges="seamless"`` it holds the neighbouring face's texels (ARB_seamless_cube_map), and a
corner holds the average of the three texels that exist. A bilinear tap then never leaves its
padded face, so one gather kernel serves every mode, and derivatives with respect to the texels
flow through the padding.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .faces import face_st, face_st_to_direction, face_st_xyz
from .safemath import safe_norm

if TYPE_CHECKING:  # annotation only: cubemap imports sampling, not the other way round
    from .cubemap import CubeMap

__all__ = ["FILTERS", "EDGES", "Texture", "mip_chain", "pad_faces", "prepare", "lookup", "lookup_channel", "sample"]

FILTERS = ("nearest", "bilinear", "trilinear")
EDGES = ("clamp", "seamless")


def mip_chain(faces: Float[Array, "6 S S C"]) -> list[Array]:
    """Mip levels by 2x2 box averaging (as gluBuild2DMipmaps), level 0 first.

    The chain halves the size while it is even, down to 1x1 for power-of-two faces; for other
    sizes it stops at the first odd size.
    """
    levels = [faces]
    f = faces
    while f.shape[1] > 1 and f.shape[1] % 2 == 0:
        s = f.shape[1] // 2
        f = f.reshape(6, s, 2, s, 2, f.shape[-1]).mean(axis=(2, 4))
        levels.append(f)
    return levels


@functools.lru_cache(maxsize=64)
def _border_taps(size: int, edges: str) -> tuple[np.ndarray, np.ndarray]:
    """Where the one-texel border of each padded ``(S+2, S+2)`` face comes from: gather indices
    ``(K, 3)`` into the flat ``(6*S*S)`` texels and their weights ``(K, 3)``, ``K = 6 * (4S + 4)``,
    in the border's order (:func:`border_texels`).

    ``clamp``: the face's own nearest edge texel (weights ``(1, 0, 0)``, the index repeated).
    ``seamless``: on an edge, the texel of the neighbouring face that the border texel's centre,
    re-projected, falls in; at a corner, the mean of the three texels that exist there
    (conventions.md §2.7).
    """
    S, P = size, size + 2
    border = np.ones((6, P, P), bool)
    border[:, 1:-1, 1:-1] = False
    f, pr, pc = np.unravel_index(np.nonzero(border.reshape(-1))[0], (6, P, P))
    r, c = pr - 1, pc - 1
    rc, cc = np.clip(r, 0, S - 1), np.clip(c, 0, S - 1)

    def own(f, r, c):
        return (f * S + r) * S + c

    if edges == "clamp":
        first = own(f, rc, cc)
        return np.repeat(first[:, None], 3, axis=1).astype(np.int32), np.broadcast_to(np.array([1.0, 0.0, 0.0]), (len(f), 3))

    def across(f, r, c):
        # Texel centre of (r, c) past the edge of face f, re-projected onto the face it lies on.
        d = face_st_to_direction(f, (c + 0.5) / S, (r + 0.5) / S)
        g, s, t = face_st(np, d)
        row, col = (np.clip(np.floor(x * S).astype(np.int64), 0, S - 1) for x in (t, s))
        return own(g.astype(np.int64), row, col)

    corner = ((r < 0) | (r >= S)) & ((c < 0) | (c >= S))
    first = np.where(corner, own(f, rc, cc), across(f, r, c))
    idx = np.stack([first, np.where(corner, across(f, rc, c), first), np.where(corner, across(f, r, cc), first)], axis=-1)
    wts = np.where(corner[:, None], np.full(3, 1.0 / 3.0), np.array([1.0, 0.0, 0.0]))
    return idx.astype(np.int32), wts  # < 6 S^2 < 2^31 (diffenv.limits.FACE_SIZE_MAX); int64 warns without x64


def border_texels(faces: Float[Array, "6 S S C"], edges: str) -> Float[Array, "6 4S+4 C"]:
    """The one-texel border of each padded face (:func:`pad_faces`), without the face itself:
    per face, in row-major order of the padded face, the top row (``S + 2`` texels), then the left
    and right texel of each of the ``S`` face rows, then the bottom row (``S + 2``).

    Gathers just these ``24 (S + 1)`` texels (a full-table gather cost 15x more). Differentiable
    in ``faces``.
    """
    S, C = faces.shape[1], faces.shape[-1]
    idx, wts = _border_taps(S, edges)
    flat = faces.reshape(6 * S * S, C)
    g = flat[jnp.asarray(idx)]  # (K, 3, C)
    w = jnp.asarray(wts, faces.dtype)[:, :, None]
    # The weighted sum over the three taps written out, so that XLA fuses it with the gather (as an
    # einsum it was a batched dot of K 1x3 by 3xC products: 0.17-0.25 ms against 0.07 ms at 512^2).
    return (w[:, 0] * g[:, 0] + w[:, 1] * g[:, 1] + w[:, 2] * g[:, 2]).reshape(6, 4 * S + 4, C)


def assemble_padded(faces: Float[Array, "6 S S C"], border: Float[Array, "6 4S+4 C"]) -> Float[Array, "6 S+2 S+2 C"]:
    """The padded faces from the faces and their :func:`border_texels`: one pass writing them."""
    S, C = faces.shape[1], faces.shape[-1]
    P = S + 2
    top, sides, bottom = border[:, :P], border[:, P : P + 2 * S].reshape(6, S, 2, C), border[:, P + 2 * S :]
    middle = jnp.concatenate([sides[:, :, :1], faces, sides[:, :, 1:]], axis=2)
    return jnp.concatenate([top[:, None], middle, bottom[:, None]], axis=1)


def pad_faces(faces: Float[Array, "6 S S C"], edges: str) -> Float[Array, "6 S+2 S+2 C"]:
    """Each face with a one-texel border, so that every bilinear tap reads inside the array.

    ``edges="clamp"`` repeats each face's own edge texel (clamp-to-edge); ``"seamless"`` takes the
    border from the neighbouring face, and each corner is the mean of the three texels that meet
    there (conventions.md §2.7). Differentiable in ``faces``. Both modes gather the border and
    concatenate it around the faces (``jnp.pad``'s edge mode, inside the renderer's program,
    cost 13 ms against 3 ms at 512^2).
    """
    return assemble_padded(faces, border_texels(faces, edges))


class Texture(eqx.Module):
    """A cube map prepared for lookups: padded levels, flattened texel-major ``(N, C)``.

    Texel-major is the padded faces' own memory order (a reshape, no copy): a channel-planar
    ``(C, N)`` table was a transpose that XLA folded into every gather of the render program
    (index arithmetic per tap).

    Build it once with :func:`prepare` and use it for many :func:`lookup` calls (the renderer does
    this per render); it is a pytree, so derivatives reach the original texels.
    """

    table: Float[Array, "N C"]
    sizes: tuple[int, ...] = eqx.field(static=True)
    offsets: tuple[int, ...] = eqx.field(static=True)
    filter: str = eqx.field(static=True)


def prepare(cubemap: CubeMap, filter: str = "bilinear", edges: str = "clamp") -> Texture:
    """Pad (and for ``trilinear``, mip-map) a cube map for :func:`lookup`. See :func:`sample`."""
    if filter not in FILTERS:
        raise ValueError(f"filter must be one of {FILTERS}, got {filter!r}")
    if edges not in EDGES:
        raise ValueError(f"edges must be one of {EDGES}, got {edges!r}")
    levels = mip_chain(cubemap.faces) if filter == "trilinear" else [cubemap.faces]
    padded = [pad_faces(lv, edges) for lv in levels]
    sizes = tuple(int(lv.shape[1]) for lv in levels)
    offsets = tuple(int(x) for x in np.cumsum([0] + [6 * (s + 2) ** 2 for s in sizes[:-1]]))
    table = jnp.concatenate([p.reshape(-1, p.shape[-1]) for p in padded], axis=0)
    return Texture(table, sizes, offsets, filter)


def _bilinear(table, face, s, t, size, offset, gather=None):
    """Bilinear tap of padded face ``face`` at ``(s, t)``; ``gather(i)`` reads texels at flat index ``i``
    (default: every channel of ``table``, giving ``(*batch, C)``; a custom gather gives ``(*batch)``)."""
    P = size + 2
    u = s * size - 0.5
    v = t * size - 0.5
    # Texel centres (conventions.md §2.5): weights from floor(u); u is in [-0.5, S - 0.5] so floor is in [-1, S-1].
    fu0 = jnp.clip(jnp.floor(u), -1, size - 1)
    fv0 = jnp.clip(jnp.floor(v), -1, size - 1)
    au = jnp.clip(u - fu0, 0.0, 1.0)
    av = jnp.clip(v - fv0, 0.0, 1.0)
    c0 = fu0.astype(jnp.int32) + 1
    r0 = fv0.astype(jnp.int32) + 1
    base = offset + (face * P + r0) * P + c0
    if gather is None:
        au, av = au[..., None], av[..., None]
        g = lambda i: table[i]  # noqa: E731 ((*batch, C): the C channels of a texel are contiguous)
    else:
        g = gather
    top = g(base) * (1 - au) + g(base + 1) * au
    bot = g(base + P) * (1 - au) + g(base + P + 1) * au
    return top * (1 - av) + bot * av


def _nearest(table, face, s, t, size, offset, gather=None):
    P = size + 2
    c = jnp.clip(jnp.floor(s * size), 0, size - 1).astype(jnp.int32) + 1
    r = jnp.clip(jnp.floor(t * size), 0, size - 1).astype(jnp.int32) + 1
    g = gather or (lambda i: table[i])
    return g(offset + (face * P + r) * P + c)


def lookup_channel(tex: "Texture", x, y, z, channel) -> Array:
    """One channel of a nearest or bilinear :func:`lookup`, with the direction given as components.

    The renderer's fast path: ``x, y, z`` are arrays of one shape ``(*batch)``; ``channel`` is an
    int or an int array broadcasting against them (e.g. ``arange(3)[:, None, None]`` for a
    channel-first image). Returns ``(*broadcast)`` values, equal to ``lookup(tex, d)[..., channel]``
    (a zero direction gives 0 with zero gradient). Trilinear textures are not supported here.
    """
    if tex.filter == "trilinear":
        raise ValueError("lookup_channel supports the nearest and bilinear filters only")
    face, s, t = face_st_xyz(jnp, x, y, z)
    nc = tex.table.shape[1]
    flat = tex.table.reshape(-1)
    ch = jnp.asarray(channel, jnp.int32)
    g = lambda i: flat[i * nc + ch]  # noqa: E731 (one gather per tap, one channel per element)
    tap = _nearest if tex.filter == "nearest" else _bilinear
    out = tap(None, face, s, t, tex.sizes[0], 0, gather=g)
    nonzero = (x != 0) | (y != 0) | (z != 0)
    return jnp.where(nonzero, out, 0.0)


def footprint_lod(directions: Float[Array, "*batch H W 3"], size: int) -> Float[Array, "*batch H W"]:
    """Level of detail from the footprint of neighbouring lookups, as GPUs do from screen derivatives.

    ``lod = log2(max(|d(s,t)/dx|, |d(s,t)/dy|) * S)`` with forward differences between neighbouring
    pixels along the last two batch axes (backward at the last row/column), projected on the face
    of each lookup. Treated as a constant in derivatives (like a GPU). Needs ``H, W >= 2``.
    """
    d = jax.lax.stop_gradient(directions)

    def diff(axis):
        fwd = jnp.diff(d, axis=axis)
        last = jax.lax.slice_in_dim(fwd, fwd.shape[axis] - 1, fwd.shape[axis], axis=axis)
        return jnp.concatenate([fwd, last], axis=axis)

    def st(x):
        _, s, t = face_st(jnp, x)
        return jnp.stack([s, t], axis=-1)

    _, dx = jax.jvp(st, (d,), (diff(-2),))
    _, dy = jax.jvp(st, (d,), (diff(-3),))
    rho = jnp.maximum(safe_norm(dx), safe_norm(dy)) * size
    return jnp.log2(jnp.maximum(rho, 1.0))


def lookup(
    tex: Texture,
    directions: Float[ArrayLike, "*batch 3"],
    lod: Float[ArrayLike, "*batch"] | float | None = None,
    channel: int | None = None,
) -> Float[Array, "*batch C"]:
    """Look up a prepared :class:`Texture`; ``channel`` restricts the gather to one channel ``(*batch, 1)``."""
    d = jnp.asarray(directions)
    table = tex.table if channel is None else tex.table[:, channel : channel + 1]
    face, s, t = face_st(jnp, d)
    if tex.filter == "nearest":
        out = _nearest(table, face, s, t, tex.sizes[0], 0)
    elif tex.filter == "bilinear":
        out = _bilinear(table, face, s, t, tex.sizes[0], 0)
    else:
        nlev = len(tex.sizes)
        if lod is None:
            lod = footprint_lod(d, tex.sizes[0]) if d.ndim >= 3 and d.shape[-2] > 1 and d.shape[-3] > 1 else 0.0
        lod = jnp.clip(jnp.broadcast_to(jnp.asarray(lod, s.dtype), s.shape), 0.0, nlev - 1)
        l0 = jnp.floor(lod)
        frac = lod - l0
        l0 = l0.astype(jnp.int32)
        l1 = jnp.minimum(l0 + 1, nlev - 1)
        sizes = jnp.asarray(tex.sizes, jnp.int32)
        offs = jnp.asarray(tex.offsets, jnp.int32)
        a = _bilinear(table, face, s, t, sizes[l0], offs[l0])
        b = _bilinear(table, face, s, t, sizes[l1], offs[l1])
        out = a * (1 - frac[..., None]) + b * frac[..., None]
    # A zero direction samples to 0 with zero gradient.
    nonzero = (d[..., 0] != 0) | (d[..., 1] != 0) | (d[..., 2] != 0)
    return jnp.where(nonzero[..., None], out, 0.0)


def sample(
    cubemap: CubeMap,
    directions: Float[ArrayLike, "*batch 3"],
    filter: Literal["nearest", "bilinear", "trilinear"] = "bilinear",
    edges: Literal["clamp", "seamless"] = "clamp",
    lod: Float[ArrayLike, "*batch"] | float | None = None,
) -> Float[Array, "*batch 3"]:
    """Sample a cube map along lookup directions, differentiably (forward and reverse mode).

    Args:
        cubemap: the :class:`CubeMap`.
        directions: ``(*batch, 3)``; need not be unit length (only the direction matters).
        filter: ``"nearest"``, ``"bilinear"`` (GL_LINEAR) or ``"trilinear"``
            (GL_LINEAR_MIPMAP_LINEAR over a 2x2-box mip chain).
        edges: ``"clamp"`` (clamp-to-edge inside each face, the lecture's GL_CLAMP) or
            ``"seamless"`` (ARB_seamless_cube_map; corners average the three existing texels).
        lod: trilinear level of detail (0 is full resolution), scalar or ``(*batch)``; ``None``
            derives it from the footprint between neighbouring lookups (:func:`footprint_lod`,
            for ``(*batch, H, W, 3)`` inputs; 0 for smaller inputs). Ignored by other filters.

    Returns:
        ``(*batch, 3)`` values as stored in the cube map.

    Texel centres are at ``u = s*S - 0.5``, ``v = t*S - 0.5`` with weights from ``floor(u)``.
    Derivatives: with respect to the texels everywhere; with respect to the directions they are
    those of the piecewise-bilinear interpolant (a kink at each texel centre and face seam; the
    nearest filter has zero derivative in the directions). A zero direction gives 0 with zero
    derivatives.
    """
    return lookup(prepare(cubemap, filter, edges), directions, lod)
