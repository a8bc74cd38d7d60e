"""Analytic ring torus (the lecture's donut): a robust quartic root search, then a differentiable polish."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..errors import InputError
from ..safemath import dot, orthonormal_basis, safe_div, safe_normalize, safe_sqrt
from .checks import concrete_direction, concrete_positive, concrete_vec3
from .hits import Hits

__all__ = ["Torus"]


def _horner(coeffs, t):
    out = jnp.zeros_like(t) + coeffs[0]
    for c in coeffs[1:]:
        out = out * t + c
    return out


def _bisect(coeffs, a, b, iters):
    """Root of a polynomial that is monotone on ``[a, b]``; returns (root, has_root)."""
    fa = _horner(coeffs, a)
    fb = _horner(coeffs, b)
    has = (fa <= 0) != (fb <= 0)
    rising = fb > fa

    def body(_, ab):
        lo, hi = ab
        mid = 0.5 * (lo + hi)
        fm = _horner(coeffs, mid)
        go_right = (fm <= 0) == rising  # the root lies right of mid
        return jnp.where(go_right, mid, lo), jnp.where(go_right, hi, mid)

    lo, hi = jax.lax.fori_loop(0, iters, body, (a, b))
    return 0.5 * (lo + hi), has


class Torus(eqx.Module):
    """A ring torus around ``axis`` through ``center``: tube radius ``minor`` at distance ``major``.

    ``major > minor`` (a ring torus: no self-intersection), both in ``[1e-6, 1e6]``, and
    ``|center_i| <= 1e6`` (:mod:`diffenv.limits`); ``axis`` may have any non-zero finite length.
    A closed object.

    Intersection (outside or inside): the ray is clipped to the bounding sphere, the quartic in
    the ray parameter is split into monotone pieces at the roots of its derivative (found from
    the cubic's own monotone pieces, whose breakpoints are the analytic roots of the quadratic),
    each piece is bisected, and the first root is kept. The root found without gradients is then
    polished by one Newton step on the exact signed distance, which carries the implicit-function
    derivative ``dt/dθ = -(∂F/∂θ)/(∂F/∂t)`` with respect to the torus parameters and the rays.
    Normals are exact: ``(p - major * radial)/minor``. Grazing rays (``∂F/∂t = 0``) keep the
    unpolished root and zero derivative in ``t``.
    """

    center: Float[Array, "3"]
    axis: Float[Array, "3"]
    major: Float[Array, ""]
    minor: Float[Array, ""]
    closed = True

    def __init__(self, center=(0.0, 0.0, 0.0), axis=(0.0, 1.0, 0.0), major=1.0, minor=0.4):
        # Checked before the conversion: 1e308 would become inf in float32 and hide the value given.
        concrete_vec3(center, "torus.center")
        a = concrete_direction(axis, "torus.axis")
        concrete_positive(major, "torus.major")
        concrete_positive(minor, "torus.minor")
        try:
            big, small = float(major), float(minor)
        except (TypeError, jax.errors.ConcretizationTypeError):  # tracers inside jit: not checked
            pass
        else:
            if small >= big:
                raise InputError(f"must be smaller than major ({big}), got {small}", field="torus.minor")
        self.center = jnp.asarray(center, dtype=float)
        self.axis = jnp.asarray(a, dtype=float)
        self.major = jnp.asarray(major, dtype=float)
        self.minor = jnp.asarray(minor, dtype=float)

    @property
    def scale(self):
        return self.major + self.minor

    def _local(self, x):
        u, v = orthonormal_basis(self.axis)
        return jnp.stack([dot(x, u), dot(x, v), dot(x, self.axis)], axis=-1)

    def sdf(self, p: Float[Array, "*batch 3"]) -> Float[Array, "*batch"]:
        """Signed distance to the surface (negative inside the tube)."""
        q = self._local(p - self.center)
        rho = safe_sqrt(q[..., 0] ** 2 + q[..., 1] ** 2)
        return safe_sqrt((rho - self.major) ** 2 + q[..., 2] ** 2) - self.minor

    def normal_at(self, p: Float[Array, "*batch 3"]) -> Float[Array, "*batch 3"]:
        """Exact outward unit normal at (or near) the surface."""
        rel = p - self.center
        along = dot(rel, self.axis)[..., None] * self.axis
        radial = safe_normalize(rel - along)
        return safe_normalize(rel - self.major * radial)

    def intersect(self, origins, directions, t_min=0.0) -> Hits:
        """First hit with ``t > t_min`` along unit ``directions`` (see the class docstring)."""
        dtype = jnp.result_type(origins, directions)
        iters = 56 if dtype == jnp.float64 else 28
        L = jax.lax.stop_gradient(self.major + self.minor)
        R = jax.lax.stop_gradient(self.major) / L
        r = jax.lax.stop_gradient(self.minor) / L
        o = jax.lax.stop_gradient(self._local(origins - self.center)) / L
        d = jax.lax.stop_gradient(self._local(directions))
        tmin = jnp.asarray(t_min, dtype) / L
        # Bounding sphere of radius R + r = 1 in normalized units, padded by 1e-3: the unpadded
        # sphere touches the torus along its outer equator, so a ray entering there (every ray in
        # the equatorial plane) started its search on the surface (quartic = 0, no sign change)
        # and missed that first root.
        b = dot(o, d)
        perp = o - b[..., None] * d
        disc = (1.0 + 1e-3) ** 2 - dot(perp, perp)
        sq = safe_sqrt(disc)
        ta = jnp.maximum(-b - sq, tmin)
        tb = -b + sq
        live = (disc > 0) & (tb > ta)
        ta = jnp.where(live, ta, 0.0)
        span = jnp.where(live, tb - ta, 1.0)
        # Quartic in tau = t - ta (shifting keeps the coefficients small and the root well scaled).
        p0 = o + ta[..., None] * d
        m = dot(p0, p0)
        n = dot(p0, d)
        k = m + R * R - r * r
        dxy = d[..., 0] ** 2 + d[..., 1] ** 2
        pdxy = p0[..., 0] * d[..., 0] + p0[..., 1] * d[..., 1]
        pxy = p0[..., 0] ** 2 + p0[..., 1] ** 2
        one = jnp.ones_like(m)
        c4 = (one, 4 * n, 4 * n * n + 2 * k - 4 * R * R * dxy, 4 * n * k - 8 * R * R * pdxy, k * k - 4 * R * R * pxy)
        c3 = (4 * one, 3 * c4[1], 2 * c4[2], c4[3])
        # Quadratic c3' = 12 tau^2 + 6 c3 tau + 2 c2: analytic breakpoints of the cubic.
        qd = 36 * c4[1] ** 2 - 96 * c4[2]
        qs = safe_sqrt(qd)
        q1 = jnp.clip((-6 * c4[1] - qs) / 24, 0.0, span)
        q2 = jnp.clip((-6 * c4[1] + qs) / 24, 0.0, span)
        zero = jnp.zeros_like(span)
        cb = [zero, q1, q2, span]
        crit = []
        for i in range(3):
            root, has = _bisect(c3, cb[i], cb[i + 1], iters)
            crit.append(jnp.where(has, root, cb[i + 1]))
        qb = [zero] + crit + [span]
        t_hit = jnp.full_like(span, jnp.inf)
        found = jnp.zeros(span.shape, bool)
        for i in range(4):
            root, has = _bisect(c4, qb[i], qb[i + 1], iters)
            take = has & ~found
            t_hit = jnp.where(take, root, t_hit)
            found = found | has
        mask = live & found
        t0 = jax.lax.stop_gradient(jnp.where(mask, (t_hit + ta) * L, 0.0))
        # Differentiable re-attachment: one Newton step on the signed distance F(o + t d).
        p = origins + t0[..., None] * directions
        F = self.sdf(p)
        dFdt = jax.lax.stop_gradient(dot(self.normal_at(p), directions))
        t = t0 - safe_div(F, dFdt)
        nrm = self.normal_at(origins + jnp.where(mask, t, 0.0)[..., None] * directions)
        return Hits.build(mask, t, origins, directions, nrm)
