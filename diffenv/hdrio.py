"""Floating-point image files: OpenEXR (``.exr``) and Radiance RGBE (``.hdr``) / PFM (``.pfm``).

imageio has no reader for these formats without a plugin (its suggestion is OpenCV), so they
go through two well-kept libraries, installed with the ``hdr`` extra (``pip install
'diffenv[hdr]'``): the OpenEXR project's own bindings (``OpenEXR``) for ``.exr``, and OpenCV
(``opencv-python-headless``) for ``.hdr`` and ``.pfm``. The pixels are linear radiance, stored
as float (``.hdr`` with an 8-bit mantissa per channel and a shared exponent: a relative
precision of about 2^-8). Channels come back as RGB (OpenCV's BGR order is undone).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["encode_float_image", "read_float_image"]


def _missing(what: str, module: str, path: Path | None) -> InputError:
    return InputError(f"{what} files need the {module} package: pip install 'diffenv[hdr]'", path=path)


def _cv2(path: Path | None):
    # OpenCV reads EXR only with this set before import; it is not needed for .hdr/.pfm.
    try:
        import cv2
    except ImportError:
        raise _missing(path.suffix.lower() if path else ".hdr", "opencv-python-headless", path) from None
    return cv2


def read_float_image(path: str | os.PathLike) -> np.ndarray:
    """The float32 pixels ``(H, W, C)`` of an ``.exr``, ``.hdr`` or ``.pfm`` file (linear, as stored).

    Raises :class:`InputError` naming the file when it cannot be read, or when the library for
    its format is not installed (the message says how to install it).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".exr":
        try:
            import OpenEXR
        except ImportError:
            raise _missing(".exr", "OpenEXR", path) from None
        try:
            # The channels' pixels are read while the file is open (they are gone after close).
            with OpenEXR.File(str(path)) as f:
                channels = {k: np.asarray(v.pixels, dtype=np.float32) for k, v in f.channels().items()}
        except Exception as exc:
            raise InputError(f"cannot read OpenEXR image ({type(exc).__name__}: {exc})", path=path) from None
        for merged in ("RGBA", "RGB"):  # the bindings merge R, G, B (and A) into one array
            if merged in channels:
                return channels[merged]
        names = [n for n in ("R", "G", "B", "A", "Y") if n in channels] or sorted(channels)
        if not names:
            raise InputError("OpenEXR image has no channels", path=path)
        return np.stack([channels[n] for n in names], axis=-1)
    cv2 = _cv2(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot read {suffix} image (OpenCV could not decode it)", path=path)
    img = np.asarray(img, dtype=np.float32)
    if img.ndim == 3 and img.shape[-1] in (3, 4):
        img = np.concatenate([img[..., 2::-1], img[..., 3:]], axis=-1)  # BGR(A) -> RGB(A)
    return img


def encode_float_image(image: np.ndarray, suffix: str) -> bytes:
    """The bytes of a float image ``(H, W, C)`` (C = 1, 3 or 4) as ``.exr`` (ZIP-compressed
    float32), ``.hdr`` (RGB only) or ``.pfm``. Raises :class:`InputError` when the library is
    not installed."""
    import tempfile

    img = np.ascontiguousarray(np.asarray(image, dtype=np.float32))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / f"image{suffix}"
        if suffix == ".exr":
            try:
                import OpenEXR
            except ImportError:
                raise _missing(".exr", "OpenEXR", None) from None
            names = {1: "Y", 3: "RGB", 4: "RGBA"}[img.shape[-1]]
            header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
            data = img[..., 0] if names == "Y" else img
            with OpenEXR.File(header, {names: data}) as f:
                f.write(str(out))
        else:
            cv2 = _cv2(None)
            if img.shape[-1] in (3, 4):
                img = np.concatenate([img[..., 2::-1], img[..., 3:]], axis=-1)
            if not cv2.imwrite(str(out), img):
                raise InputError(f"OpenCV cannot write {suffix} files of {img.shape[-1]} channel(s)")
        return out.read_bytes()
