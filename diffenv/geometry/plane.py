"""A plane, infinite or a square of given half-extent."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..errors import InputError
from ..limits import check_size
from ..safemath import dot, orthonormal_basis, safe_div
from .checks import concrete_direction, concrete_vec3
from .hits import Hits

__all__ = ["Plane"]


class Plane(eqx.Module):
    """The plane through ``point`` with unit ``normal``; ``extent`` is the half-width of a square.

    ``point`` must satisfy ``|x_i| <= 1e6`` and a finite ``extent`` lie in ``[1e-6, 1e6]``
    (:mod:`diffenv.limits`); ``normal`` may have any non-zero finite length. The square's
    edges follow the frame :func:`diffenv.safemath.orthonormal_basis` builds from the
    normal (for ``normal = +y`` they are the world z and x axes). ``extent=None`` (or ``inf``) is
    an infinite plane. The plane is two-sided; ``Hits.inside`` is true on its back side. It is
    not a closed object, so two-interface refraction does not apply to it.
    """

    point: Float[Array, "3"]
    normal: Float[Array, "3"]
    extent: float = eqx.field(static=True, default=float("inf"))
    closed = False

    def __init__(self, point=(0.0, 0.0, 0.0), normal=(0.0, 1.0, 0.0), extent: float | None = None):
        concrete_vec3(point, "plane.point")
        n = concrete_direction(normal, "plane.normal")
        if extent is not None:
            try:
                extent = float(extent)
            except (TypeError, ValueError):
                raise InputError(f"expected a number (or null for an infinite plane), got {extent!r}", field="plane.extent") from None
            if extent != float("inf"):
                if not extent > 0:
                    raise InputError(f"must be positive (or null for an infinite plane), got {extent}", field="plane.extent")
                check_size(extent, "plane.extent")
        self.point = jnp.asarray(point, dtype=float)
        self.normal = jnp.asarray(n, dtype=float)
        self.extent = float("inf") if extent is None else extent

    @property
    def scale(self):
        return jnp.where(jnp.isfinite(self.extent), self.extent, 1.0)

    def intersect(self, origins, directions, t_min=0.0) -> Hits:
        """Hit where the ray crosses the plane at ``t > t_min`` inside the extent; rays parallel to it miss."""
        denom = dot(directions, self.normal)
        t = safe_div(dot(self.point - origins, self.normal), denom)  # denom = 0: parallel, masked below
        mask = (denom != 0) & (t > t_min)
        if np.isfinite(self.extent):
            u, v = orthonormal_basis(self.normal)
            rel = origins + jnp.where(mask, t, 0.0)[..., None] * directions - self.point
            mask = mask & (jnp.abs(dot(rel, u)) <= self.extent) & (jnp.abs(dot(rel, v)) <= self.extent)
        n = jnp.broadcast_to(self.normal, jnp.shape(directions))
        return Hits.build(mask, t, origins, directions, n)
