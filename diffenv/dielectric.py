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

import jax.numpy as jnp
from jaxtyping import Array, Float

from .geometry import Hits
from .inside import HitRays, chain_xyz, compactable, lookup_xyz, normalize_xyz
from .materials import Dielectric
from .optics import dot_xyz, eta_for_side, fresnel_dielectric, fresnel_dielectric_cos, reflect, reflect_xyz, refract, refract_xyz, split_xyz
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
    out = chain_xyz(
        geometry,
        tex,
        split_xyz(origin),
        split_xyz(direction),
        jnp.asarray(weight),
        inv_eta,
        tir=tir,
        max_bounces=max_bounces,
        lod=lod,
        rel_eps=rel_eps,
        channel=channel,
    )
    return out[..., None] if channel is not None else jnp.moveaxis(out, 0, -1)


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
    eta = jnp.asarray(params.eta)
    etas = [eta] if eta.ndim == 0 else [eta[c] for c in range(3)]
    if interfaces == 1:
        N = jnp.where(inside[..., None], -hits.normal, hits.normal)
        R = reflect(I, N)
        # One lookup serves the background (misses) and the reflection of every channel.
        A = lookup(tex, jnp.where(hit[..., None], R, I), lod)
        channels = []
        for c, e in enumerate(etas):
            ch = None if len(etas) == 1 else c
            e_side = eta_for_side(e, inside)
            F = fresnel_dielectric(I, N, e_side)
            # Zero at TIR, where 1 - F = 0: no transmitted term.
            T = safe_normalize(refract(I, N, e_side))
            a = A if ch is None else A[..., c : c + 1]
            channels.append(jnp.where(hit[..., None], F[..., None] * a + (1.0 - F)[..., None] * lookup(tex, T, lod, channel=ch), a))
        return channels[0] if len(etas) == 1 else jnp.concatenate(channels, axis=-1)
    # interfaces=2, on components. From outside the reflection leaves and the refraction enters;
    # from inside the refraction leaves and the reflection stays in. One lookup for what leaves
    # (and for the background of misses); the chain, for the hit rays only, for what stays.
    Iv = split_xyz(I)
    sgn = jnp.where(inside, -1.0, 1.0).astype(I.dtype)
    Nv = tuple(n * sgn for n in split_xyz(hits.normal))  # the facing normal (negation is exact)
    d = dot_xyz(Nv, Iv)
    R = reflect_xyz(Iv, Nv, d)

    def split_light(e, I_, N_, d_, R_, inside_):
        e_side = eta_for_side(e, inside_)
        F = fresnel_dielectric_cos(d_, e_side)
        T = normalize_xyz(refract_xyz(I_, N_, e_side, d_)[0])
        stay = tuple(jnp.where(inside_, r, t) for r, t in zip(R_, T, strict=True))
        return F, T, stay

    xs = (Iv, Nv, d, R, split_xyz(hits.position), inside, hit)
    rays = HitRays(hit, xs, compact=compactable(tex, lod))
    channels = []
    for c, e in enumerate(etas):
        ch = None if len(etas) == 1 else c
        F, T, _ = split_light(e, Iv, Nv, d, R, inside)
        leave_dir = tuple(jnp.where(hit, jnp.where(inside, t, r), i) for t, r, i in zip(T, R, Iv, strict=True))
        leave_w = jnp.where(hit, jnp.where(inside, 1.0 - F, F), 1.0)
        col = leave_w * lookup_xyz(tex, leave_dir, lod, ch)

        def chain(x, e=e, ch=ch):
            I_, N_, d_, R_, pos, inside_, hit_ = x
            F_, _, stay = split_light(e, I_, N_, d_, R_, inside_)
            stay_w = jnp.where(hit_, jnp.where(inside_, F_, 1.0 - F_), 0.0)
            # The chain's ratio is the one a ray inside sees: 1/eta (eta is the object's ratio).
            inv = safe_div(1.0, jnp.asarray(e), fill=1.0)
            return chain_xyz(geometry, tex, pos, stay, stay_w, inv, tir=tir, max_bounces=max_bounces, lod=lod, rel_eps=rel_eps, channel=ch)

        col = col + rays.map(chain)
        channels.append(col[..., None] if ch is not None else jnp.moveaxis(col, 0, -1))
    return channels[0] if len(etas) == 1 else jnp.concatenate(channels, axis=-1)
