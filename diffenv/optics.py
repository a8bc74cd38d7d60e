"""GLSL optics: reflect, refract, the lecture's empirical Fresnel weight, the exact Fresnel reflectance, and Phong.

All functions broadcast over leading dimensions; vectors are on the last axis (size 3).
Forward values are exactly the GLSL formulas (docs/conventions.md §3); derivatives are finite
everywhere and equal to the analytic ones wherever those exist.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .safemath import dot, safe_div, safe_normalize, safe_pow, safe_sqrt

__all__ = [
    "Light",
    "dot_xyz",
    "eta_for_side",
    "fresnel_dielectric",
    "fresnel_dielectric_cos",
    "fresnel_from_base",
    "fresnel_weight",
    "phong",
    "reflect",
    "refract",
    "reflect_xyz",
    "refract_xyz",
    "split_xyz",
    "tir_mask",
]


def dot_xyz(a: tuple, b: tuple):
    """Dot product of two vectors given as 3-tuples of component arrays (the component-wise paths)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def split_xyz(v: Float[ArrayLike, "*batch 3"]) -> tuple:
    """``(*batch, 3)`` vectors as the 3-tuple of their ``(*batch)`` components (the component-wise paths' form)."""
    v = jnp.asarray(v)
    return tuple(v[..., i] for i in range(3))


def reflect_xyz(I: tuple, N: tuple, d) -> tuple:
    """GLSL ``reflect`` on components, given ``d = dot(N, I)``."""
    return tuple(i - 2.0 * d * n for i, n in zip(I, N, strict=True))


def reflect(I: Float[ArrayLike, "*batch 3"], N: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    """GLSL ``reflect``: ``I - 2*dot(N, I)*N``.

    Args:
        I: incident direction (from the eye towards the surface), shape ``(*batch, 3)``.
        N: unit surface normal, shape ``(*batch, 3)``. Not normalized here (as in GLSL).

    Returns:
        The reflected direction, ``(*batch, 3)``. Unit length when ``I`` and ``N`` are.
    """
    I = jnp.asarray(I)
    N = jnp.asarray(N)
    return I - 2.0 * dot(N, I)[..., None] * N


def _refract_k(I, N, eta):
    d = dot(N, I)
    return d, 1.0 - eta * eta * (1.0 - d * d)


def refract(I: Float[ArrayLike, "*batch 3"], N: Float[ArrayLike, "*batch 3"], eta: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch 3"]:
    """GLSL ``refract``.

    ``k = 1 - eta^2 (1 - dot(N, I)^2)``; if ``k < 0`` (total internal reflection) the result is
    the zero vector, otherwise ``eta*I - (eta*dot(N, I) + sqrt(k))*N``.

    Args:
        I: unit incident direction ``(*batch, 3)``.
        N: unit normal facing the incoming ray (``dot(N, I) <= 0``), ``(*batch, 3)``.
        eta: ratio n_incident / n_transmitted (air to glass is about 1/1.5), broadcast
            against ``*batch``.

    Returns:
        The refracted direction ``(*batch, 3)``, or zeros where ``k < 0``.

    Degenerate inputs: at ``k = 0`` exactly (onset of TIR) the value is the GLSL one (with
    ``sqrt(0) = 0``) and the derivative of the sqrt term is taken as 0 (the analytic one is
    infinite there); for ``k < 0`` the value and its derivatives are 0.
    """
    I = jnp.asarray(I)
    N = jnp.asarray(N)
    eta = jnp.asarray(eta)
    d, k = _refract_k(I, N, eta)
    # safe_sqrt: k <= 0 would give sqrt's derivative 1/(2 sqrt(k)) = Inf/NaN; its double where
    # keeps every derivative finite and the outer where returns GLSL's zero vector for k < 0.
    t = eta[..., None] * I - (eta * d + safe_sqrt(k))[..., None] * N
    return jnp.where((k < 0)[..., None], jnp.zeros_like(t), t)


def tir_mask(I: Float[ArrayLike, "*batch 3"], N: Float[ArrayLike, "*batch 3"], eta: Float[ArrayLike, "*batch"]) -> Array:
    """Boolean ``(*batch)`` mask, true where ``refract(I, N, eta)`` is total internal reflection."""
    return _refract_k(jnp.asarray(I), jnp.asarray(N), jnp.asarray(eta))[1] < 0


def refract_xyz(I: tuple, N: tuple, eta, d=None) -> tuple[tuple, Array]:
    """:func:`refract` on separate components: ``I``, ``N`` are 3-tuples of ``(*batch)`` arrays.

    ``d`` is ``dot(N, I)`` when the caller has it. Returns ``(T, tir)``: the refracted direction
    as a 3-tuple (zeros at TIR) and the TIR mask (:func:`tir_mask`); same formulas and guards.
    """
    if d is None:
        d = dot_xyz(N, I)
    k = 1.0 - eta * eta * (1.0 - d * d)
    tir = k < 0
    f = eta * d + safe_sqrt(k)
    return tuple(jnp.where(tir, 0.0, eta * i - f * n) for i, n in zip(I, N, strict=True)), tir


def fresnel_weight(
    I: Float[ArrayLike, "*batch 3"],
    N: Float[ArrayLike, "*batch 3"],
    bias: Float[ArrayLike, "*batch"],
    scale: Float[ArrayLike, "*batch"],
    power: Float[ArrayLike, "*batch"],
) -> Float[Array, "*batch"]:
    """The lecture's empirical Fresnel weight (its shader code, and the Cg Tutorial ch. 7).

    ``w = clamp(bias + scale * pow(1 + dot(N, I), power), 0, 1)``; the colour is then
    ``w*reflection + (1 - w)*refraction``.

    ``1 + dot(N, I)`` lies in ``[0, 1]`` for unit vectors with ``N`` facing the ray; rounding can
    push it a hair below 0, where it is treated as 0 (GLSL's pow is undefined for negative bases).
    At normal incidence (base exactly 0) ``pow`` is 0 for ``power > 0`` with a zero derivative in
    ``power`` (the limit of ``x^p ln x``). The clamp's derivative is 0 outside ``[0, 1]`` and 1
    inside; at the kinks exactly (``w`` = 0 or 1 before clamping) it is 1 (the inner side's).
    A base above 1 (a normal facing away from the ray, such as a missed ray's placeholder normal)
    with a large power can overflow ``pow`` to ``inf``: ``w`` then takes its limit (1 for
    ``scale > 0``, 0 for ``scale < 0``, ``clamp(bias)`` for ``scale = 0``), whose derivatives in
    ``scale``, ``power`` and the directions are 0.
    """
    return fresnel_from_base(1.0 + dot(N, I), bias, scale, power)


def fresnel_from_base(base, bias, scale, power):
    """:func:`fresnel_weight` from ``base = 1 + dot(N, I)`` (shared with the renderer's fast path)."""
    bias, scale = jnp.asarray(bias), jnp.asarray(scale)
    # pow overflow (e.g. 1.6**200 in float32): scale*inf is NaN for scale = 0, and reverse mode
    # multiplies the clamp's zero cotangent by the infinite partials (0*inf = NaN). Double where:
    # such bases are replaced by 1 inside the pow, and w by its limit (constant in scale).
    big = ~jnp.isfinite(jax.lax.stop_gradient(safe_pow(base, power)))
    w = bias + scale * safe_pow(jnp.where(big, 1.0, base), power)
    w = jnp.where(big, jnp.where(scale > 0, 1.0, jnp.where(scale < 0, 0.0, bias)), w)
    # Not jnp.clip: its max/min split ties evenly, giving the derivative 1/2 at w = 0 or 1 exactly.
    # Strict comparisons keep the documented derivative 1 there (and 0 strictly outside [0, 1]).
    return jnp.where(w < 0, 0.0, jnp.where(w > 1, 1.0, w))


def eta_for_side(eta: Float[ArrayLike, "*batch"], inside) -> Float[Array, "*batch"]:
    """The ratio a ray sees at the surface: ``eta`` from outside, ``1/eta`` from inside (conventions.md §3.3).

    ``eta`` is the object's n_outside / n_inside; ``inside`` a boolean array broadcasting against
    it. ``eta = 0`` from inside gives 1 (no bending) instead of a division by zero.
    """
    eta = jnp.asarray(eta)
    return jnp.where(inside, safe_div(1.0, eta, fill=1.0), eta)


def fresnel_dielectric(
    I: Float[ArrayLike, "*batch 3"], N: Float[ArrayLike, "*batch 3"], eta: Float[ArrayLike, "*batch"]
) -> Float[Array, "*batch"]:
    """Exact unpolarised Fresnel reflectance of a smooth dielectric interface (docs/conventions.md §3.8).

    ``cos_i = -dot(N, I)``, ``cos_t^2 = 1 - eta^2 (1 - cos_i^2)``; total internal reflection
    (``cos_t^2 < 0``) gives ``F = 1``; otherwise ``F = (Rs + Rp) / 2`` with
    ``Rs = ((eta cos_i - cos_t) / (eta cos_i + cos_t))^2`` and
    ``Rp = ((cos_i - eta cos_t) / (cos_i + eta cos_t))^2``: the textbook ``(n1 cos_i - n2 cos_t) /
    (n1 cos_i + n2 cos_t)`` and ``(n2 cos_i - n1 cos_t) / (n2 cos_i + n1 cos_t)`` divided by ``n2``.
    The transmitted fraction is ``1 - F`` (no absorption).

    Args:
        I: unit incident direction ``(*batch, 3)``.
        N: unit normal facing the incoming ray (``dot(N, I) <= 0``), ``(*batch, 3)``.
        eta: ratio n_incident / n_transmitted (> 0; air to glass about 1/1.5), broadcast against
            ``*batch``. At normal incidence ``F = ((1 - n) / (1 + n))^2`` with ``n = 1/eta``.

    Returns:
        ``F`` in [0, 1], shape ``*batch`` (the broadcast of the directions' batch and ``eta``).

    Degenerate inputs: ``cos_i`` is ``|dot(N, I)|`` clipped to 1, so a normal facing away from the
    ray (a smooth mesh normal past a silhouette) gives the value of the flipped normal and
    rounding past 1 is harmless. Grazing incidence (``cos_i = 0``) gives ``F = 1``; where a
    denominator vanishes (``cos_i = 0`` with ``eta = 1``, or ``eta = 0``) ``F`` is 1 as well.
    Derivatives are finite everywhere (safe sqrt and divisions, conventions.md §3.7): at the
    onset of TIR exactly (``cos_t^2 = 0``) the derivative of ``cos_t`` is taken as 0 (the
    analytic one is infinite: ``F`` approaches 1 like ``sqrt(cos_t^2)``, so just below the
    critical angle the derivatives are large, though finite); inside TIR they are 0.
    """
    return fresnel_dielectric_cos(dot(jnp.asarray(N), jnp.asarray(I)), eta)


def fresnel_dielectric_cos(d: Float[ArrayLike, "*batch"], eta: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch"]:
    """:func:`fresnel_dielectric` from ``d = dot(N, I)`` (the component-wise paths share the dot product)."""
    eta = jnp.asarray(eta)
    c = jnp.abs(jnp.asarray(d))
    # where rather than minimum: jnp.minimum splits the derivative in half at a tie (c = 1 exactly).
    c = jnp.where(c > 1, 1.0, c)
    # (1 - c)(1 + c): no cancellation in 1 - c^2 near normal incidence.
    ct2 = 1.0 - eta * eta * ((1.0 - c) * (1.0 + c))
    tir = ct2 < 0
    # safe_sqrt: 0 with derivative 0 for ct2 <= 0 (the TIR branch below discards it anyway).
    ct = safe_sqrt(ct2)
    a = eta * c
    rs = safe_div(a - ct, a + ct, fill=1.0)
    rp = safe_div(c - eta * ct, c + eta * ct, fill=1.0)
    F = 0.5 * (rs * rs + rp * rp)
    return jnp.where(tir, 1.0, F)


class Light(eqx.Module):
    """A point or directional light for the Phong model.

    Attributes:
        vector: position (``kind="point"``) or direction the light travels *from* towards the
            scene is ``-vector``: for ``kind="directional"``, ``vector`` points from the scene
            towards the light. Shape ``(3,)``.
        color: RGB intensity ``(3,)``.
        kind: ``"point"`` or ``"directional"`` (static).
    """

    vector: Float[Array, "3"]
    color: Float[Array, "3"]
    kind: str = eqx.field(static=True, default="directional")

    def __init__(self, vector, color=(1.0, 1.0, 1.0), kind: str = "directional"):
        self.vector = jnp.asarray(vector, dtype=float)
        self.color = jnp.broadcast_to(jnp.asarray(color, dtype=float), (3,))
        self.kind = kind

    def __check_init__(self):
        if self.kind not in ("point", "directional"):
            raise ValueError(f"Light.kind must be 'point' or 'directional', got {self.kind!r}")
        if self.vector.shape != (3,):
            raise ValueError(f"Light.vector must have shape (3,), got {self.vector.shape}")

    def direction_from(self, position: Float[Array, "*batch 3"]) -> Float[Array, "*batch 3"]:
        """Unit direction from ``position`` towards the light (zero if the light is at ``position``)."""
        if self.kind == "point":
            return safe_normalize(self.vector - position)
        return jnp.broadcast_to(safe_normalize(self.vector), jnp.shape(position))


def phong(
    position: Float[ArrayLike, "*batch 3"],
    N: Float[ArrayLike, "*batch 3"],
    V: Float[ArrayLike, "*batch 3"],
    lights: tuple[Light, ...] | list[Light],
    ambient: Float[ArrayLike, "3"],
    diffuse: Float[ArrayLike, "3"],
    specular: Float[ArrayLike, "3"],
    shininess: Float[ArrayLike, ""],
) -> Float[Array, "*batch 3"]:
    """Phong shading: ``ambient + sum_lights color * (diffuse*max(N.L, 0) + specular*max(R.V, 0)^shininess)``.

    Args:
        position: surface points ``(*batch, 3)`` (used by point lights).
        N: unit normals facing the viewer ``(*batch, 3)``.
        V: unit directions from the surface towards the eye ``(*batch, 3)``.
        lights: sequence of :class:`Light`.
        ambient, diffuse, specular: RGB coefficients (or scalars), broadcast to 3.
        shininess: specular exponent (> 0).

    ``R = reflect(-L, N)``. The specular term is only lit where ``N.L > 0`` (no highlights from
    lights behind the surface). ``max(R.V, 0)^shininess`` uses the safe pow, so a zero base
    gives 0 with finite derivatives.
    """
    position = jnp.asarray(position)
    N = jnp.asarray(N)
    V = jnp.asarray(V)
    color = jnp.broadcast_to(jnp.asarray(ambient), position.shape[:-1] + (3,)).astype(position.dtype)
    for light in lights:
        L = light.direction_from(position)
        ndl = dot(N, L)
        R = reflect(-L, N)
        spec = jnp.where(ndl > 0, safe_pow(jnp.maximum(dot(R, V), 0.0), shininess), 0.0)
        lit = jnp.asarray(diffuse) * jnp.maximum(ndl, 0.0)[..., None] + jnp.asarray(specular) * spec[..., None]
        color = color + light.color * lit
    return color
