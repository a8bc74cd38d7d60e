"""Nuisance parameters: the camera's exposure and the object's pose, fitted only when asked.

A photograph of real glass differs from a diffenv render in more than the material: the
exposure scales the image, and the object's size and position are known only to about a
percent. These parameters are not the material's, so a fit frees them only when its ``free``
names them (``fitting.fit(..., free=["eta", "exposure", "geometry.radius"])``, on the CLI
``--free eta,exposure,geometry.radius``); otherwise the scene is rendered as given.

=========================  =========  ==========================================  ====================
name                       shape      meaning                                     start
=========================  =========  ==========================================  ====================
``exposure``               () or (3)  gain on the rendered image (RGB: per channel)  1
``geometry.center``        (3)        sphere or torus centre                      the scene's
``geometry.radius``        ()         sphere radius                               the scene's
``geometry.major``         ()         torus major radius                          the scene's
``geometry.minor``         ()         torus minor (tube) radius                   the scene's
``geometry.translation``   (3)        mesh: added to every vertex                 0
``geometry.scale``         ()         mesh: uniform scale about its box centre    1
``geometry.rotation``      (3)        mesh: axis-angle (radians) about that centre 0
=========================  =========  ==========================================  ====================

A mesh's vertices become ``c + scale * R(rotation) (v - c) + translation`` with ``c`` the
centre of the scene mesh's bounding box, and its vertex normals ``R(rotation) n``. Every view
shares one pose and one exposure (one object, one camera setting). Radii, ``scale`` and
``exposure`` are positive (an ``exp`` map); the rest are unbounded. The global eta scan renders
at the start values (the scene's pose, exposure 1); the local solves move them. With a pose
free the geometry pass is recomputed at every evaluation (it depends on the pose), which costs
one primary-hit pass per view and evaluation.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

import diffenv
from diffenv import InputError

__all__ = ["NUISANCE_BOUNDS", "apply_pose", "check_names", "is_nuisance", "nuisance_spec", "render_planes", "rotation_matrix"]

NUISANCE_BOUNDS = {
    "exposure": (0.0, np.inf),
    "geometry.center": (-np.inf, np.inf),
    "geometry.radius": (0.0, np.inf),
    "geometry.major": (0.0, np.inf),
    "geometry.minor": (0.0, np.inf),
    "geometry.translation": (-np.inf, np.inf),
    "geometry.scale": (0.0, np.inf),
    "geometry.rotation": (-np.inf, np.inf),
}

_POSE = {
    "Sphere": ("geometry.center", "geometry.radius"),
    "Torus": ("geometry.center", "geometry.major", "geometry.minor"),
    "Mesh": ("geometry.translation", "geometry.scale", "geometry.rotation"),
}
_VECTORS = ("geometry.center", "geometry.translation", "geometry.rotation")


def is_nuisance(name: str) -> bool:
    """Whether ``name`` is a nuisance parameter (of some geometry), not a material parameter."""
    return name in NUISANCE_BOUNDS


def nuisance_spec(geometry) -> dict[str, tuple[tuple[tuple[int, ...], ...], np.ndarray]]:
    """The nuisance parameters a scene with ``geometry`` has: ``{name: (shapes, start)}``.

    ``shapes`` are the value shapes allowed (``exposure``: ``()`` or ``(3,)``); ``start`` is the
    default start (float64; the scene's own centre and radii for spheres and tori).
    """
    spec = {"exposure": (((), (3,)), np.array(1.0))}
    kind = type(geometry).__name__
    for name in _POSE.get(kind, ()):
        field = name.split(".", 1)[1]
        shape = (3,) if name in _VECTORS else ()
        if kind == "Mesh":
            start = np.zeros(3) if shape else np.array(1.0)
        else:
            start = np.asarray(getattr(geometry, field), dtype=np.float64)
        spec[name] = ((shape,), start)
    return spec


def check_names(names, geometry, field: str | None, what: str) -> None:
    """Raise :class:`InputError` for a nuisance name the geometry does not have (e.g.
    ``geometry.radius`` of a mesh: it has ``geometry.scale``); the field is ``field``, or
    ``{what}.NAME`` when ``field`` is ``None``."""
    have = nuisance_spec(geometry)
    for n in names:
        if (is_nuisance(n) or n.startswith("geometry.")) and n not in have:
            kind = type(geometry).__name__.lower() if geometry is not None else "no object"
            raise InputError(f"{n!r} is not a nuisance parameter of a {kind}; it has {sorted(have)}", field=field or f"{what}.{n}")


def rotation_matrix(omega: Float[ArrayLike, "3"]) -> Float[Array, "3 3"]:
    """Rodrigues' rotation matrix of the axis-angle vector ``omega`` (angle ``|omega|`` in radians).

    ``R = I + a K + b K^2`` with ``K`` the cross-product matrix of ``omega``, ``a = sin t / t``,
    ``b = (1 - cos t) / t^2``, ``t = |omega|``; below ``t^2 = 1e-8`` their Taylor series (the
    exact values to float64 rounding), so ``omega = 0`` gives ``I`` with finite derivatives.
    """
    w = jnp.asarray(omega)
    t2 = jnp.sum(w * w)
    small = t2 < 1e-8
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    a = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(t)) / jnp.where(small, 1.0, t2))
    zero = jnp.zeros((), w.dtype)
    K = jnp.array([[zero, -w[2], w[1]], [w[2], zero, -w[0]], [-w[1], w[0], zero]])
    return jnp.eye(3, dtype=w.dtype) + a * K + b * (K @ K)


def apply_pose(scene: diffenv.Scene, nuisance: dict) -> diffenv.Scene:
    """``scene`` with the pose entries of ``nuisance`` applied to its object (see the module docstring)."""
    g = scene.geometry
    pose = {k: v for k, v in nuisance.items() if k.startswith("geometry.")}
    if not pose:
        return scene
    if type(g).__name__ == "Mesh":
        v = g.vertices
        c = jax.lax.stop_gradient(0.5 * (jnp.min(v, axis=0) + jnp.max(v, axis=0)))
        R = rotation_matrix(pose.get("geometry.rotation", jnp.zeros(3, v.dtype)))
        s = pose.get("geometry.scale", 1.0)
        t = pose.get("geometry.translation", jnp.zeros(3, v.dtype))
        values = {"vertices": c + s * (v - c) @ R.T + t, "vertex_normals": g.vertex_normals @ R.T}
    else:
        values = {k.split(".", 1)[1]: jnp.asarray(v) for k, v in pose.items()}  # Sphere, Torus: their own fields
    names = list(values)
    # tree_at, not the constructor: tracers are not re-validated, and the static fields stay.
    g = eqx.tree_at(lambda m: [getattr(m, n) for n in names], g, [values[n] for n in names])
    return dataclasses.replace(scene, geometry=g)


def render_planes(scene: diffenv.Scene, material, nuisance: dict | None, geometry_pass, texture):
    """The three channel planes of ``scene`` with ``material`` and ``nuisance`` applied.

    With a pose entry the geometry pass is recomputed for the posed object (``geometry_pass``
    is then ignored: it belongs to the scene's own pose); ``exposure`` multiplies each plane
    (``(3,)``: plane ``c`` by ``exposure[c]``). ``nuisance`` ``None`` or empty is
    :func:`diffenv.render_planes` as it is.
    """
    nuisance = nuisance or {}
    if any(k.startswith("geometry.") for k in nuisance):
        scene = apply_pose(scene, nuisance)
        geometry_pass = diffenv.geometry_pass(scene)
    planes = diffenv.render_planes(scene, material, geometry_pass, texture)
    if "exposure" in nuisance:
        e = jnp.broadcast_to(jnp.asarray(nuisance["exposure"]), (3,))
        planes = tuple(e[c] * p for c, p in enumerate(planes))
    return planes
