"""Construction-time checks shared by the geometry classes (concrete values only)."""

from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["concrete_positive", "concrete_vec3"]


def concrete_positive(x, field: str) -> None:
    """Raise :class:`InputError` naming ``field`` unless ``x`` is a positive finite scalar; tracers pass unchecked."""
    try:
        v = np.asarray(x)
    except Exception:  # a tracer inside jit: values are checked when the object is built outside jit
        return
    if v.shape != () or not np.isfinite(v) or v <= 0:
        raise InputError(f"must be a positive finite number, got {v.tolist() if v.size < 5 else v.shape}", field=field)


def concrete_vec3(x, field: str) -> None:
    """Raise :class:`InputError` naming ``field`` unless ``x`` holds 3 finite numbers; tracers pass unchecked."""
    try:
        v = np.asarray(x)
    except Exception:
        return
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise InputError(f"expected 3 finite numbers, got {v.tolist() if v.size < 7 else v.shape}", field=field)
