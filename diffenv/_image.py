"""Image files through imageio: read to float arrays, write atomically, sRGB transfer."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from ._errors import InputError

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
    """Decode a non-interlaced 16-bit RGB or RGBA PNG to ``uint16 (H, W, C)``; ``None`` for any other file.

    Pillow, behind imageio, keeps 16 bits only for grey PNGs and silently drops 16-bit colour to
    8 bits, so these files are decoded here with zlib and the PNG row filters (spec section 9).
    """
    import struct
    import zlib

    with open(path, "rb") as f:
        head = f.read(33)
    if len(head) < 33 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    w, h, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", head[16:29])
    if depth != 16 or ctype not in (2, 6) or interlace != 0:
        return None
    data = path.read_bytes()
    pos, idat = 8, []
    while pos + 8 <= len(data):
        n = int.from_bytes(data[pos : pos + 4], "big")
        tag = data[pos + 4 : pos + 8]
        if tag == b"IDAT":
            idat.append(data[pos + 8 : pos + 8 + n])
        elif tag == b"IEND":
            break
        pos += 12 + n
    ch = 3 if ctype == 2 else 4
    bpp = 2 * ch
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8).reshape(h, 1 + bpp * w)
    ftype = raw[:, 0].astype(np.int64)
    if np.any(ftype > 4):
        raise ValueError(f"invalid PNG filter type {int(ftype.max())}")
    data = raw[:, 1:].reshape(h, w, bpp).astype(np.int64)
    # Undo the row filters. Pixel (r, i) depends on its left, upper and upper-left neighbours,
    # so whole anti-diagonals r + i = k are independent: h + w - 1 vectorized steps. `out` has a
    # zero row above and a zero column left of the image (the PNG rule for missing neighbours).
    out = np.zeros((h + 1, w + 1, bpp), np.int64)
    for k in range(h + w - 1):
        r = np.arange(max(0, k - w + 1), min(h, k + 1))
        i = k - r
        a, b, c = out[r + 1, i], out[r, i + 1], out[r, i]
        p = a + b - c
        pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
        paeth = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
        ft = ftype[r][:, None]
        pred = np.select([ft == 0, ft == 1, ft == 2, ft == 3], [np.zeros_like(a), a, b, (a + b) // 2], paeth)
        out[r + 1, i + 1] = (data[r, i] + pred) & 255
    out = out[1:, 1:]
    px = out.reshape(h, w, ch, 2)
    return ((px[..., 0] << 8) | px[..., 1]).astype(np.uint16)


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
