"""Analytic sphere."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ..optics import dot_xyz, split_xyz
from ..safemath import safe_div, safe_sqrt
from .checks import concrete_positive, concrete_vec3
from .hits import Hits

__all__ = ["Sphere"]


class Sphere(eqx.Module):
    """A sphere ``|p - center| = radius``; a closed object.

    ``center`` must satisfy ``|x_i| <= 1e6`` and ``radius`` lie in ``[1e-6, 1e6]`` (the ranges of
    :mod:`diffenv.limits`), else :class:`~diffenv.InputError`; values given as tracers (inside
    ``jit``) are not checked. Intersection is differentiable with respect to ``center`` and
    ``radius`` (and the rays).
    """

    center: Float[Array, "3"]
    radius: Float[Array, ""]
    closed = True

    def __init__(self, center: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0), radius: float | Float[ArrayLike, ""] = 1.0):
        # Checked before the conversion: 1e308 would become inf in float32 and hide the value given.
        concrete_vec3(center, "sphere.center")
        concrete_positive(radius, "sphere.radius")
        self.center = jnp.asarray(center, dtype=float)
        self.radius = jnp.asarray(radius, dtype=float)

    @property
    def scale(self):
        """Characteristic size (for ray offsets)."""
        return self.radius

    def intersect(self, origins: Float[Array, "*batch 3"], directions: Float[Array, "*batch 3"], t_min: float | Array = 0.0) -> Hits:
        """First hit with ``t > t_min`` along unit ``directions``; works from inside too.

        Uses the perpendicular-distance discriminant and the cancellation-free root pair
        (Ray Tracing Gems, ch. 7). A tangent ray (discriminant exactly 0) counts as a hit; the
        sqrt's derivative there is taken as 0 (the analytic one is infinite).
        """
        origins, directions = jnp.asarray(origins), jnp.asarray(directions)
        mask, t, _, n = self.intersect_xyz(split_xyz(origins), split_xyz(directions), t_min)
        return Hits.build(mask, t, origins, directions, jnp.stack(n, axis=-1))

    def intersect_xyz(self, origins: tuple, directions: tuple, t_min: float | Array = 0.0) -> tuple:
        """:meth:`intersect` on separate components (3-tuples of ``(*batch)`` arrays), the same formulas.

        Returns ``(mask, t, position, normal)``: ``t`` is the hit distance (not yet replaced by
        ``inf`` where missed); ``position`` the hit point (the origin where missed) and ``normal``
        the unit outward normal (``(0, 0, 1)`` where missed), as 3-tuples: what
        :meth:`~diffenv.geometry.Hits.build` makes of them.
        """
        oc = tuple(o - self.center[i] for i, o in enumerate(origins))
        b = dot_xyz(oc, directions)
        perp = tuple(x - b * di for x, di in zip(oc, directions, strict=True))
        r2 = self.radius * self.radius
        disc = r2 - dot_xyz(perp, perp)
        sq = safe_sqrt(disc)
        c = dot_xyz(oc, oc) - r2
        q = -b - jnp.where(b >= 0, 1.0, -1.0) * sq  # no cancellation between -b and sq
        ta = safe_div(c, q)
        tb = q
        t0 = jnp.minimum(ta, tb)
        t1 = jnp.maximum(ta, tb)
        mask = (disc >= 0) & (t1 > t_min)
        t = jnp.where(t0 > t_min, t0, t1)
        tt = jnp.where(mask, t, 0.0)
        pos = tuple(o + tt * di for o, di in zip(origins, directions, strict=True))
        n = tuple(jnp.where(mask, (p - self.center[i]) / self.radius, 1.0 if i == 2 else 0.0) for i, p in enumerate(pos))
        return mask, t, pos, n
