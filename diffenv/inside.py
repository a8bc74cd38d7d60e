"""Rays inside a closed object: the next-hit search shared by the two-interface paths (conventions.md §4.2)."""

from __future__ import annotations

from jaxtyping import Array

from .geometry import Hits

__all__ = ["inner_hit"]


def inner_hit(geometry, origin, direction, rel_eps: float = 1e-5) -> tuple[Hits, Array]:
    """The next surface hit of rays travelling inside a closed object, and the normal facing them.

    Args:
        geometry: a closed object (``Sphere``, ``Torus``, watertight ``Mesh``).
        origin: ``(*batch, 3)`` ray origins (the last surface point reached).
        direction: ``(*batch, 3)`` unit directions inside the object.
        rel_eps: the search starts ``rel_eps * geometry.scale`` past ``origin``, so that the
            surface just left is not found again.

    Returns:
        ``(hits, N)``: the :class:`~diffenv.geometry.Hits` and the inward unit normal ``(*batch, 3)``
        (the ray travels outward, so the inward normal is the one facing it). Where no surface
        lies ahead (``hits.mask`` false) ``N`` is the placeholder ``(0, 0, -1)``. Used by
        :func:`diffenv.shading.trace_through` and :func:`diffenv.dielectric.dielectric_chain`.
    """
    h = geometry.intersect(origin, direction, rel_eps * geometry.scale)
    return h, -h.normal
