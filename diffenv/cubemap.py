"""Cube maps: the OpenGL face table, the CubeMap pytree, loaders and exporters.

Conventions (docs/conventions.md): faces are indexed 0 +X, 1 -X, 2 +Y, 3 -Y, 4 +Z, 5 -Z; a face
image is stored top row first, row 0 is t = 0 and column 0 is s = 0, with no flips.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .errors import InputError
from .faces import FACE_NAMES, LECTURE_NAMES, cube_face_st, face_st_to_direction
from .images import read_image
from .sampling import sample

__all__ = ["CubeMap", "FACE_NAMES", "cube_face_st", "face_st_to_direction"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".exr", ".hdr", ".npy")


class CubeMap(eqx.Module):
    """An environment cube map: six square RGB faces ``(6, S, S, 3)``.

    Values are used as stored (8-bit files scale to [0, 1]); ``linear=True`` on the loaders decodes
    sRGB. Construct with :meth:`from_faces`, :meth:`from_files`, :meth:`from_folder`,
    :meth:`from_cross` or :meth:`from_equirect`; sample with :func:`diffenv.sample`.
    """

    faces: Float[Array, "6 S S 3"]

    def __init__(self, faces: Float[ArrayLike, "6 S S 3"]):
        self.faces = jnp.asarray(faces)

    def __check_init__(self):
        f = self.faces
        if f.ndim != 4 or f.shape[0] != 6:
            raise InputError(f"expected faces of shape (6, S, S, 3), got {tuple(f.shape)}", field="CubeMap.faces")
        if f.shape[1] != f.shape[2]:
            raise InputError(f"faces must be square, got {f.shape[1]}x{f.shape[2]}", field="CubeMap.faces")
        # An empty face (e.g. "size": 0 in a scene file) would only fail later, inside a lookup.
        if f.shape[1] < 1:
            raise InputError(f"faces must be at least 1x1 texel, got shape {tuple(f.shape)}", field="CubeMap.faces")
        if f.shape[3] != 3:
            raise InputError(f"expected 3 channels (RGB), got {f.shape[3]}", field="CubeMap.faces")
        if not jnp.issubdtype(f.dtype, jnp.floating):
            raise InputError(f"faces must be floating point, got {f.dtype}", field="CubeMap.faces")

    @property
    def size(self) -> int:
        """Face edge length ``S`` in texels."""
        return int(self.faces.shape[1])

    @classmethod
    def from_faces(cls, faces: Float[ArrayLike, "6 S S 3"], dtype=None) -> "CubeMap":
        """From an array ``(6, S, S, 3)`` in face order +X, -X, +Y, -Y, +Z, -Z, rows top first."""
        arr = np.asarray(faces) if not isinstance(faces, jnp.ndarray) else faces
        if np.issubdtype(arr.dtype, np.integer):
            arr = np.asarray(arr, dtype=np.float64) / np.iinfo(arr.dtype).max
        # Default: JAX's default float (float32 unless x64 is enabled).
        return cls(jnp.asarray(arr, dtype=dtype or jnp.result_type(float)))

    @classmethod
    def from_files(cls, paths, *, linear: bool = False, dtype=None) -> "CubeMap":
        """From six image files in face order (a sequence) or a mapping ``{face name: path}``.

        Names may be ``posx negx posy negy posz negz`` or the lecture's ``right left top bottom
        front back``. All faces must be square and of one size.
        """
        if isinstance(paths, dict):
            lookup = {}
            for k, v in paths.items():
                key = k.lower()
                if key in LECTURE_NAMES:
                    key = FACE_NAMES[LECTURE_NAMES.index(key)]
                if key not in FACE_NAMES:
                    raise InputError(f"unknown face name {k!r}; expected one of {FACE_NAMES} or {LECTURE_NAMES}", field="faces")
                lookup[key] = v
            missing = [n for n in FACE_NAMES if n not in lookup]
            if missing:
                raise InputError(f"missing face(s) {missing}", field="faces")
            paths = [lookup[n] for n in FACE_NAMES]
        paths = list(paths)
        if len(paths) != 6:
            raise InputError(f"expected 6 face files, got {len(paths)}", field="faces")
        imgs = [read_image(p, linear=linear) for p in paths]
        for p, img in zip(paths, imgs, strict=True):
            if img.shape[0] != img.shape[1]:
                raise InputError(f"cube-map face must be square, got {img.shape[1]}x{img.shape[0]}", path=p)
        sizes = {img.shape[0] for img in imgs}
        if len(sizes) != 1:
            desc = ", ".join(f"{Path(p).name}: {img.shape[0]}" for p, img in zip(paths, imgs, strict=True))
            raise InputError(f"faces have different sizes ({desc})", path=Path(paths[0]).parent)
        return cls.from_faces(np.stack(imgs), dtype=dtype)

    @classmethod
    def from_folder(cls, folder: str | os.PathLike, *, prefix: str | None = None, linear: bool = False, dtype=None) -> "CubeMap":
        """From a folder holding six face images named ``[prefix]posx.png`` ... or ``[prefix]right.jpg`` ...

        The prefix (e.g. ``cm_``) is detected when not given. The image format is any imageio reads.
        """
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError("cube-map folder not found", path=folder)
        files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
        for names in (FACE_NAMES, LECTURE_NAMES):
            found = {}
            pattern = re.compile(rf"^({re.escape(prefix) if prefix is not None else '.*?'})({'|'.join(names)})$", re.I)
            for p in sorted(files):
                m = pattern.match(p.stem)
                if m:
                    found.setdefault(m.group(2).lower(), p)
            if len(found) == 6:
                return cls.from_files([found[n] for n in names], linear=linear, dtype=dtype)
            if found:
                missing = [n for n in names if n not in found]
                raise InputError(f"missing face file(s) for {missing}", path=folder)
        raise InputError(f"no face files found (expected {'/'.join(FACE_NAMES)} or {'/'.join(LECTURE_NAMES)} images)", path=folder)

    @classmethod
    def from_cross(cls, image, *, linear: bool = False, dtype=None) -> "CubeMap":
        """From a horizontal (4x3 faces) or vertical (3x4) cross, given as a path or an array ``(H, W, 3)``.

        Horizontal layout: row 0 ``. +Y . .``, row 1 ``-X +Z +X -Z``, row 2 ``. -Y . .``.
        Vertical layout: the same first three rows (3 wide) and ``-Z`` rotated by 180 degrees
        below ``-Y``. This is the layout in which all faces are unflipped under the face table (docs/conventions.md §2.8).
        """
        path = None
        if isinstance(image, (str, os.PathLike)):
            path = image
            image = read_image(image, linear=linear)
        img = np.asarray(image, dtype=np.float64)
        h, w = img.shape[:2]
        if w * 3 == h * 4 and w % 4 == 0:
            s = w // 4
            cells = {0: (1, 2), 1: (1, 0), 2: (0, 1), 3: (2, 1), 4: (1, 1), 5: (1, 3)}
            faces = [img[r * s : (r + 1) * s, c * s : (c + 1) * s] for r, c in (cells[f] for f in range(6))]
        elif h * 3 == w * 4 and w % 3 == 0:
            s = w // 3
            cells = {0: (1, 2), 1: (1, 0), 2: (0, 1), 3: (2, 1), 4: (1, 1)}
            faces = [img[r * s : (r + 1) * s, c * s : (c + 1) * s] for r, c in (cells[f] for f in range(5))]
            faces.append(img[3 * s : 4 * s, s : 2 * s][::-1, ::-1])
        else:
            raise InputError(f"a cross must be 4:3 (horizontal) or 3:4 (vertical) with whole faces, got {w}x{h}", path=path)
        return cls.from_faces(np.stack(faces), dtype=dtype)

    def to_cross(self, layout: str = "horizontal") -> np.ndarray:
        """Export as a cross image ``(3S, 4S, 3)`` (``"horizontal"``) or ``(4S, 3S, 3)`` (``"vertical"``); empty cells are 0."""
        f = np.asarray(self.faces)
        s = self.size
        if layout == "horizontal":
            out = np.zeros((3 * s, 4 * s, 3), f.dtype)
            cells = {0: (1, 2), 1: (1, 0), 2: (0, 1), 3: (2, 1), 4: (1, 1), 5: (1, 3)}
        elif layout == "vertical":
            out = np.zeros((4 * s, 3 * s, 3), f.dtype)
            cells = {0: (1, 2), 1: (1, 0), 2: (0, 1), 3: (2, 1), 4: (1, 1)}
            out[3 * s :, s : 2 * s] = f[5][::-1, ::-1]
        else:
            raise ValueError(f"layout must be 'horizontal' or 'vertical', got {layout!r}")
        for face, (r, c) in cells.items():
            out[r * s : (r + 1) * s, c * s : (c + 1) * s] = f[face]
        return out

    @classmethod
    def from_equirect(cls, image, size: int | None = None, *, linear: bool = False, dtype=None) -> "CubeMap":
        """From a lat-long image (path or array ``(H, W, 3)``), resampled bilinearly at each texel centre.

        Mapping (Mitsuba/redner): ``u = atan2(x, -z)/(2 pi)`` in [0, 1) with column centres at
        ``(col + 0.5)/W``; ``v = acos(y)/pi`` with rows at ``v = row/(H - 1)``. ``size`` defaults
        to ``W // 4``.
        """
        path = None
        if isinstance(image, (str, os.PathLike)):
            path = image
            image = read_image(image, linear=linear)
        img = np.asarray(image, dtype=np.float64)
        if img.ndim != 3 or img.shape[0] < 2 or img.shape[1] < 2:
            raise InputError(f"expected a lat-long image (H >= 2, W >= 2, C), got shape {img.shape}", path=path)
        h, w = img.shape[:2]
        size = size or max(1, w // 4)
        c = (np.arange(size) + 0.5) / size
        t, s = np.meshgrid(c, c, indexing="ij")
        faces = []
        for f in range(6):
            d = face_st_to_direction(np.full(s.shape, f), s, t)
            d = d / np.linalg.norm(d, axis=-1, keepdims=True)
            u = (np.arctan2(d[..., 0], -d[..., 2]) / (2 * np.pi)) % 1.0
            v = np.arccos(np.clip(d[..., 1], -1.0, 1.0)) / np.pi
            x = u * w - 0.5
            y = v * (h - 1)
            x0 = np.floor(x).astype(int)
            y0 = np.clip(np.floor(y).astype(int), 0, h - 2)
            fx = (x - x0)[..., None]
            fy = (y - y0)[..., None]
            xa, xb = x0 % w, (x0 + 1) % w
            top = img[y0, xa] * (1 - fx) + img[y0, xb] * fx
            bot = img[y0 + 1, xa] * (1 - fx) + img[y0 + 1, xb] * fx
            faces.append(top * (1 - fy) + bot * fy)
        return cls.from_faces(np.stack(faces), dtype=dtype)

    def to_equirect(self, height: int, width: int | None = None, *, filter: str = "bilinear", edges: str = "seamless") -> np.ndarray:
        """Export as a lat-long image ``(height, width, 3)`` (width defaults to ``2*height``), same mapping as :meth:`from_equirect`."""

        width = width or 2 * height
        phi = 2 * np.pi * (np.arange(width) + 0.5) / width
        theta = np.pi * np.arange(height) / (height - 1)
        th, ph = np.meshgrid(theta, phi, indexing="ij")
        d = np.stack([np.sin(ph) * np.sin(th), np.cos(th), -np.cos(ph) * np.sin(th)], axis=-1)
        return np.asarray(sample(self, jnp.asarray(d, self.faces.dtype), filter=filter, edges=edges))
