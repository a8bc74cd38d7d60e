"""The result of a ray-geometry intersection."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ..safemath import dot

__all__ = ["Hits", "EPS_T", "first_hits"]

# Relative offset for a new ray leaving a surface: hits closer than EPS_T * scene scale are ignored.
EPS_T = 1e-6


class Hits(eqx.Module):
    """Per-ray intersection results (all arrays share the ray batch shape ``*batch``).

    Attributes:
        mask: ``(*batch)`` bool, true where the ray hit.
        t: ``(*batch)`` distance along the unit ray direction (``inf`` where missed).
        position: ``(*batch, 3)`` hit point (the ray origin where missed).
        normal: ``(*batch, 3)`` unit *outward* geometric/shading normal (``(0, 0, 1)`` where missed).
        inside: ``(*batch)`` bool, true where the ray arrived from inside the surface
            (``dot(direction, normal) > 0``).
        prim: ``(*batch)`` int32 primitive (triangle) index for meshes, -1 elsewhere.
    """

    mask: Bool[Array, "*batch"]
    t: Float[Array, "*batch"]
    position: Float[Array, "*batch 3"]
    normal: Float[Array, "*batch 3"]
    inside: Bool[Array, "*batch"]
    prim: Int[Array, "*batch"]

    @staticmethod
    def build(mask, t, origins, directions, normal, prim=None):
        """Assemble hits, filling missed rays with the documented neutral values."""
        inf = jnp.asarray(jnp.inf, t.dtype)
        t_safe = jnp.where(mask, t, 0.0)
        pos = origins + t_safe[..., None] * directions
        z = jnp.zeros_like(normal).at[..., 2].set(1.0)
        n = jnp.where(mask[..., None], normal, z)
        inside = mask & (dot(directions, n) > 0)
        if prim is None:
            prim = jnp.full(mask.shape, -1, jnp.int32)
        return Hits(mask, jnp.where(mask, t, inf), pos, n, inside, prim)


def first_hits(camera_geometry) -> tuple:
    """``(directions, hits)``: a camera's primary ray directions ``(spp, H, W, 3)`` and their first
    :class:`Hits` on ``geometry`` (``camera_geometry = (camera, geometry)``; no geometry: every
    ray misses)."""
    camera, geometry = camera_geometry
    origins, directions = camera.rays()
    if geometry is None:
        z = jnp.zeros(directions.shape[:-1], bool)
        return directions, Hits.build(z, jnp.zeros(z.shape, directions.dtype), origins, directions, jnp.zeros_like(directions))
    return directions, geometry.intersect(origins, directions)
