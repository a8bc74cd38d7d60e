"""Image files through imageio: read to float arrays, write atomically, sRGB transfer.

Every file the package and the command line write goes through :func:`write_bytes_atomic`
(a temporary file and a rename: never a half-written output), and :func:`check_output_path`
makes the same checks up front, before the work whose result is to be written.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from .errors import InputError
from .hdrio import encode_float_image, read_float_image

__all__ = [
    "WRITE_SUFFIXES",
    "check_image_path",
    "check_output_path",
    "linear_to_srgb",
    "read_image",
    "srgb_to_linear",
    "write_bytes_atomic",
    "write_image",
]

HDR_SUFFIXES = (".exr", ".hdr", ".pfm")
# What write_image writes: 8-bit through Pillow, float32 .npy, float32 HDR through an imageio plugin.
WRITE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".npy") + HDR_SUFFIXES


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


def read_image(path: str | os.PathLike, *, linear: bool = False, channels: int | None = 3) -> np.ndarray:
    """Read an image file as float64 ``(H, W, C)``.

    8-bit and 16-bit integer images are scaled to [0, 1]; float images (EXR/HDR) stay as stored.
    ``linear=True`` decodes sRGB (integer images only; HDR files are linear already); an alpha
    channel is never decoded. ``.npy`` files are read with numpy; a 2-D array is one grey channel.

    ``channels`` says what comes back:

    - ``3`` (default): RGB. Grey is repeated to RGB; the alpha of RGBA is dropped.
    - ``1``: grey. RGB and RGBA are averaged over R, G, B; the alpha of RGBA is dropped.
    - ``None``: the channels as stored: grey ``(H, W, 1)``, grey+alpha ``(H, W, 2)``, RGB
      ``(H, W, 3)``, RGBA ``(H, W, 4)`` (any other count of a ``.npy`` or EXR file as stored too).

    Raises:
        InputError: the file is missing, unreadable, or has an unsupported shape or channel count
            (for ``channels`` 1 or 3: anything but 1, 3 or 4 channels, grey+alpha included).
        ValueError: ``channels`` is not 1, 3 or ``None``.
    """
    if channels not in (1, 3, None):
        raise ValueError(f"read_image: channels must be 1, 3 or None, got {channels!r}")
    path = Path(path)
    if not path.is_file():
        raise InputError("is a folder, expected an image file" if path.is_dir() else "file not found", path=path)
    try:
        if path.suffix.lower() == ".npy":
            img = np.load(path, allow_pickle=False)
        elif path.suffix.lower() in HDR_SUFFIXES:
            img = read_float_image(path)
        else:
            # Pillow (imageio's PNG reader) reduces 16-bit RGB/RGBA PNGs to 8 bits: decode those here.
            img = _read_png16_colour(path)
            if img is None:
                img = iio.imread(path)
    except InputError:
        raise
    except Exception as exc:  # imageio raises many types; the user needs the file and the reason
        raise InputError(f"cannot read image ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})", path=path) from None
    img = np.asarray(img)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or 0 in img.shape:
        raise InputError(f"expected an image of shape (H, W) or (H, W, C), got shape {img.shape}", path=path)
    c = img.shape[-1]
    # Grey+alpha and RGBA carry alpha last; it is coverage, not colour, so no sRGB decode.
    n_colour = c - 1 if c in (2, 4) else c
    if np.issubdtype(img.dtype, np.integer):
        scale = float(np.iinfo(img.dtype).max)
        out = img.astype(np.float64) / scale
        if linear:
            out[..., :n_colour] = srgb_to_linear(out[..., :n_colour])
    elif np.issubdtype(img.dtype, np.floating):
        out = img.astype(np.float64)
    else:
        raise InputError(f"unsupported pixel type {img.dtype}", path=path)
    if channels is None:
        return out
    if c not in (1, 3, 4):
        # Grey+alpha is refused here (not silently read as grey): ask for channels=None to get it.
        raise InputError(f"expected 1, 3 or 4 channels (grey, RGB, RGBA), got {c}", path=path)
    colour = out[..., :n_colour]
    if channels == 3:
        return np.repeat(colour, 3, axis=-1) if n_colour == 1 else colour
    return colour if n_colour == 1 else colour.mean(axis=-1, keepdims=True)


def _renamed(exc: OSError, path: Path, doing: str) -> OSError:
    """``exc`` again, of the same type and errno, with a one-line message naming ``path`` (not a temporary file)."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    try:
        out = type(exc)(f"{path}: cannot {doing} ({reason})")
    except TypeError:  # an OSError subclass with another constructor
        out = OSError(f"{path}: cannot {doing} ({reason})")
    # errno only: with strerror set as well, str() would print "[Errno N] ..." instead of the message.
    out.errno = exc.errno
    return out


def _nearest_existing(folder: Path) -> Path:
    """``folder`` or the nearest of its ancestors that exists (``Path(".")`` at worst)."""
    for p in (folder, *folder.parents):
        if os.path.lexists(p):
            return p
    return Path(".")


def check_output_path(
    path: str | os.PathLike, *, force: bool = False, suffixes: tuple[str, ...] | None = None, field: str | None = None
) -> Path:
    """Check, before any costly work, that ``path`` can be written as a new file; return it as a ``Path``.

    The command line calls this before it loads or renders anything, so that a bad output path
    fails in a second rather than after the work. It creates nothing. Checks, in order:
    not a folder, ``suffixes`` (lower-case, with the dot; ``None`` accepts any), not an existing
    file unless ``force``, its folder exists and is a folder, and the folder is writable.

    Raises:
        InputError: the suffix is not one of ``suffixes`` (``field`` names the option or field).
        IsADirectoryError: ``path`` is a folder.
        FileExistsError: ``path`` exists and ``force`` is false.
        FileNotFoundError: the folder of ``path`` does not exist.
        NotADirectoryError: a file stands where a folder of ``path`` should be.
        PermissionError: the folder is not writable (never raised for root, who may write anyway).
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder (expected the name of a file to write)")
    suffix = path.suffix.lower()
    if suffixes is not None and suffix not in suffixes:
        got = f"{suffix!r}" if suffix else "no suffix"
        msg = (
            f"expected a {suffixes[0]} path, got {got}"
            if len(suffixes) == 1
            else f"unsupported output format {got} (expected {', '.join(suffixes)})"
        )
        raise InputError(msg, path=path, field=field)
    if os.path.lexists(path) and not force:
        raise FileExistsError(f"{path}: exists (use --force / force=True to overwrite)")
    folder = path.parent
    if not folder.is_dir():
        anc = _nearest_existing(folder)
        if anc.is_dir():
            raise FileNotFoundError(f"{path}: folder {folder} does not exist")
        raise NotADirectoryError(f"{path}: {anc} is a file, not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise PermissionError(f"{path}: cannot write in folder {folder} (permission denied)")
    return path


def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, force: bool = False) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and an atomic rename.

    Missing folders of ``path`` are created. The file appears whole or not at all: on any error
    (or ``KeyboardInterrupt``) the temporary file ``.NAME.XXXX.tmp`` is removed and ``path`` is
    left as it was. The new file gets the mode a plain ``open()`` would give (0666 less the umask).

    Raises:
        FileExistsError: ``path`` exists and ``force`` is false; nothing is written then.
        IsADirectoryError: ``path`` is a folder.
        NotADirectoryError: a file stands where a folder of ``path`` should be.
        OSError: the write failed (``PermissionError``, no space left, ...): the same type and
            errno, with a one-line message naming ``path`` itself, never the temporary file.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder (expected the name of a file to write)")
    if os.path.lexists(path) and not force:
        raise FileExistsError(f"{path}: exists (use --force / force=True to overwrite)")
    folder = path.parent
    if not folder.is_dir():
        anc = _nearest_existing(folder)
        if not anc.is_dir():
            raise NotADirectoryError(f"{path}: {anc} is a file, not a folder")
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise _renamed(e, path, f"create its folder {folder}") from None
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        # mkstemp creates the file owner-only (0600); give it the mode a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
        tmp = None
    except OSError as e:
        raise _renamed(e, path, "write") from None
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass  # already gone, or the folder went away: nothing of ours is left to remove


def _encode(image: np.ndarray, suffix: str, linear: bool) -> bytes:
    """The bytes of a float image ``(H, W, C)`` in the format of ``suffix`` (see :func:`write_image`)."""
    if suffix == ".npy":
        import io

        buf = io.BytesIO()
        np.save(buf, image.astype(np.float32))
        return buf.getvalue()
    if suffix in HDR_SUFFIXES:
        return encode_float_image(image, suffix)
    img = linear_to_srgb(image) if linear else np.clip(image, 0.0, 1.0)
    # Pillow explicitly: imageio's default for TIFF is a legacy plugin that fails on numpy 2.
    return iio.imwrite("<bytes>", np.round(img * 255.0).astype(np.uint8), extension=suffix, plugin="pillow")


def check_image_path(path: str | os.PathLike, *, force: bool = False, field: str | None = None) -> Path:
    """:func:`check_output_path` for :func:`write_image`: a known image suffix whose encoder is installed.

    Raises:
        InputError: the suffix is not one of :data:`WRITE_SUFFIXES`, or no installed plugin writes it
            (EXR/HDR need an imageio plugin); and as :func:`check_output_path`.
    """
    path = check_output_path(path, force=force, suffixes=WRITE_SUFFIXES, field=field)
    try:
        _encode(np.zeros((1, 1, 3)), path.suffix.lower(), False)  # a one-pixel probe: microseconds
    except InputError as e:
        raise InputError(str(e), path=path, field=field) from None
    return path


def write_image(path: str | os.PathLike, image: np.ndarray, *, force: bool = False, linear: bool = False) -> None:
    """Write a float image ``(H, W, C)`` atomically (see :func:`write_bytes_atomic`).

    ``.png``/``.jpg``/``.bmp``/``.tif``: clipped to [0, 1] and quantised to 8 bits (sRGB-encoded
    first if ``linear``). ``.npy``: float32 array as is. ``.exr``/``.hdr``/``.pfm``: float32
    (:mod:`diffenv.hdrio`; needs the ``hdr`` extra). Refuses to overwrite without ``force``.

    Raises:
        InputError: the suffix is not one of :data:`WRITE_SUFFIXES`, or no installed plugin writes it.
        FileExistsError, IsADirectoryError, NotADirectoryError, OSError: as :func:`write_bytes_atomic`.
    """
    path = Path(path)
    image = np.asarray(image, dtype=np.float64)
    suffix = path.suffix.lower()
    if suffix not in WRITE_SUFFIXES:
        got = f"{suffix!r}" if suffix else "no suffix"
        raise InputError(f"unsupported output format {got} (expected {', '.join(WRITE_SUFFIXES)})", path=path)
    try:
        data = _encode(image, suffix, linear)
    except InputError as e:
        raise InputError(str(e), path=path) from None
    write_bytes_atomic(path, data, force=force)
