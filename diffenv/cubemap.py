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
from .limits import FACE_SIZE_MAX, IMAGE_SIZE_MAX, TEXEL_BYTES_EQUIRECT, check_allocation, check_count
from .sampling import sample

__all__ = ["CubeMap", "FACE_NAMES", "cube_face_st", "face_st_to_direction"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".exr", ".hdr", ".npy")


def _check_finite(img: np.ndarray, path, field: str | None = None) -> None:
    """Raise :class:`InputError` naming ``path`` (or ``field``) if ``img`` holds NaN or Inf values."""
    bad = ~np.isfinite(img)
    if np.any(bad):
        kinds = " and ".join(k for k, m in (("NaN", np.isnan(img)), ("Inf", np.isinf(img))) if np.any(m))
        raise InputError(f"texel values must be finite, found {kinds} in {int(bad.sum())} value(s)", path=path, field=field)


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
        elif isinstance(arr, np.ndarray) and np.issubdtype(arr.dtype, np.floating):
            # NaN or Inf texels (from an HDR file, say) would only show up as NaN pixels after a render.
            _check_finite(arr, None, "CubeMap.faces")
        # Default: JAX's default float (float32 unless x64 is enabled).
        return cls(jnp.asarray(arr, dtype=dtype or jnp.result_type(float)))

    @classmethod
    def from_files(cls, paths, *, linear: bool = False, dtype=None) -> "CubeMap":
        """From six image files in face order (a sequence) or a mapping ``{face name: path}``.

        Names may be ``posx negx posy negy posz negz`` or the lecture's ``right left top bottom
        front back``. All faces must be square and of one size.
        """
        if isinstance(paths, dict):
            lookup, given = {}, {}
            for k, v in paths.items():
                key = k.lower() if isinstance(k, str) else k
                if key in LECTURE_NAMES:
                    key = FACE_NAMES[LECTURE_NAMES.index(key)]
                if key not in FACE_NAMES:
                    raise InputError(f"unknown face name {k!r}; expected one of {FACE_NAMES} or {LECTURE_NAMES}", field="faces")
                if key in lookup:
                    raise InputError(f"face {key} given twice (as {given[key]!r} and {k!r})", field="faces")
                lookup[key], given[key] = v, k
            missing = [n for n in FACE_NAMES if n not in lookup]
            if missing:
                raise InputError(f"missing face(s) {missing}", field="faces")
            paths = [lookup[n] for n in FACE_NAMES]
        paths = list(paths)
        if len(paths) != 6:
            raise InputError(f"expected 6 face files, got {len(paths)}", field="faces")
        imgs = [read_image(p, linear=linear) for p in paths]
        for p, img in zip(paths, imgs, strict=True):
            _check_finite(img, p)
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

        Either name set (or a mix) may be used; names are case-insensitive. The prefix (e.g.
        ``cm_``) is detected when not given and must then be the same for all six files. The
        image format is any imageio reads (see ``IMAGE_SUFFIXES``); other files are ignored.

        Raises:
            InputError: naming the folder or the files: no folder, no face files, a missing face,
                two files for one face (``posx.png`` and ``right.png``, or ``posx.png`` and
                ``posx.jpg``), face files with different prefixes, or any error of :meth:`from_files`.
        """
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError("cube-map folder not found" if not folder.exists() else "not a folder", path=folder)
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        alias = {n: (i, 0) for i, n in enumerate(FACE_NAMES)} | {n: (i, 1) for i, n in enumerate(LECTURE_NAMES)}
        pat = re.escape(prefix) if prefix is not None else ".*?"
        pattern = re.compile(rf"^({pat})({'|'.join(alias)})$", re.I)
        found: dict[int, list[Path]] = {}
        prefixes: dict[str, Path] = {}
        name_set = [0, 0]  # files named posx ... and right ...: missing faces are named in the set used most
        for p in files:
            m = pattern.match(p.stem)
            if m:
                face, which = alias[m.group(2).lower()]
                found.setdefault(face, []).append(p)
                prefixes.setdefault(m.group(1), p)
                name_set[which] += 1
        if not found:
            raise InputError(f"no face files found (expected {'/'.join(FACE_NAMES)} or {'/'.join(LECTURE_NAMES)} images)", path=folder)
        for face, ps in sorted(found.items()):
            if len(ps) > 1:
                names = " and ".join(p.name for p in ps)
                raise InputError(f"{len(ps)} files for face {FACE_NAMES[face]}: {names} (keep one, or give a prefix)", path=folder)
        if len(prefixes) > 1:
            desc = ", ".join(f"{k!r} ({p.name})" for k, p in sorted(prefixes.items()))
            raise InputError(f"face files have different prefixes: {desc}; give the prefix", path=folder)
        if len(found) < 6:
            names = LECTURE_NAMES if name_set[1] > name_set[0] else FACE_NAMES
            missing = [names[i] for i in range(6) if i not in found]
            raise InputError(f"missing face file(s) for {missing}", path=folder)
        return cls.from_files([found[i][0] for i in range(6)], linear=linear, dtype=dtype)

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
        if img.ndim != 3:
            raise InputError(f"expected a cross image (H, W, C), got shape {img.shape}", path=path)
        _check_finite(img, path)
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
            raise InputError(f"expected 'horizontal' or 'vertical', got {layout!r}", field="layout")
        for face, (r, c) in cells.items():
            out[r * s : (r + 1) * s, c * s : (c + 1) * s] = f[face]
        return out

    @classmethod
    def from_equirect(cls, image, size: int | None = None, *, linear: bool = False, dtype=None) -> "CubeMap":
        """From a lat-long image (path or array ``(H, W, 3)``), resampled bilinearly at each texel centre.

        Mapping (Mitsuba/redner): ``u = atan2(x, -z)/(2 pi)`` in [0, 1) with column centres at
        ``(col + 0.5)/W``; ``v = acos(y)/pi`` with rows at ``v = row/(H - 1)``. The image must be
        2:1: ``W == 2 H`` (the usual panorama) or ``W == 2 (H - 1)`` (square pixels in angle
        with both pole rows, as :meth:`to_equirect` ``(H, 2 (H - 1))`` makes). ``size``
        defaults to ``W // 4`` (at most ``FACE_SIZE_MAX``, 8192); a given ``size`` must be an
        integer in [1, 8192] whose estimated memory fits (:mod:`diffenv.limits`).
        """
        if size is not None:
            size = check_count(size, "size", FACE_SIZE_MAX)
        path = None
        if isinstance(image, (str, os.PathLike)):
            path = image
            image = read_image(image, linear=linear)
        img = np.asarray(image, dtype=np.float64)
        if img.ndim != 3 or img.shape[0] < 2 or img.shape[1] < 2:
            raise InputError(f"expected a lat-long image (H >= 2, W >= 2, C), got shape {img.shape}", path=path)
        h, w = img.shape[:2]
        if w != 2 * h and w != 2 * (h - 1):
            raise InputError(f"expected a 2:1 lat-long image (width 2 x height, or 2 x (height - 1)), got {w}x{h}", path=path)
        _check_finite(img, path)
        size = size or min(max(1, w // 4), FACE_SIZE_MAX)
        check_allocation(6 * size * size * TEXEL_BYTES_EQUIRECT, f"a cube map of {size}x{size} faces", path=path, field="size")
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
        """Export as a lat-long image ``(height, width, 3)`` (width defaults to ``2*height``), same mapping as :meth:`from_equirect`.

        ``height`` (rows from pole to pole, so at least 2) and ``width`` are integers of at most
        ``IMAGE_SIZE_MAX`` (16384); else :class:`InputError`.
        """
        height = check_count(height, "height", IMAGE_SIZE_MAX, minimum=2)
        width = 2 * height if width is None else check_count(width, "width", IMAGE_SIZE_MAX)
        phi = 2 * np.pi * (np.arange(width) + 0.5) / width
        theta = np.pi * np.arange(height) / (height - 1)
        th, ph = np.meshgrid(theta, phi, indexing="ij")
        d = np.stack([np.sin(ph) * np.sin(th), np.cos(th), -np.cos(ph) * np.sin(th)], axis=-1)
        return np.asarray(sample(self, jnp.asarray(d, self.faces.dtype), filter=filter, edges=edges))
