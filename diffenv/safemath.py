"""Safe elementwise math: forward values equal the plain formulas, gradients stay finite.

Every function here uses the "double where" pattern: the unsafe branch is evaluated on a
harmless substitute input wherever it would be singular, and the result is then selected, so
that neither the value nor any derivative (forward or reverse mode) can become NaN or Inf.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = ["dot", "safe_div", "safe_norm", "safe_normalize", "safe_pow", "safe_sqrt"]


def sum_last(v: Float[ArrayLike, "*batch n"], keepdims: bool = False) -> Float[Array, "*batch"]:
    """Sum over the last axis; for 3-vectors written as ``v0 + v1 + v2`` (elementwise, in that order).

    Speed, not semantics: XLA's CPU backend (jax 0.10) hands a reduction over a size-3 minor axis
    to its YNNPACK fusions, which took ~10x the elementwise sum for ray-sized batches (measured on
    2026-12-17, jax 0.10.2: a sphere's primary hits at 512x512 took 25 ms with ``jnp.sum``, 2.3 ms
    without YNNPACK; ``benchmarks/render_speed.py`` prints the geometry pass's time).
    """
    v = jnp.asarray(v)
    if v.ndim and v.shape[-1] == 3:
        out = v[..., 0] + v[..., 1] + v[..., 2]
        return out[..., None] if keepdims else out
    return jnp.sum(v, axis=-1, keepdims=keepdims)


def dot(a: Float[ArrayLike, "*batch 3"], b: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch"]:
    """Dot product over the last axis, broadcasting the leading ones."""
    return sum_last(jnp.asarray(a) * jnp.asarray(b))


def safe_sqrt(x: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch"]:
    """``sqrt(x)`` for ``x > 0`` and ``0`` for ``x <= 0``.

    The derivative is the analytic ``1/(2 sqrt(x))`` for ``x > 0`` and ``0`` for ``x <= 0``
    (where sqrt has no finite derivative), never Inf or NaN.
    """
    x = jnp.asarray(x)
    pos = x > 0
    # Substituting 1 where x <= 0 keeps sqrt's derivative 1/(2 sqrt(x)) finite in that branch.
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def safe_norm(v: Float[ArrayLike, "*batch n"]) -> Float[Array, "*batch"]:
    """Euclidean norm over the last axis with a zero gradient at the zero vector."""
    v = jnp.asarray(v)
    sq = sum_last(v * v)
    return safe_sqrt(sq)


def safe_normalize(v: Float[ArrayLike, "*batch n"]) -> Float[Array, "*batch n"]:
    """``v / |v|`` over the last axis; the zero vector maps to the zero vector with zero gradient."""
    v = jnp.asarray(v)
    sq = sum_last(v * v, keepdims=True)
    pos = sq > 0
    # 1/sqrt(1) on the zero vector: finite, and the outer where discards it.
    inv = jnp.where(pos, 1.0 / jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
    return v * inv


def safe_div(num: Float[ArrayLike, "*batch"], den: Float[ArrayLike, "*batch"], fill: float = 0.0) -> Float[Array, "*batch"]:
    """``num / den`` where ``den != 0``, else ``fill``; gradients finite everywhere."""
    num = jnp.asarray(num)
    den = jnp.asarray(den)
    nz = den != 0
    return jnp.where(nz, num / jnp.where(nz, den, 1.0), fill)


def safe_pow(x: Float[ArrayLike, "*batch"], p: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch"]:
    """``x**p`` for a base ``x >= 0`` (negative bases are treated as 0, like a clamped GLSL pow).

    At ``x = 0``: the value is ``0`` for ``p > 0`` and ``1`` for ``p = 0``; the derivative with
    respect to ``p`` is ``0`` (the limit of ``x**p ln x``), and the derivative with respect to
    ``x`` is ``0`` (finite; the analytic one is infinite for ``p < 1``). For ``x > 0`` the value
    and both derivatives are the analytic ones (``p x**(p-1)`` and ``x**p ln x``).
    """
    x = jnp.asarray(x)
    p = jnp.asarray(p)
    pos = x > 0
    xs = jnp.where(pos, x, 1.0)  # log(1) = 0: the p-derivative x**p ln x is 0 in the masked branch
    return jnp.where(pos, jnp.power(xs, p), jnp.where(p == 0, 1.0, 0.0).astype(jnp.result_type(x, p)))


def cross(a, b):
    """Cross product over the last axis."""
    return jnp.cross(jnp.asarray(a), jnp.asarray(b))


def orthonormal_basis(n: Float[ArrayLike, "*batch 3"]) -> tuple[Array, Array]:
    """Two unit vectors ``(u, v)`` such that ``(u, v, n)`` is a right-handed orthonormal frame.

    Duff et al. 2017, "Building an Orthonormal Basis, Revisited" (branchless, continuous except
    across ``n_z = 0`` with ``n_z`` changing sign). ``n`` must be unit length.
    """
    n = jnp.asarray(n)
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    sign = jnp.where(z >= 0, 1.0, -1.0)
    a = -1.0 / (sign + z)  # sign + z has magnitude >= 1 for unit n: never a division by zero
    b = x * y * a
    u = jnp.stack([1.0 + sign * x * x * a, sign * b, -sign * x], axis=-1)
    v = jnp.stack([b, sign + y * y * a, -y], axis=-1)
    return u, v
