"""The dielectric model: a smooth closed dielectric object weighted by the exact Fresnel reflectance (conventions.md §4.4).

At every interface the light splits by :func:`diffenv.optics.fresnel_dielectric`: ``F`` on the
reflected ray, ``1 - F`` on the transmitted one. A primary ray from outside gives
``F * env(reflected) + (1 - F) * inside``. With ``interfaces=2``, ``inside`` is a chain (not a
tree): at each of at most ``max_bounces + 1`` internal hits the exiting ray, weighted ``1 - F``,
is looked up in the environment and the internal reflection, weighted ``F``, is followed; the
weight left after the last hit takes the TIR policy. The result is the deterministic expected
value of a path tracer's smooth dielectric lit by an environment map (with no emission inside
and no absorption). With ``interfaces=1`` the transmitted ray goes straight to the environment.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .geometry import Hits
from .inside import inner_hit
from .materials import Dielectric
from .optics import eta_for_side, fresnel_dielectric, reflect, refract
from .safemath import safe_div, safe_normalize
from .sampling import Texture, lookup

__all__ = ["dielectric_chain", "shade_dielectric"]


def dielectric_chain(
    geometry,
    tex: Texture,
    origin,
    direction,
    weight,
    eta,
    *,
    tir: str = "reflect",
    max_bounces: int = 4,
    lod=None,
    rel_eps: float = 1e-5,
    channel: int | None = None,
) -> Float[Array, "*batch C"]:
    """The light carried out of a closed object by rays travelling inside it (``interfaces=2``).

    Args:
        geometry: a closed object (``Sphere``, ``Torus``, watertight ``Mesh``).
        tex: the prepared environment.
        origin: ``(*batch, 3)`` surface points the rays start from.
        direction: ``(*batch, 3)`` unit directions inside the object.
        weight: ``(*batch)`` the fraction of the pixel's light these rays carry (0 switches a ray off).
        eta: the object's n_outside / n_inside (scalar or ``(*batch)``); a ray inside meets the
            surface with the ratio ``1/eta``.
        tir: ``"reflect"``: the weight left after ``max_bounces + 1`` hits is looked up along the
            last internally reflected direction; ``"black"``: it is lost.
        max_bounces: internal reflections followed (static): each ray meets the surface at most
            ``max_bounces + 1`` times, one trace per hit shared by the exit and reflection weights.
        lod: trilinear level of detail (``None``: the footprint of the lookup directions).
        rel_eps: surface offset of each next-hit search, relative to ``geometry.scale``.
        channel: ``None`` for all channels ``(*batch, C)``, or one channel ``(*batch, 1)``.

    Returns:
        ``sum_k weight * F_0 ... F_{k-1} (1 - F_k) env(exit_k)`` plus the policy's term for the
        rest, ``(*batch, C)``. A ray that finds no surface ahead (numerically grazing) leaves
        unbent with all its remaining weight. Differentiable (forward and reverse) in ``eta``,
        the weights, the rays, the texels and the analytic geometry.
    """
    inv_eta = safe_div(1.0, jnp.asarray(eta), fill=1.0)

    def hit(w, pos, cur):
        h, N = inner_hit(geometry, pos, cur, rel_eps)
        lost = ~h.mask
        F = fresnel_dielectric(cur, N, inv_eta)
        # At TIR refract is the zero vector (looked up as 0) and 1 - F is 0: no exit term.
        T = safe_normalize(refract(cur, N, inv_eta))
        exit_dir = jnp.where(lost[..., None], cur, T)
        exit_w = jnp.where(lost, w, w * (1.0 - F))
        term = exit_w[..., None] * lookup(tex, exit_dir, lod, channel=channel)
        w = jnp.where(lost, 0.0, w * F)
        pos = jnp.where(lost[..., None], pos, h.position)
        cur = jnp.where(lost[..., None], cur, reflect(cur, N))
        return term, w, pos, cur

    # The first hit outside the loop (it fixes the shape of the sum), the other max_bounces in a
    # lax.scan: one compiled hit however many bounces are followed (an unrolled chain grows the
    # program, its compile time and its derivative's memory with max_bounces).
    out, w, pos, cur = hit(jnp.asarray(weight), origin, direction)

    def step(carry, _):
        out, w, pos, cur = carry
        term, w, pos, cur = hit(w, pos, cur)
        return (out + term, w, pos, cur), None

    if max_bounces > 0:
        (out, w, pos, cur), _ = jax.lax.scan(step, (out, w, pos, cur), None, length=max_bounces)
    if tir == "reflect":
        out = out + w[..., None] * lookup(tex, cur, lod, channel=channel)
    return out


def shade_dielectric(
    params: Dielectric,
    tex: Texture,
    directions,
    hits: Hits,
    *,
    tir: str = "reflect",
    interfaces: int = 1,
    geometry=None,
    max_bounces: int = 4,
    lod=None,
    rel_eps: float = 1e-5,
) -> Float[Array, "*batch 3"]:
    """Colour ``(*batch, 3)`` of each primary ray for the dielectric model (what :func:`diffenv.shading.shade` returns).

    Args:
        params: a :class:`~diffenv.Dielectric` (``eta`` scalar, or RGB: one path per channel).
        tex: the prepared environment.
        directions: ``(*batch, 3)`` unit primary directions; ``hits`` their first hits.
        tir: the policy for the weight still inside after ``max_bounces + 1`` internal hits
            (``interfaces=2`` only; at a single interface TIR means ``F = 1``, all reflected).
        interfaces: 1: ``F * env(reflect) + (1 - F) * env(refract)`` at the first hit; 2: the
            refracted light follows :func:`dielectric_chain` through ``geometry``.
        geometry: the closed object (``interfaces=2``).
        max_bounces, lod, rel_eps: as in :func:`dielectric_chain`.

    Misses show the environment along the ray. The facing normal is used and a ray arriving
    from inside (camera inside the object) sees ``1/eta``; with ``interfaces=2`` its primary hit
    is the first hit of the chain (``1 - F`` leaves, ``F`` reflects back inside and is followed).
    """
    I = directions
    hit, inside = hits.mask, hits.inside
    N = jnp.where(inside[..., None], -hits.normal, hits.normal)
    R = reflect(I, N)
    eta = jnp.asarray(params.eta)
    etas = [eta] if eta.ndim == 0 else [eta[c] for c in range(3)]
    # interfaces=1: one lookup serves the background (misses) and the reflection of every channel.
    A = lookup(tex, jnp.where(hit[..., None], R, I), lod) if interfaces == 1 else None
    channels = []
    for c, e in enumerate(etas):
        ch = None if len(etas) == 1 else c
        e_side = eta_for_side(e, inside)
        F = fresnel_dielectric(I, N, e_side)
        # Zero at TIR, where 1 - F = 0: no transmitted term.
        T = safe_normalize(refract(I, N, e_side))
        if interfaces == 1:
            a = A if ch is None else A[..., c : c + 1]
            col = jnp.where(hit[..., None], F[..., None] * a + (1.0 - F)[..., None] * lookup(tex, T, lod, channel=ch), a)
        else:
            # From outside the reflection leaves and the refraction enters; from inside the
            # refraction leaves and the reflection stays in. One lookup for what leaves (and
            # for the background of misses), the chain for what stays.
            leave_dir = jnp.where(hit[..., None], jnp.where(inside[..., None], T, R), I)
            leave_w = jnp.where(hit, jnp.where(inside, 1.0 - F, F), 1.0)
            stay_dir = jnp.where(inside[..., None], R, T)
            stay_w = jnp.where(hit, jnp.where(inside, F, 1.0 - F), 0.0)
            col = leave_w[..., None] * lookup(tex, leave_dir, lod, channel=ch)
            # The chain's ratio is the one a ray inside sees: 1/eta (eta is the object's ratio).
            col = col + dielectric_chain(
                geometry, tex, hits.position, stay_dir, stay_w, e, tir=tir, max_bounces=max_bounces, lod=lod, rel_eps=rel_eps, channel=ch
            )
        channels.append(col)
    return channels[0] if len(etas) == 1 else jnp.concatenate(channels, axis=-1)
