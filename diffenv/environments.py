"""Procedural environments shipped with diffenv, so that examples need no external data."""

from __future__ import annotations

import numpy as np

from .cubemap import CubeMap, face_st_to_direction
from .errors import InputError
from .limits import FACE_SIZE_MAX, TEXEL_BYTES_PROCEDURAL, check_allocation, check_count

__all__ = ["procedural_envmap", "ramp_envmap", "ENVIRONMENTS"]

ENVIRONMENTS = ("studio", "checker", "ramp")


def _check_size(size, kind: str) -> None:
    """The face size cap and the memory estimate, before anything is allocated."""
    check_count(size, "size", FACE_SIZE_MAX)
    check_allocation(6 * size * size * TEXEL_BYTES_PROCEDURAL, f"a {kind!r} environment of {size}x{size} faces", field="size")


def _texel_directions(size: int) -> np.ndarray:
    c = (np.arange(size) + 0.5) / size
    t, s = np.meshgrid(c, c, indexing="ij")
    d = np.stack([face_st_to_direction(np.full(s.shape, f), s, t) for f in range(6)])
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _checker(d, n):
    # Checker in longitude/latitude cells: n cells around the horizon.
    lon = np.arctan2(d[..., 0], -d[..., 2])
    lat = np.arcsin(np.clip(d[..., 1], -1, 1))
    return ((np.floor(lon / np.pi * n / 2) + np.floor(lat / np.pi * n / 2)) % 2).astype(np.float64)


def procedural_envmap(size: int = 64, kind: str = "studio", dtype=None) -> CubeMap:
    """A deterministic cube map with ``size x size`` faces.

    ``"studio"``: a sky gradient with a sun above, a grey checker floor below and coloured
    checker walls around the horizon (red towards +x, green towards +z, blue towards -x,
    yellow towards -z). ``"checker"``: a colourful lat-long checker (rough; hard for fitting).
    ``"ramp"``: see :func:`ramp_envmap`.

    Raises:
        InputError: an unknown ``kind`` (field ``kind``), or a ``size`` that is not an integer in
            [1, 8192] or whose estimated memory (``TEXEL_BYTES_PROCEDURAL`` per texel while it is
            built) exceeds half the physical memory (field ``size``; :mod:`diffenv.limits`).
    """
    if kind not in ENVIRONMENTS:
        raise InputError(f"expected one of {list(ENVIRONMENTS)}, got {kind!r}", field="kind")
    if kind == "ramp":
        return ramp_envmap(size, dtype=dtype)
    _check_size(size, kind)
    d = _texel_directions(size)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    if kind == "checker":
        chk = _checker(d, 12)[..., None]
        hue = np.stack([0.5 + 0.5 * x, 0.5 + 0.5 * y, 0.5 + 0.5 * z], axis=-1)
        return CubeMap.from_faces(0.15 + 0.85 * chk * hue, dtype=dtype)
    sky = np.stack([0.55 - 0.35 * y, 0.7 - 0.3 * y, 0.95 + 0.0 * y], axis=-1)
    sun_dir = np.array([0.4, 0.75, -0.5])
    sun_dir = sun_dir / np.linalg.norm(sun_dir)
    cosang = np.tensordot(d, sun_dir, axes=([-1], [0]))
    sun = np.clip((cosang - 0.97) / 0.03, 0, 1)[..., None] * np.array([1.0, 0.95, 0.8])
    floor = (0.25 + 0.35 * _checker(d, 16))[..., None] * np.ones(3)
    walls_col = (
        np.maximum(x, 0)[..., None] * np.array([0.9, 0.2, 0.15])
        + np.maximum(z, 0)[..., None] * np.array([0.2, 0.8, 0.25])
        + np.maximum(-x, 0)[..., None] * np.array([0.2, 0.3, 0.9])
        + np.maximum(-z, 0)[..., None] * np.array([0.9, 0.8, 0.2])
    )
    walls_col = walls_col / np.maximum(np.abs(x) + np.abs(z), 1e-9)[..., None]
    band = np.clip(1 - np.abs(y) / 0.35, 0, 1)[..., None]
    walls = walls_col * (0.55 + 0.45 * _checker(d, 24))[..., None]
    up = (y > 0)[..., None]
    env = np.where(up, sky, floor)
    env = env * (1 - band) + walls * band
    env = np.clip(env + sun, 0, 1)
    return CubeMap.from_faces(env, dtype=dtype)


def ramp_envmap(size: int = 16, dtype=None) -> CubeMap:
    """Faces coloured by index and coordinates, for orientation tests.

    Texel ``(row, col)`` of face ``f`` is ``(f/5, (col + 0.5)/S, (row + 0.5)/S)``: the red channel
    names the face, green ramps with ``s`` and blue with ``t``. ``size`` is checked as in
    :func:`procedural_envmap`.
    """
    _check_size(size, "ramp")
    c = (np.arange(size) + 0.5) / size
    t, s = np.meshgrid(c, c, indexing="ij")
    faces = np.stack([np.stack([np.full_like(s, f / 5), s, t], axis=-1) for f in range(6)])
    return CubeMap.from_faces(faces, dtype=dtype)
