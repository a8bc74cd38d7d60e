"""Input limits: the supported ranges of geometry numbers, caps on sizes, and memory estimates before allocating.

Geometry numbers (scene files and the geometry and camera classes alike):

* coordinates (centres, points, camera eye and target, mesh vertices and ``translate``):
  ``|x| <= COORD_MAX = 1e6``;
* sizes (radius, torus radii, plane extent, mesh ``scale`` and extent): ``SIZE_MIN = 1e-6 <= s
  <= SIZE_MAX = 1e6``.

Why these numbers: the renderer works in float32 by default. Squares of coordinates and sizes
(``|oc|^2`` in the sphere test, ``k^2`` in the torus quartic) must stay finite: ``(1e6)^2 = 1e12``
and even fourth powers ``1e24`` are far below float32's 3.4e38, while 1e308 overflows at once.
Relative offsets such as ``1e-5 * scale`` (the ray offsets of :mod:`diffenv.geometry.hits`)
must stay representable normal numbers: ``1e-5 * 1e-6 = 1e-11`` and its square ``1e-22`` are
normal float32 values (the smallest is 1.2e-38). Within these ranges nothing overflows or
underflows; precision is still relative, so an object much smaller than its distance from the
origin renders coarsely (float32 resolves about 1e-7 of a coordinate).

Sizes that allocate are capped (image and face sizes, samples per pixel), and the memory an
allocation needs is estimated first (:func:`check_allocation`): a request that would need more
than ``MEMORY_FRACTION`` of the machine's physical memory is an :class:`~diffenv.InputError`
saying how much it would need, instead of an hour of swapping or an out-of-memory kill.
"""

from __future__ import annotations

import os

import numpy as np

from .errors import InputError

__all__ = [
    "BOUNCES_MAX",
    "COORD_MAX",
    "FACE_SIZE_MAX",
    "FALLBACK_MEMORY",
    "FOV_MAX",
    "FOV_MIN",
    "IMAGE_SIZE_MAX",
    "MEMORY_FRACTION",
    "RENDER_BYTES_PER_RAY",
    "SEED_MAX",
    "SIZE_MAX",
    "SIZE_MIN",
    "SPP_MAX",
    "TEXEL_BYTES_EQUIRECT",
    "TEXEL_BYTES_PROCEDURAL",
    "check_allocation",
    "check_count",
    "check_coords",
    "check_size",
    "format_bytes",
    "format_number",
    "memory_budget",
    "physical_memory",
    "show_value",
]

COORD_MAX = 1e6
SIZE_MIN = 1e-6
SIZE_MAX = 1e6
# Vertical field of view in degrees: tan(fov/2) stays in [9e-6, 1.1e5] (finite, non-zero in float32).
FOV_MIN = 1e-3
FOV_MAX = 179.999
# Image width and height in pixels (a camera, a target image).
IMAGE_SIZE_MAX = 16384
# Samples per pixel (a 64 x 64 stratified grid); the ray count is bounded by the memory estimate.
SPP_MAX = 4096
# Camera jitter seeds are 32-bit (jax.random.PRNGKey).
SEED_MAX = 2**32 - 1
# Internal reflections followed with two interfaces: each is one more traced step in the compiled program.
BOUNCES_MAX = 64
# Cube-map face edge in texels for the environments diffenv builds (procedural, from a lat-long image).
FACE_SIZE_MAX = 8192

# Peak bytes per primary ray of one render in float32 (float64 doubles it). Measured on CPU
# (XLA's memory analysis of the jitted render, and the peak resident memory of an eager
# 768 x 768 render): 50-85 B/ray jitted and ~520-580 B/ray eager for one interface with the
# bilinear filter, up to 1150 B/ray jitted and 1500 B/ray eager for dispersion with two
# interfaces and trilinear filtering on a torus (the worst case; 2200 B/ray in float64). A
# reverse-mode gradient of the render (a fit's step) needs about 3x more (up to 3.3 kB/ray).
RENDER_BYTES_PER_RAY = 1536
# Peak bytes per cube-map texel while building an environment (float64 numpy intermediates,
# measured with tracemalloc at 256^2 faces): procedural "studio" 233, "checker" 92, "ramp" 51;
# from a lat-long image 88 (the source image itself comes on top).
TEXEL_BYTES_PROCEDURAL = 256
TEXEL_BYTES_EQUIRECT = 128

# An allocation may use at most this fraction of the physical memory ...
MEMORY_FRACTION = 0.5
# ... or, where the physical memory cannot be read, this many bytes.
FALLBACK_MEMORY = 8 * 2**30


def physical_memory() -> int | None:
    """The machine's physical memory in bytes (``SC_PAGE_SIZE * SC_PHYS_PAGES``), ``None`` where unavailable."""
    try:
        n = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):  # no sysconf (Windows) or no such name
        return None
    return int(n) if n > 0 else None


def memory_budget() -> int:
    """Bytes one allocation may use: ``MEMORY_FRACTION`` of :func:`physical_memory`, else ``FALLBACK_MEMORY``."""
    phys = physical_memory()
    return int(MEMORY_FRACTION * phys) if phys is not None else FALLBACK_MEMORY


def format_bytes(n: float) -> str:
    """``n`` bytes as a short human-readable size (``"1.5 GB"``, decimal units)."""
    for unit, f in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= f:
            return f"{n / f:.1f} {unit}"
    return f"{int(n)} B"


def check_allocation(nbytes: float, what: str, *, path: object | None = None, field: str | None = None) -> None:
    """Raise :class:`InputError` if an allocation of about ``nbytes`` exceeds :func:`memory_budget`.

    ``what`` names the request in the message (e.g. ``"a 100000x100000 render at 1 spp"``);
    ``path`` and ``field`` name the input it came from.
    """
    budget = memory_budget()
    if nbytes > budget:
        phys = physical_memory()
        of = f"{MEMORY_FRACTION:.0%} of this machine's {format_bytes(phys)}" if phys is not None else "the fixed cap"
        need, allowed = format_bytes(nbytes), format_bytes(budget)
        raise InputError(f"{what} would need about {need} of memory, more than the {allowed} allowed ({of})", path=path, field=field)


def show_value(v) -> str:
    """A value for an error message: numpy scalars as plain Python numbers (``8.5``, not ``np.float64(8.5)``)."""
    return repr(v.item() if isinstance(v, np.generic) else v)


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def check_count(v, field: str, cap: int, *, path: object | None = None, minimum: int = 1) -> int:
    """``v`` as an ``int`` if it is an integer in ``[minimum, cap]``, else :class:`InputError` naming ``field``."""
    if not _is_int(v):
        raise InputError(f"expected an integer, got {show_value(v)}", path=path, field=field)
    if not minimum <= v <= cap:
        want = f"a positive integer at most {cap}" if minimum == 1 else f"an integer in [{minimum}, {cap}]"
        raise InputError(f"must be {want}, got {v}", path=path, field=field)
    return int(v)


def check_coords(v, field: str, *, path: object | None = None) -> None:
    """Raise :class:`InputError` unless every value of the array ``v`` is finite with ``|x| <= COORD_MAX``."""
    a = np.asarray(v, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise InputError(f"expected finite numbers, got {_show(a)}", path=path, field=field)
    if a.size and np.max(np.abs(a)) > COORD_MAX:
        raise InputError(f"coordinates must satisfy |x| <= {format_number(COORD_MAX)}, got {_show(a)}", path=path, field=field)


def check_size(v, field: str, *, path: object | None = None) -> None:
    """Raise :class:`InputError` unless the scalar ``v`` is finite and in ``[SIZE_MIN, SIZE_MAX]``."""
    a = np.asarray(v, dtype=np.float64)
    if a.shape != () or not np.isfinite(a) or a <= 0:
        raise InputError(f"must be a positive finite number, got {_show(a)}", path=path, field=field)
    if not SIZE_MIN <= a <= SIZE_MAX:
        raise InputError(f"must be in [{format_number(SIZE_MIN)}, {format_number(SIZE_MAX)}], got {_show(a)}", path=path, field=field)


def _show(a: np.ndarray) -> str:
    """A short rendering of a small array's values (its shape for a large one)."""
    if a.size > 6:
        return f"an array of shape {a.shape}"
    if a.ndim == 0:
        return format_number(float(a))
    return "[" + ", ".join(format_number(float(x)) for x in a.ravel()) + "]"


def format_number(x: float, digits: int = 6) -> str:
    """A number as a user writes it, to ``digits`` significant digits: ``1e6``, ``1e-6``, ``0.5``, ``nan`` (not ``1e+06``)."""
    return f"{x:.{digits}g}".replace("e+0", "e").replace("e-0", "e-").replace("e+", "e")
