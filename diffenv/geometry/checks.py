"""Construction-time checks shared by the geometry classes (concrete values only; ranges from :mod:`diffenv.limits`)."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..limits import check_coords, check_size

__all__ = ["concrete_direction", "concrete_positive", "concrete_vec3"]


def _concrete(x):
    """``x`` as a numpy array, or ``None`` for a tracer (inside jit the values are unknown)."""
    try:
        return np.asarray(x)
    except Exception:  # a tracer inside jit: values are checked when the object is built outside jit
        return None


def concrete_positive(x, field: str) -> None:
    """Raise :class:`InputError` naming ``field`` unless ``x`` is a size: a finite scalar in
    ``[SIZE_MIN, SIZE_MAX]`` (1e-6 to 1e6, see :mod:`diffenv.limits`); tracers pass unchecked."""
    v = _concrete(x)
    if v is not None:
        check_size(v, field)


def concrete_vec3(x, field: str) -> None:
    """Raise :class:`InputError` naming ``field`` unless ``x`` is a point: 3 finite numbers with
    ``|x_i| <= COORD_MAX`` (1e6); tracers pass unchecked."""
    v = _concrete(x)
    if v is None:
        return
    if v.shape != (3,):
        raise InputError(f"expected 3 finite numbers, got {v.tolist() if v.size < 7 else f'shape {v.shape}'}", field=field)
    check_coords(v, field)


def concrete_direction(x, field: str) -> np.ndarray:
    """``x`` (3 finite numbers, not all zero, any magnitude) as a float64 unit vector, else :class:`InputError`.

    The vector is divided by its largest component before it is normalised, so that neither a
    huge (1e300) nor a subnormal (1e-320) direction overflows or underflows to zero on the way.
    """
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"expected 3 finite numbers, not all zero, got {x!r}", field=field) from None
    if a.shape != (3,) or not np.all(np.isfinite(a)) or not np.any(a):
        raise InputError(f"expected 3 finite numbers, not all zero, got {a.tolist() if a.size < 7 else f'shape {a.shape}'}", field=field)
    a = a / np.max(np.abs(a))
    return a / np.linalg.norm(a)
