"""Image files through imageio: read to float arrays, write atomically, sRGB transfer."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from .errors import InputError

__all__ = ["linear_to_srgb", "read_image", "srgb_to_linear", "write_image", "write_bytes_atomic"]

HDR_SUFFIXES = (".exr", ".hdr", ".pfm")


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB decode, elementwise, for values in [0, 1]."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB encode, elementwise; input clipped to [0, 1] first."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def _read_png16_colour(path: Path) -> np.ndarray | None:
    """Decode a 16-bit RGB/RGBA PNG to ``uint16 (H, W, C)`` with pypng; ``None`` for any other file.

    Pillow, behind imageio, keeps 16 bits only for grey PNGs and silently reduces 16-bit colour
    to 8 bits, so those files go through pypng instead.
    """
    import struct

    with open(path, "rb") as f:
        head = f.read(29)
    if len(head) < 29 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    _, _, depth, ctype = struct.unpack(">IIBB", head[16:26])
    if depth != 16 or ctype not in (2, 6):
        return None
    import png  # pypng

    w, h, rows, info = png.Reader(filename=str(path)).asDirect()
    return np.vstack([np.asarray(r, np.uint16) for r in rows]).reshape(h, w, info["planes"])


def read_image(path: str | os.PathLike, *, linear: bool = False, channels: int = 3) -> np.ndarray:
    """Read an image file as float64 ``(H, W, channels)``.

    8-bit and 16-bit integer images are scaled to [0, 1]; float images (EXR/HDR) stay as stored.
    Grey images are repeated to RGB; an alpha channel is dropped. ``linear=True`` decodes sRGB
    (integer images only; HDR files are linear already). ``.npy`` files are read with numpy.

    Raises:
        InputError: the file is missing, unreadable, or has an unsupported shape or channel count.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path=path)
    try:
        if path.suffix.lower() == ".npy":
            img = np.load(path, allow_pickle=False)
        else:
            # Pillow (imageio's PNG reader) reduces 16-bit RGB/RGBA PNGs to 8 bits: decode those here.
            img = _read_png16_colour(path)
            if img is None:
                img = iio.imread(path)
    except Exception as exc:  # imageio raises many types; the user needs the file and the reason
        raise InputError(f"cannot read image ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})", path=path) from None
    img = np.asarray(img)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3:
        raise InputError(f"expected an image of shape (H, W) or (H, W, C), got shape {img.shape}", path=path)
    if np.issubdtype(img.dtype, np.integer):
        scale = float(np.iinfo(img.dtype).max)
        out = img.astype(np.float64) / scale
        if linear:
            out = srgb_to_linear(out)
    elif np.issubdtype(img.dtype, np.floating):
        out = img.astype(np.float64)
    else:
        raise InputError(f"unsupported pixel type {img.dtype}", path=path)
    c = out.shape[-1]
    if channels == 3:
        if c == 1:
            out = np.repeat(out, 3, axis=-1)
        elif c == 4:
            out = out[..., :3]
        elif c != 3:
            raise InputError(f"expected 1, 3 or 4 channels, got {c}", path=path)
    elif channels == 1:
        if c in (3, 4):
            out = out[..., :3].mean(axis=-1, keepdims=True)
        elif c != 1:
            raise InputError(f"expected 1, 3 or 4 channels, got {c}", path=path)
    return out


def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, force: bool = False) -> None:
    """Write ``data`` to ``path`` through a temporary file and an atomic rename.

    Raises ``FileExistsError`` if ``path`` exists and ``force`` is false; nothing is written then.
    """
    path = Path(path)
    if path.exists() and not force:
        raise FileExistsError(f"{path}: exists (use --force / force=True to overwrite)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        # mkstemp creates the file owner-only (0600); give it the mode a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_image(path: str | os.PathLike, image: np.ndarray, *, force: bool = False, linear: bool = False) -> None:
    """Write a float image ``(H, W, C)`` atomically.

    ``.png``/``.jpg``: clipped to [0, 1] and quantised to 8 bits (sRGB-encoded first if
    ``linear``). ``.npy``: float32 array as is. ``.exr``/``.hdr``: float32 through imageio
    (needs an imageio plugin for the format). Refuses to overwrite without ``force``.
    """
    path = Path(path)
    image = np.asarray(image, dtype=np.float64)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        import io

        buf = io.BytesIO()
        np.save(buf, image.astype(np.float32))
        data = buf.getvalue()
    elif suffix in HDR_SUFFIXES:
        data = iio.imwrite("<bytes>", image.astype(np.float32), extension=suffix)
    elif suffix in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"):
        img = linear_to_srgb(image) if linear else np.clip(image, 0.0, 1.0)
        data = iio.imwrite("<bytes>", np.round(img * 255.0).astype(np.uint8), extension=suffix)
    else:
        raise InputError(f"unsupported output format {suffix!r} (use .png, .jpg, .npy, .exr or .hdr)", path=path)
    write_bytes_atomic(path, data, force=force)
