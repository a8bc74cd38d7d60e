"""Rays inside a closed object: the next-hit search and the internal paths of the two-interface models (conventions.md §4.2, §4.4).

The internal paths work on vectors given as 3-tuples of component arrays (``xyz`` form). XLA
fuses each component's arithmetic into loops over the rays; with ``(..., 3)`` arrays a fused loop
over the three components recomputes each ray's shared work (dot products, square roots,
intersections) once per component, bounce after bounce. :func:`through_xyz` (behind :func:`diffenv.shading.trace_through`) and
:func:`chain_xyz` (behind :func:`diffenv.dielectric.dielectric_chain`) are the one implementation
of each path; the public functions stack their results.

:class:`HitRays` runs such a path on the rays that hit the object only: they are gathered to the
front of the batch and processed in chunks, a chunk holding no hit ray is skipped (``lax.cond``),
and the results are scattered back. A miss's value is whatever its chunk gave (zero in a skipped
chunk): the colour of a miss never uses it. Under ``vmap`` over images (a batched mask) the
condition is batched and becomes a select: every chunk runs, the result is the same.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array

from .geometry import Hits
from .optics import dot_xyz, fresnel_dielectric_cos, fresnel_from_base, reflect_xyz, refract_xyz, split_xyz
from .sampling import lookup, lookup_channel

__all__ = [
    "CHUNK_RAYS",
    "HitRays",
    "compactable",
    "ThroughXYZ",
    "chain_xyz",
    "inner_hit",
    "inner_hit_xyz",
    "lookup_xyz",
    "normalize_xyz",
    "through_xyz",
]

# Rays per chunk of HitRays, and at most MAX_CHUNKS chunks (a larger batch gets larger chunks: at
# 512^2 rays a chunk holds 16384, so the skip works in sixteenths of the batch): small enough that
# the skipped chunks save most of the misses' work, large enough that each chunk's loops stay long.
CHUNK_RAYS = 4096
MAX_CHUNKS = 16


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
        lies ahead (``hits.mask`` false) ``N`` is the placeholder ``(0, 0, -1)``.
        :func:`inner_hit_xyz` is the same search on components (what the internal paths use).
    """
    h = geometry.intersect(origin, direction, rel_eps * geometry.scale)
    return h, -h.normal


def _stack(v: tuple) -> Array:
    return jnp.stack(jnp.broadcast_arrays(*v), axis=-1)


def inner_hit_xyz(geometry, origin: tuple, direction: tuple, rel_eps: float = 1e-5) -> tuple:
    """:func:`inner_hit` on components: ``(mask, position, N, prim)``.

    ``position`` (the origin where missed) and the inward normal ``N`` (``(0, 0, -1)`` where
    missed) are 3-tuples; ``prim`` is the primitive index, or ``None`` for an analytic object
    (no primitives). A geometry with an ``intersect_xyz`` method (the sphere) is searched on the
    components; any other one through its ``intersect`` on stacked vectors.
    """
    t_min = rel_eps * geometry.scale
    if hasattr(geometry, "intersect_xyz"):
        mask, _, pos, n = geometry.intersect_xyz(origin, direction, t_min)
        prim = None
    else:
        h = geometry.intersect(_stack(origin), _stack(direction), t_min)
        mask, prim = h.mask, h.prim
        pos, n = split_xyz(h.position), split_xyz(h.normal)
    return mask, pos, tuple(-x for x in n), prim


def normalize_xyz(v: tuple) -> tuple:
    """:func:`diffenv.safemath.safe_normalize` on components (the zero vector stays zero, zero gradient)."""
    sq = dot_xyz(v, v)
    pos = sq > 0
    inv = jnp.where(pos, 1.0 / jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
    return tuple(x * inv for x in v)


def lookup_xyz(tex, d: tuple, lod, channel: int | None) -> Array:
    """:func:`diffenv.sampling.lookup` along a component direction: ``(*batch)`` for one channel,
    channel-first ``(C, *batch)`` for ``channel=None``."""
    if channel is not None and tex.filter != "trilinear":
        return lookup_channel(tex, *jnp.broadcast_arrays(*d), channel)
    out = lookup(tex, _stack(d), lod, channel=channel)
    return out[..., 0] if channel is not None else jnp.moveaxis(out, -1, 0)


def _where3(c, a: tuple, b: tuple) -> tuple:
    return tuple(jnp.where(c, x, y) for x, y in zip(a, b, strict=True))


class ThroughXYZ(NamedTuple):
    """:class:`diffenv.shading.Through` with the vectors as 3-tuples (same meanings)."""

    direction: tuple
    weight: Array
    position: tuple
    exited: Array
    lost: Array
    trapped: Array
    bounces: Array
    prim: Array


def through_xyz(
    geometry, origin: tuple, direction: tuple, inv_eta, *, fresnel=None, tir: str = "reflect", max_bounces: int = 4, rel_eps: float = 1e-5
) -> ThroughXYZ:
    """The path of :func:`diffenv.shading.trace_through` on components (its one implementation).

    ``inv_eta`` is the exit ratio (the reciprocal of the entry ratio); ``fresnel`` is
    ``(bias, scale, power)`` to weight each exit by ``1 - w`` (``exit_mode="fresnel"``), or ``None``.
    A hit after the first is searched only while some ray is still inside (``lax.cond`` on
    the whole batch; a pass in which every ray has finished changes nothing).
    """
    batch = jnp.broadcast_shapes(*(jnp.shape(x) for x in (*origin, *direction)), jnp.shape(inv_eta))
    dtype = jnp.result_type(*origin, *direction)  # one dtype for the loop's carry (no silent downcast)
    origin = tuple(jnp.broadcast_to(x, batch).astype(dtype) for x in origin)
    direction = tuple(jnp.broadcast_to(x, batch).astype(dtype) for x in direction)
    no = jnp.zeros(batch, bool)
    # State: out, weight, exit_pos, exited, lost, bounces, prim, pos, cur.
    state = (
        direction,
        jnp.ones(batch, dtype),
        origin,
        no,
        no,
        jnp.zeros(batch, jnp.int32),
        jnp.full(batch, -1, jnp.int32),
        origin,
        direction,
    )

    def step(s):
        out, weight, exit_pos, exited, lost, bounces, prim, pos, cur = s
        done = exited | lost
        mask, hpos, N, hprim = inner_hit_xyz(geometry, pos, cur, rel_eps)
        d = dot_xyz(N, cur)
        T, tir_here = refract_xyz(cur, N, inv_eta, d)
        leave = mask & ~tir_here & ~done
        bounce = mask & tir_here & ~done
        # A ray that finds no exit (numerically grazing, or a zero direction) leaves unbent.
        lost_here = ~mask & ~done
        if fresnel is not None:
            w = fresnel_from_base(1.0 + d, *fresnel)
            weight = jnp.where(leave, weight * (1.0 - w), weight)
        out = _where3(lost_here, cur, _where3(leave, normalize_xyz(T), out))
        exit_pos = _where3(leave, hpos, exit_pos)
        if hprim is not None:
            prim = jnp.where(leave | bounce, hprim, prim)
        # Trapped rays reflect internally and continue from the hit; finished rays stay put.
        pos = _where3(bounce, hpos, pos)
        cur = _where3(bounce, reflect_xyz(cur, N, d), cur)
        return out, weight, exit_pos, exited | leave, lost | lost_here, bounces + bounce.astype(jnp.int32), prim, pos, cur

    # The first hit outside the loop, the others in a lax.scan: one compiled hit however many
    # bounces are followed (an unrolled loop grows the program, its compile time and its
    # derivative's memory with max_bounces). A pass after the first runs only while some ray is
    # still inside (lax.cond on the whole batch; a pass in which every ray has finished changes
    # nothing).
    state = step(state)

    def scan_step(s, _):
        return jax.lax.cond(jnp.any(~(s[3] | s[4])), step, lambda s: s, s), None

    if max_bounces > 0:
        state, _ = jax.lax.scan(scan_step, state, None, length=max_bounces)
    out, weight, exit_pos, exited, lost, bounces, prim, pos, cur = state
    # Still trapped after max_bounces internal reflections: the TIR policy decides.
    trapped = ~(exited | lost)
    out = _where3(trapped, cur, out)
    exit_pos = _where3(trapped, pos, exit_pos)
    if tir == "black":
        weight = jnp.where(trapped, 0.0, weight)
    return ThroughXYZ(out, weight, exit_pos, exited, lost, trapped, bounces, prim)


def chain_xyz(
    geometry, tex, origin: tuple, direction: tuple, weight, inv_eta, *, tir: str, max_bounces: int, lod, rel_eps: float, channel
) -> Array:
    """The chain of :func:`diffenv.dielectric.dielectric_chain` on components (its one implementation).

    ``inv_eta`` is the ratio a ray inside meets (``1/eta``). Returns ``(*batch)`` for one channel,
    channel-first ``(C, *batch)`` for ``channel=None``.
    """

    def hit(w, pos, cur):
        mask, hpos, N, _ = inner_hit_xyz(geometry, pos, cur, rel_eps)
        lost = ~mask
        d = dot_xyz(N, cur)
        F = fresnel_dielectric_cos(d, inv_eta)
        # At TIR refract is the zero vector (looked up as 0) and 1 - F is 0: no exit term.
        T, _ = refract_xyz(cur, N, inv_eta, d)
        exit_dir = _where3(lost, cur, normalize_xyz(T))
        exit_w = jnp.where(lost, w, w * (1.0 - F))
        term = exit_w * lookup_xyz(tex, exit_dir, lod, channel)
        w = jnp.where(lost, 0.0, w * F)
        return term, w, _where3(lost, pos, hpos), _where3(lost, cur, reflect_xyz(cur, N, d))

    # The first hit outside the loop (it fixes the shape of the sum), the other max_bounces in a
    # lax.scan: one compiled hit however many bounces are followed (an unrolled chain grows the
    # program, its compile time and its derivative's memory with max_bounces).
    out, w, pos, cur = hit(weight, origin, direction)

    def step(carry, _):
        out, w, pos, cur = carry
        term, w, pos, cur = hit(w, pos, cur)
        return (out + term, w, pos, cur), None

    if max_bounces > 0:
        (out, w, pos, cur), _ = jax.lax.scan(step, (out, w, pos, cur), None, length=max_bounces)
    if tir == "reflect":
        out = out + w * lookup_xyz(tex, cur, lod, channel)
    return out


def compactable(tex, lod) -> bool:
    """Whether the internal paths may run on the hit rays only (:class:`HitRays`' ``compact``):
    not with the trilinear filter's footprint level of detail (``lod=None``: it needs each ray's
    neighbours) nor with a per-ray ``lod`` array (it has the batch's shape, not a chunk's)."""
    if lod is None:
        return tex.filter != "trilinear"
    return jnp.ndim(lod) == 0


class HitRays:
    """The rays of a batch where ``mask`` holds, for paths that only they need (the internal ones).

    ``HitRays(mask, xs, compact)`` takes ``xs``, a pytree of arrays whose leading axes are
    ``mask.shape``. :meth:`map` ``(fn)`` returns ``fn(xs)`` where ``mask`` holds (``fn`` maps a
    pytree like ``xs`` with any leading batch shape to a pytree of arrays whose last axes are that
    batch shape: planes ``(*batch)`` or channel-first colours ``(C, *batch)``). Elsewhere the value
    is either ``fn``'s or zero (``False``): a caller either ignores it there or passes the mask
    in ``xs`` so that ``fn`` gives zero itself.

    With ``compact`` the selected rays are gathered to the front of the batch (a stable partition)
    and ``fn`` runs on chunks of about :data:`CHUNK_RAYS` rays in a ``lax.scan``; a chunk past the
    selected rays is skipped (``lax.cond``), and the results are gathered back. Without it
    ``fn`` runs on ``xs`` as given (what the trilinear filter's ray footprint needs: the
    neighbours of each ray), its values kept where ``mask`` is false as well.
    Differentiable (forward and reverse) in ``xs`` and whatever ``fn`` closes over; the
    partition is piecewise constant.
    """

    def __init__(self, mask, xs, compact: bool = True, chunk_rays: int | None = None):
        # An empty batch has nothing to gather: fn runs on it as it is.
        self.xs, self.compact = xs, compact and mask.size > 0
        if not self.compact:
            return
        self.shape = mask.shape
        n = int(mask.size)
        size = max(1, chunk_rays or CHUNK_RAYS)
        self.chunks = max(1, min(MAX_CHUNKS, -(-n // size)))
        self.size = -(-n // self.chunks)
        m = mask.reshape(-1)
        csum = jnp.cumsum(m.astype(jnp.int32))
        self.count = csum[-1]
        idx = jnp.arange(m.size, dtype=jnp.int32)
        # Slot of each ray: the selected ones first, both parts in ray order.
        self.slot = jnp.where(m, csum - 1, self.count + idx - csum)
        # Ray at each slot; the padding slots (past n) repeat ray 0 and are never read back.
        order = jnp.zeros(self.chunks * self.size, jnp.int32).at[self.slot].set(idx)
        # The inputs in chunks, gathered once for every map (a caller maps one path per channel).
        self.chunked = jax.tree.map(lambda x: self._gather(x, order), xs)

    def _gather(self, x, order):
        rest = x.shape[len(self.shape) :]
        flat = jnp.broadcast_to(x, self.shape + rest).reshape((-1,) + rest)
        return flat[order].reshape((self.chunks, self.size) + rest)

    def _scatter(self, y):
        # y: (chunks, *lead, size), the chunks' outputs -> (*lead, *batch).
        y = jnp.moveaxis(y, 0, -2)
        flat = y.reshape(y.shape[:-2] + (-1,))
        return flat[..., self.slot].reshape(y.shape[:-2] + self.shape)

    def map(self, fn):
        """``fn`` on the selected rays (see the class docstring for the others)."""
        if not self.compact:
            return fn(self.xs)
        xs = self.chunked
        one = jax.tree.map(lambda x: x[0], xs)
        # fn is traced once, for one chunk; the output structure and the scan's branch replay
        # that trace (tracing fn again would cost as much as the first time).
        conv, consts = jax.closure_convert(fn, one)
        struct = jax.eval_shape(conv, one, *consts)

        def run(x, consts):
            return conv(x, *consts)

        def zeros(x, consts):
            return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), struct)

        def body(_, kx):
            k, x = kx
            return None, jax.lax.cond(k * self.size < self.count, run, zeros, x, consts)

        _, ys = jax.lax.scan(body, None, (jnp.arange(self.chunks, dtype=jnp.int32), xs))
        return jax.tree.map(self._scatter, ys)
