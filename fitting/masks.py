"""Object masks: fit only the pixels that see the object, shrunk by a margin for the pose's uncertainty.

A photograph's background is not the environment map (the map was taken elsewhere, or at
another time), so a fit on a photo must ignore it: ``masks="object"`` (``--mask object``) keeps
the pixels whose every sample hits the object in the scene as given, eroded by a margin. The
margin covers the uncertainty of the pose: with the object's size and position known to about a
percent, its silhouette moves by about a percent of its apparent radius, so the default margin is
``ceil(0.02 * r)`` pixels (at least 1), ``r`` the apparent radius ``sqrt(area / pi)`` of the
object in the view. Silhouette pixels are also where a pixel mixes object and background.
"""

from __future__ import annotations

import math

import numpy as np
from jaxtyping import Float

import diffenv
from diffenv import InputError, exported
from diffenv.render import pass_of

__all__ = ["erode", "object_mask", "view_pass"]

_pass = exported.filter_jit(pass_of)


def view_pass(scene: diffenv.Scene):
    """``diffenv.geometry_pass(scene)`` through :mod:`diffenv.exported` (the fits' passes: kept
    across processes where the command line enables it; keyed on the camera and geometry)."""
    return _pass((scene.camera, scene.geometry))


def erode(mask: np.ndarray, radius: int) -> np.ndarray:
    """``mask`` ``(H, W)`` bool eroded by a disk of ``radius`` pixels (outside the image counts as False)."""
    out = np.asarray(mask, bool).copy()
    if radius <= 0:
        return out
    H, W = out.shape
    padded = np.pad(out, radius, constant_values=False)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            if dy * dy + dx * dx <= radius * radius:
                out &= padded[radius + dy : radius + dy + H, radius + dx : radius + dx + W]
    return out


def object_mask(scene: diffenv.Scene, margin: int | None = None, geometry_pass=None) -> Float[np.ndarray, "H W"]:
    """The ``(H, W)`` 0/1 mask of the pixels whose every sample hits the object, eroded by ``margin`` pixels.

    ``margin`` ``None``: ``max(1, ceil(0.02 * r))`` with ``r = sqrt(area / pi)`` the object's
    apparent radius in pixels (module docstring). ``geometry_pass``: the scene's own, to reuse.
    Raises :class:`InputError` (field ``masks``) when nothing is left (the object is smaller than
    the margin in this view), or for a negative or non-integer margin.
    """
    if margin is not None and (isinstance(margin, bool) or not isinstance(margin, (int, np.integer)) or margin < 0):
        raise InputError(f"expected an integer margin >= 0 (pixels), got {margin!r}", field="masks")
    gp = view_pass(scene) if geometry_pass is None else geometry_pass
    full = np.asarray(gp.hits.mask).all(axis=0)
    area = int(full.sum())
    if margin is None:
        margin = max(1, math.ceil(0.02 * math.sqrt(area / math.pi)))
    kept = erode(full, int(margin))
    if not kept.any():
        raise InputError(
            f"the object mask is empty: the object covers {area} pixel(s), none {margin} pixel(s) from its edge", field="masks"
        )
    return kept.astype(np.float64)
