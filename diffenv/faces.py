"""The cube-map face table (OpenGL 4.6, section 8.13): direction -> (face, s, t) and back.

A leaf module (numpy and jax.numpy only) shared by :mod:`diffenv.cubemap` and
:mod:`diffenv.sampling`. Faces are indexed 0 +X, 1 -X, 2 +Y, 3 -Y, 4 +Z, 5 -Z; the major axis
is the component of largest magnitude with ties going X before Y before Z, and ``>= 0`` picks
the positive face. The full table is in docs/conventions.md.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

__all__ = ["FACE_NAMES", "LECTURE_NAMES", "cube_face_st", "face_st", "face_st_to_direction", "face_st_xyz"]

FACE_NAMES = ("posx", "negx", "posy", "negy", "posz", "negz")
LECTURE_NAMES = ("right", "left", "top", "bottom", "front", "back")


def face_st(xp, d):
    """Face index and ``(s, t)`` for directions ``(..., 3)`` with numpy or jax.numpy (``xp``); see :func:`cube_face_st`."""
    return face_st_xyz(xp, d[..., 0], d[..., 1], d[..., 2])


def face_st_xyz(xp, rx, ry, rz):
    """:func:`face_st` on the three components as separate arrays (the renderer's fast path)."""
    if xp is jnp:
        # s, t depend on the direction only, not its length. Without this rescaling the derivative's
        # 1/ma^2 underflows for tiny directions (|d| < 1e-19 in float32, 1e-154 in float64) and gives
        # Inf/NaN. Scaling by a power of two near 1/max|d_i| is exact (bit-identical values), and
        # holding it constant for AD is exact too (s and t are scale invariant: d . grad s = 0).
        m = jax.lax.stop_gradient(jnp.maximum(jnp.maximum(jnp.abs(rx), jnp.abs(ry)), jnp.abs(rz)))
        _, e = jnp.frexp(m)
        lim = jnp.finfo(m.dtype).maxexp - 2  # keep 2**-e finite for subnormal m
        k = jax.lax.stop_gradient(jnp.ldexp(jnp.ones_like(m), jnp.clip(-e, -lim, lim)))
        rx, ry, rz = rx * k, ry * k, rz * k
    ax, ay, az = xp.abs(rx), xp.abs(ry), xp.abs(rz)
    # Ties go X before Y before Z; >= 0 is the positive face.
    is_x = (ax >= ay) & (ax >= az)
    is_y = ~is_x & (ay >= az)
    face = xp.where(is_x, xp.where(rx >= 0, 0, 1), xp.where(is_y, xp.where(ry >= 0, 2, 3), xp.where(rz >= 0, 4, 5)))
    sc = xp.where(
        is_x,
        xp.where(rx >= 0, -rz, rz),
        xp.where(is_y, rx, xp.where(rz >= 0, rx, -rx)),
    )
    tc = xp.where(is_x, -ry, xp.where(is_y, xp.where(ry >= 0, rz, -rz), -ry))
    ma = xp.abs(xp.where(is_x, rx, xp.where(is_y, ry, rz)))
    nz = ma > 0
    # Double where: a zero direction has ma = 0; dividing by 1 there keeps gradients finite.
    inv = xp.where(nz, 1.0 / xp.where(nz, ma, 1.0), 0.0)
    s = (sc * inv + 1.0) * 0.5
    t = (tc * inv + 1.0) * 0.5
    return face.astype(xp.int32), s, t


def cube_face_st(
    directions: Float[ArrayLike, "*batch 3"],
) -> tuple[Int[Array, "*batch"], Float[Array, "*batch"], Float[Array, "*batch"]]:
    """Face index and face coordinates ``(s, t)`` in [0, 1] for lookup directions (OpenGL 4.6, 8.13).

    The major axis is the component of largest magnitude (ties: X before Y before Z); its sign
    picks the face (``>= 0`` positive). Then ``s = (sc/|ma| + 1)/2`` and ``t = (tc/|ma| + 1)/2``
    with the table in docs/conventions.md. Directions need not be unit length. A zero direction gives
    face 0 and ``s = t = 0.5`` (and zero derivatives).
    """
    return face_st(jnp, jnp.asarray(directions))


def face_st_to_direction(face, s, t, xp=np):
    """Inverse of :func:`cube_face_st`: the direction on the unit cube (``|ma| = 1``) for a face and (s, t).

    ``s, t`` may lie outside [0, 1] (then the point is past the face edge, in the plane of the face).
    """
    sc = 2.0 * xp.asarray(s) - 1.0
    tc = 2.0 * xp.asarray(t) - 1.0
    one = xp.ones_like(sc)
    table = [
        (one, -tc, -sc),  # +X: sc = -rz, tc = -ry
        (-one, -tc, sc),  # -X: sc = +rz, tc = -ry
        (sc, one, tc),  # +Y: sc = +rx, tc = +rz
        (sc, -one, -tc),  # -Y: sc = +rx, tc = -rz
        (sc, -tc, one),  # +Z: sc = +rx, tc = -ry
        (-sc, -tc, -one),  # -Z: sc = -rx, tc = -ry
    ]
    face = xp.asarray(face)
    out = xp.zeros(xp.broadcast_shapes(face.shape, sc.shape) + (3,))
    for f, comps in enumerate(table):
        out = xp.where((face == f)[..., None], xp.stack(xp.broadcast_arrays(*comps), axis=-1), out)
    return out
