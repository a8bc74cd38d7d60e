"""The shading models (docs/conventions.md §4), evaluated per ray from a geometry pass."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array

from .dielectric import shade_dielectric
from .geometry import Hits
from .inside import HitRays, compactable, lookup_xyz, normalize_xyz, through_xyz
from .materials import Dielectric, Fresnel, Glass, Glossy, Mirror, Skybox
from .optics import (
    Light,
    dot_xyz,
    eta_for_side,
    fresnel_from_base,
    fresnel_weight,
    phong,
    reflect,
    reflect_xyz,
    refract,
    refract_xyz,
    split_xyz,
    tir_mask,
)
from .safemath import safe_div
from .sampling import Texture, lookup, lookup_channel

__all__ = ["shade", "shade_channel", "shade_mean_image", "has_fast_path", "trace_through", "Through", "TIR_POLICIES", "EXIT_MODES"]

TIR_POLICIES = ("reflect", "black")
EXIT_MODES = ("transmit", "fresnel")


# interfaces=2: the exit trace. `trace_through` (the exit point, masks and bounce counts, for tests
# and fits) and `shade` (through `_two_interfaces`) share its component-wise core `through_xyz`.
class Through(NamedTuple):
    """What :func:`trace_through` found for each ray (all arrays share the ray batch shape).

    Attributes:
        direction: ``(*batch, 3)`` outgoing unit direction: the exit refraction for rays that
            left; the unbent direction for rays that found no exit (``lost``); the direction
            after the last internal reflection for rays still ``trapped`` (the TIR policy
            ``"reflect"`` looks the environment up along it).
        weight: ``(*batch)`` light weight: ``1 - w`` at the exit with ``exit_mode="fresnel"``,
            0 for trapped rays with ``tir="black"``, else 1.
        position: ``(*batch, 3)`` exit point for rays that left; the last surface point reached
            otherwise (the start point when no surface was reached).
        exited: ``(*batch)`` bool, refracted out of the object.
        lost: ``(*batch)`` bool, found no surface ahead (numerically grazing, or a zero direction).
        trapped: ``(*batch)`` bool, still inside after ``max_bounces`` internal reflections.
        bounces: ``(*batch)`` int32, internal (TIR) reflections met; a trapped ray has
            ``max_bounces + 1``.
        prim: ``(*batch)`` int32 primitive (triangle) index at ``position`` for meshes, -1
            elsewhere (and where no surface was reached).
    """

    direction: Array
    weight: Array
    position: Array
    exited: Array
    lost: Array
    trapped: Array
    bounces: Array
    prim: Array


def trace_through(
    geometry,
    origin,
    direction,
    eta,
    *,
    params=None,
    tir: str = "reflect",
    max_bounces: int = 4,
    exit_mode: str = "transmit",
    rel_eps: float = 1e-5,
) -> Through:
    """Trace rays that have just entered a closed object to where they leave it (``interfaces=2``).

    Args:
        geometry: a closed object (``Sphere``, ``Torus``, watertight ``Mesh``).
        origin: ``(*batch, 3)`` entry points on the surface.
        direction: ``(*batch, 3)`` unit directions of the refracted rays inside the object.
        eta: the entry ratio n_outside / n_inside (conventions.md §3.3: n_incident / n_transmitted, glass
            about 1/1.5); the exit refracts with ``1/eta``. Scalar or ``(*batch)``.
        params: the material (only a :class:`~diffenv.Fresnel` with ``exit_mode="fresnel"`` is used).
        tir: ``"reflect"`` or ``"black"``: what a ray still trapped after ``max_bounces`` gives.
        max_bounces: internal TIR reflections followed (static); the ray meets the surface at most
            ``max_bounces + 1`` times.
        exit_mode: ``"transmit"`` (no weight at the exit) or ``"fresnel"`` (scale the transmitted
            light by ``1 - w``, the lecture's weight with the facing normal at the exit; the
            internally reflected part is not followed).
        rel_eps: surface offset for the next hit, relative to ``geometry.scale``.

    Returns:
        A :class:`Through`. Differentiable (forward and reverse) in ``eta``, the params, the rays
        and the analytic geometry; the masks are piecewise constant.
    """
    inv_eta = safe_div(1.0, jnp.asarray(eta), fill=1.0)
    fresnel = (params.bias, params.scale, params.power) if exit_mode == "fresnel" and isinstance(params, Fresnel) else None
    th = through_xyz(
        geometry, split_xyz(origin), split_xyz(direction), inv_eta, fresnel=fresnel, tir=tir, max_bounces=max_bounces, rel_eps=rel_eps
    )
    return Through(jnp.stack(th.direction, -1), th.weight, jnp.stack(th.position, -1), th.exited, th.lost, th.trapped, th.bounces, th.prim)


def _two_interfaces(params, tex, I, hits, N, etas, *, geometry, tir, max_bounces, exit_mode, lod, rel_eps):
    """Per channel ``(colour, tir)`` of the refracted light with ``interfaces=2`` (before the TIR policy).

    The colour is ``(*batch, 1)`` (``(*batch, 3)`` for one scalar eta): the lookup along the exit
    direction of :func:`through_xyz`, times its weight; a ray arriving from inside has just
    left and looks up its refraction. Computed for the hit rays only (:class:`HitRays`: a miss
    gets its chunk's value or zero, never used, its colour being the environment).
    """
    fresnel = (params.bias, params.scale, params.power) if exit_mode == "fresnel" and isinstance(params, Fresnel) else None
    xs = (split_xyz(I), split_xyz(N), split_xyz(hits.position), hits.inside)
    rays = HitRays(hits.mask, xs, compact=compactable(tex, lod))
    out = []
    for c, e in enumerate(etas):
        ch = None if len(etas) == 1 else c

        def fn(x, e=e, ch=ch):
            i, n, pos, inside = x
            e_side = eta_for_side(e, inside)
            T, tirm = refract_xyz(i, n, e_side)
            th = through_xyz(
                geometry,
                pos,
                normalize_xyz(T),
                safe_div(1.0, e_side, fill=1.0),
                fresnel=fresnel,
                tir=tir,
                max_bounces=max_bounces,
                rel_eps=rel_eps,
            )
            # A ray that arrived from inside (camera inside the object) has just left it: it is
            # not traced through again.
            T = tuple(jnp.where(inside, a, b) for a, b in zip(T, th.direction, strict=True))
            weight = jnp.where(inside, 1.0, th.weight)
            return lookup_xyz(tex, T, lod, ch) * weight, tirm

        col, tirm = rays.map(fn)
        out.append((col[..., None] if ch is not None else jnp.moveaxis(col, 0, -1), tirm))
    return out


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
    (a closed object) to its exit (see :func:`trace_through`). A :class:`~diffenv.Dielectric` is shaded
    by :func:`diffenv.dielectric.shade_dielectric` (its own Fresnel weights; ``exit_mode`` unused).
    """
    I = directions
    hit = hits.mask
    N = jnp.where(hits.inside[..., None], -hits.normal, hits.normal)
    if isinstance(params, Skybox):
        return lookup(tex, I, lod)
    if isinstance(params, Dielectric):
        opts = dict(tir=tir, interfaces=interfaces, geometry=geometry, max_bounces=max_bounces, lod=lod, rel_eps=rel_eps)
        return shade_dielectric(params, tex, directions, hits, **opts)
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
    if interfaces == 2:
        opts = dict(geometry=geometry, tir=tir, max_bounces=max_bounces, exit_mode=exit_mode, lod=lod, rel_eps=rel_eps)
        refracted = _two_interfaces(params, tex, I, hits, N, etas, **opts)
    channels = []
    for c, e in enumerate(etas):
        if interfaces == 2:
            col, tirm = refracted[c]
        else:
            e_side = eta_for_side(e, hits.inside)
            T = refract(I, N, e_side)
            tirm = tir_mask(I, N, e_side)
            col = lookup(tex, T, lod, channel=None if len(etas) == 1 else c)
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


# The fast path. XLA fuses a whole shading program into one loop per output element; with
# (..., 3) vectors every element recomputes the per-pixel work of its pixel, and interleaving the
# channels of the result defeats the fusion's sharing (measured 3-5x slower at 512^2, see
# benchmarks/render_speed.py). Here vectors are kept as separate component arrays and each call
# computes the colour channel(s) ``channel`` only, so a caller can produce channel planes.
def has_fast_path(params, tex: Texture, interfaces: int = 1, lights: tuple = ()) -> bool:
    """Whether :func:`shade_channel` covers this case (one interface, nearest or bilinear, no Phong)."""
    return interfaces == 1 and tex.filter in ("nearest", "bilinear") and isinstance(params, (Skybox, Mirror, Glass, Fresnel))


def shade_channel(params, tex: Texture, directions, hits: Hits, channel, *, tir: str = "reflect"):
    """Colour channel(s) ``channel`` of :func:`shade`, for the cases of :func:`has_fast_path`.

    Args:
        params: a Skybox, Mirror, Glass, Fresnel or Dispersion pytree.
        tex: a nearest or bilinear :class:`~diffenv.sampling.Texture`.
        directions: ``(*batch, 3)`` unit primary directions; ``hits`` their first hits.
        channel: an int (returns ``(*batch)``) or an int array broadcasting against ``*batch``
            (e.g. ``arange(3)[:, None, None, None]`` gives a channel-first ``(3, *batch)``).
        tir: as in :func:`shade`.

    Equal to ``shade(...)[..., channel]`` up to float rounding (same formulas and guards:
    facing normal, ``1/eta`` from inside, GLSL refract with the zero vector at TIR, the clamped
    Fresnel weight with its overflow guard, zero directions sampling to 0).
    """
    I = split_xyz(directions)
    if isinstance(params, Skybox):
        return lookup_channel(tex, *I, channel)
    hit, inside = hits.mask, hits.inside
    sgn = jnp.where(inside, -1.0, 1.0).astype(directions.dtype)
    N = tuple(n * sgn for n in split_xyz(hits.normal))  # the facing normal (negation is exact)
    d = dot_xyz(N, I)
    R = reflect_xyz(I, N, d)
    # One lookup serves the background (misses) and the reflection (hits).
    A = lookup_channel(tex, *[jnp.where(hit, r, i) for r, i in zip(R, I, strict=True)], channel)
    if isinstance(params, Mirror):
        return A
    eta = jnp.asarray(params.eta)
    e = eta if eta.ndim == 0 else eta[jnp.asarray(channel)]
    e = eta_for_side(e, inside)
    T, tirm = refract_xyz(I, N, e, d)  # GLSL's zero vector at TIR, finite derivatives there
    col = lookup_channel(tex, *T, channel)
    col = jnp.where(tirm, A if tir == "reflect" else 0.0, col)
    if isinstance(params, Fresnel):
        w = fresnel_from_base(1.0 + d, params.bias, params.scale, params.power)
        col = w * A + (1.0 - w) * col
    return jnp.where(hit, col, A)


def shade_mean_image(params, tex: Texture, directions, hits: Hits, *, tir: str = "reflect"):
    """The fast path's ``(H, W, 3)`` image: :func:`shade_channel` of all three channels at once,
    averaged over the samples (``directions`` ``(spp, H, W, 3)``).

    Channel-first with the channel as a broadcast index: XLA computes each output element once
    (interleaving three separately computed planes instead costs ~1.5x more).
    """
    ch = jnp.arange(3, dtype=jnp.int32).reshape((3,) + (1,) * (directions.ndim - 1))
    return jnp.moveaxis(jnp.mean(shade_channel(params, tex, directions, hits, ch, tir=tir), axis=1), 0, -1)
