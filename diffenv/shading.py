"""The shading models of DESIGN.md section 4, evaluated per ray from a geometry pass."""

from __future__ import annotations

import jax.numpy as jnp

from ._math import safe_div, safe_normalize
from .geometry import Hits
from .materials import Fresnel, Glass, Glossy, Mirror, Skybox
from .optics import Light, fresnel_weight, phong, reflect, refract, tir_mask
from .sampling import Texture, lookup

__all__ = ["shade", "TIR_POLICIES", "EXIT_MODES"]

TIR_POLICIES = ("reflect", "black")
EXIT_MODES = ("transmit", "fresnel")


def _eta_for_side(eta, inside):
    # A ray arriving from inside sees the inverse ratio (n_inside / n_outside).
    return jnp.where(inside, safe_div(1.0, eta, fill=1.0), eta)


def _through(geometry, origin, d, eta, params, tir, max_bounces, exit_mode, rel_eps):
    """Trace a refracted ray inside a closed object to its exit; returns (outgoing direction, weight, escaped).

    At the exit the ray refracts with ``1/eta``; on TIR it reflects internally and continues,
    up to ``max_bounces`` internal reflections. ``exit_mode="fresnel"`` scales the transmitted
    light by ``1 - w`` with the same Fresnel parameters (the internally reflected part is not
    followed); ``"transmit"`` applies no weight at the exit.
    """
    t_min = rel_eps * geometry.scale
    inv_eta = safe_div(1.0, eta, fill=1.0)
    weight = jnp.ones(d.shape[:-1], d.dtype)
    out = d
    escaped = jnp.zeros(d.shape[:-1], bool)
    pos, cur = origin, d
    for _ in range(max_bounces + 1):
        h = geometry.intersect(pos, cur, t_min)
        N = -h.normal  # the ray travels outward: the facing normal is the inward one
        T = refract(cur, N, inv_eta)
        tir_here = tir_mask(cur, N, inv_eta)
        leave = h.mask & ~tir_here & ~escaped
        if exit_mode == "fresnel" and isinstance(params, Fresnel):
            w = fresnel_weight(cur, N, params.bias, params.scale, params.power)
            weight = jnp.where(leave, weight * (1.0 - w), weight)
        out = jnp.where(leave[..., None], safe_normalize(T), out)
        # A ray that finds no exit (numerically grazing) leaves unbent.
        lost = ~h.mask & ~escaped
        out = jnp.where(lost[..., None], cur, out)
        escaped = escaped | leave | lost
        pos = jnp.where(escaped[..., None], pos, h.position)
        cur = jnp.where(escaped[..., None], cur, reflect(cur, N))
    # Still trapped after max_bounces internal reflections: the TIR policy decides.
    trapped = ~escaped
    out = jnp.where(trapped[..., None], cur, out)
    if tir == "black":
        weight = jnp.where(trapped, 0.0, weight)
    return out, weight


def shade(
    params,
    tex: Texture,
    directions,
    hits: Hits,
    *,
    tir: str = "reflect",
    lights: tuple[Light, ...] = (),
    interfaces: int = 1,
    geometry=None,
    max_bounces: int = 4,
    exit_mode: str = "transmit",
    lod=None,
    rel_eps: float = 1e-5,
):
    """Colour of each ray ``(*batch, 3)`` for a material pytree (see :mod:`diffenv.materials`).

    Misses show the environment along the ray. Refraction uses the facing normal and, for rays
    arriving from inside, ``1/eta``. TIR: ``"reflect"`` takes the reflected direction's colour,
    ``"black"`` gives 0. With ``interfaces=2`` the refracted ray is traced through ``geometry``
    (a closed object) to its exit (see :func:`_through`).
    """
    I = directions
    hit = hits.mask
    N = jnp.where(hits.inside[..., None], -hits.normal, hits.normal)
    if isinstance(params, Skybox):
        return lookup(tex, I, lod)
    R = reflect(I, N)
    # One lookup serves the background (misses) and the reflection (hits).
    A = lookup(tex, jnp.where(hit[..., None], R, I), lod)
    if isinstance(params, Mirror):
        return A
    if isinstance(params, Glossy):
        ph = phong(hits.position, N, -I, lights, params.ambient, params.diffuse, params.specular, params.shininess)
        return jnp.where(hit[..., None], params.w * A + (1.0 - params.w) * ph, A)
    if not isinstance(params, (Glass, Fresnel)):
        raise TypeError(f"unknown material {type(params).__name__}")
    eta = jnp.asarray(params.eta)
    etas = [eta] if eta.ndim == 0 else [eta[c] for c in range(3)]
    channels = []
    for c, e in enumerate(etas):
        e_side = _eta_for_side(e, hits.inside)
        T = refract(I, N, e_side)
        tirm = tir_mask(I, N, e_side)
        weight = jnp.ones(hit.shape, I.dtype)
        if interfaces == 2:
            T, weight = _through(geometry, hits.position, safe_normalize(T), e_side, params, tir, max_bounces, exit_mode, rel_eps)
        col = lookup(tex, T, lod, channel=None if len(etas) == 1 else c) * weight[..., None]
        fallback = A if len(etas) == 1 else A[..., c : c + 1]
        if tir == "reflect":
            col = jnp.where(tirm[..., None], fallback, col)
        else:
            col = jnp.where(tirm[..., None], 0.0, col)
        channels.append(col)
    refr = channels[0] if len(etas) == 1 else jnp.concatenate(channels, axis=-1)
    if isinstance(params, Fresnel):
        w = fresnel_weight(I, N, params.bias, params.scale, params.power)[..., None]
        col = w * A + (1.0 - w) * refr
    else:
        col = refr
    return jnp.where(hit[..., None], col, A)
