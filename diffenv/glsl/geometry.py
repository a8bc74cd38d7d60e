"""The ray caster's ``hit_object`` in GLSL for the scene's analytic object (sphere, torus, plane).

Each shape's GLSL is a source file (``src/sphere.glsl``, ``src/torus.glsl``, ``src/plane.glsl``)
with the shape's numbers as placeholders; it follows the diffenv algorithm of
:mod:`diffenv.geometry` for that shape. A mesh (rasterised in a separate pass) and no object
get a ``hit_object`` that always misses (``src/no_object.glsl``).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..geometry import Mesh, Plane, Sphere, Torus
from .format import float_literal, vec3_literal
from .sources import fill

__all__ = ["hit_object_glsl", "orthonormal_basis"]


def orthonormal_basis(n) -> tuple[np.ndarray, np.ndarray]:
    """:func:`diffenv.safemath.orthonormal_basis` in numpy (Duff et al. 2017): ``(u, v)``, shapes ``(3,)``.

    For a unit 3-vector ``n``, ``u`` and ``v`` are unit and perpendicular to ``n`` and to each
    other; ``z = -1`` exactly takes the ``sign = -1`` branch (no singularity).
    """
    x, y, z = (float(c) for c in n)
    sign = 1.0 if z >= 0 else -1.0
    a = -1.0 / (sign + z)
    b = x * y * a
    return np.array([1.0 + sign * x * x * a, sign * b, -sign * x]), np.array([b, sign + y * y * a, -y])


def hit_object_glsl(geometry) -> tuple[str, float]:
    """``(source, scale)``: ``bool hit_object(o, d, t_min, out t, out n)`` for ``geometry`` and its size.

    ``n`` is the outward normal; ``scale`` (radius, major + minor radius, plane half-extent,
    else 1) sets the surface offset ``REL_EPS * OBJECT_SCALE`` as in
    :func:`diffenv.shading.trace_through`. ``None`` or a :class:`~diffenv.Mesh` give a
    ``hit_object`` that always misses; another type raises :class:`InputError`.
    """
    if geometry is None or isinstance(geometry, Mesh):
        what = "no object" if geometry is None else "the mesh is rasterised in a separate pass"
        return fill("no_object.glsl", WHAT=what), 1.0
    if isinstance(geometry, Sphere):
        r = float(geometry.radius)
        return fill("sphere.glsl", CENTER=vec3_literal(np.asarray(geometry.center, np.float64)), RADIUS=float_literal(r)), r
    if isinstance(geometry, Plane):
        normal = np.asarray(geometry.normal, np.float64)
        u, v = orthonormal_basis(normal)
        ext = geometry.extent
        bounded = math.isfinite(ext)
        src = fill(
            "plane.glsl",
            POINT=vec3_literal(np.asarray(geometry.point, np.float64)),
            NORMAL=vec3_literal(normal),
            U=vec3_literal(u),
            V=vec3_literal(v),
            BOUNDED="true" if bounded else "false",
            # GLSL has no infinity literal; an unbounded plane never reads the extent.
            EXTENT=float_literal(ext if bounded else 0.0),
        )
        return src, float(ext) if bounded else 1.0
    if isinstance(geometry, Torus):
        axis = np.asarray(geometry.axis, np.float64)
        u, v = orthonormal_basis(axis)
        major, minor = float(geometry.major), float(geometry.minor)
        src = fill(
            "torus.glsl",
            CENTER=vec3_literal(np.asarray(geometry.center, np.float64)),
            AXIS=vec3_literal(axis),
            U=vec3_literal(u),
            V=vec3_literal(v),
            MAJOR=float_literal(major),
            MINOR=float_literal(minor),
        )
        return src, major + minor
    raise InputError(f"the viewer cannot show a {type(geometry).__name__}", field="geometry")
