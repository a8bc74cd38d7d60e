"""Shared helpers for the gradient tests: finite-difference checks, tolerances, parametrize lists.

The checks follow ``jax.test_util.check_grads``: forward mode (``jax.jvp``) is compared with a
central finite difference along a few tangent directions, and reverse mode (``jax.vjp``) is
compared with the same finite difference projected on a random cotangent (``u . J v``). All
failures print the measured error, the threshold and the excess.
"""

from __future__ import annotations

import functools
import itertools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import diffenv as de
from diffenv.cubemap import face_st_to_direction

# -- parametrize lists -------------------------------------------------------------------------
FILTERS = ("nearest", "bilinear", "trilinear")
SMOOTH_FILTERS = ("bilinear", "trilinear")  # nearest has zero derivative in the directions
EDGES = ("clamp", "seamless")
DTYPES = ("float32", "float64")
RENDER_MODELS = ("skybox", "mirror", "glossy", "glass", "fresnel", "dispersion")
REFRACTING_MODELS = ("glass", "fresnel", "dispersion")
MESH_BACKENDS = ("jax", "embree")

# -- tolerances --------------------------------------------------------------------------------
# float64, central differences with step h on functions with O(1) derivatives:
#   truncation error  ~ h^2 |f'''| / 6  ~ 1e-13 (h = 1e-6, |f'''| of order 1 .. 10),
#   rounding error    ~ eps64 |f| / h  ~ 2e-16 / 1e-6 = 2e-10.
# rtol 1e-6 (atol 1e-8 for values near 0) therefore has a margin of > 1000x over the FD error
# while any wrong derivative term (an O(1) relative error) fails by orders of magnitude.
FD64 = dict(eps=1e-6, rtol=1e-6, atol=1e-8)
# Renders chain ~ 50 operations and texel-size-scaled bilinear slopes (|f''| up to ~ S^2 ~ 300
# across one texel): truncation ~ h^2 |f'''| ~ 1e-9 for h = 1e-6; rtol 1e-5 keeps a 100x margin.
FD64_RENDER = dict(eps=1e-6, rtol=1e-5, atol=1e-7)
# float32 derivatives are checked against float64 derivatives at the same (rounded) inputs, not
# against float32 finite differences (whose rounding error eps32/h ~ 1e-7/1e-3 = 1e-4 would
# swamp the check). Each float32 op rounds with relative error 6e-8; through ~ 20..50 ops and
# the cancellation in 1 - eta^2 (1 - d^2) (condition number up to ~ 1e2 at the angles sampled),
# the accumulated error stays below ~ 1e-4 relative; 1e-3 leaves a 10x margin.
F32_VS_F64 = dict(rtol=1e-3, atol=1e-4)


def dtype_of(name: str):
    return {"float32": jnp.float32, "float64": jnp.float64}[name]


# -- assertions --------------------------------------------------------------------------------
def _as_np(x):
    return np.asarray(jax.device_get(x), dtype=np.float64)


def assert_close(actual, expected, *, rtol: float, atol: float, what: str):
    """``|actual - expected| <= atol + rtol*|expected|`` elementwise, with a measured-vs-threshold message."""
    a = _as_np(actual).ravel()
    b = _as_np(expected).ravel()
    assert a.shape == b.shape, f"{what}: shapes differ {a.shape} vs {b.shape}"
    if not np.all(np.isfinite(a)):
        raise AssertionError(
            f"{what}: non-finite values in the derivative: {a[~np.isfinite(a)][:5]} at {np.flatnonzero(~np.isfinite(a))[:5]}"
        )
    if not np.all(np.isfinite(b)):
        raise AssertionError(f"{what}: non-finite reference values {b[~np.isfinite(b)][:5]} at {np.flatnonzero(~np.isfinite(b))[:5]}")
    err = np.abs(a - b)
    thr = atol + rtol * np.abs(b)
    with np.errstate(divide="ignore", invalid="ignore"):
        excess = np.where(thr > 0, err / np.where(thr > 0, thr, 1.0), np.where(err > 0, np.inf, 0.0))
    i = int(np.argmax(excess)) if excess.size else 0
    if excess.size and excess[i] > 1.0:
        raise AssertionError(
            f"{what}: measured error {err[i]:.3e} > threshold {thr[i]:.3e} (excess {excess[i]:.2f}x) at flat index {i} "
            f"(actual {a[i]:.10g}, expected {b[i]:.10g}; rtol={rtol:g}, atol={atol:g}; {int(np.sum(excess > 1))} of {a.size} entries fail)"
        )


def assert_finite(tree, what: str):
    """Every array leaf of ``tree`` is free of NaN and Inf."""
    leaves, _ = jax.tree_util.tree_flatten(tree)
    for k, leaf in enumerate(leaves):
        arr = np.asarray(jax.device_get(leaf))
        if np.issubdtype(arr.dtype, np.inexact) and not np.all(np.isfinite(arr)):
            bad = np.argwhere(~np.isfinite(arr))
            raise AssertionError(f"{what}: leaf {k} (shape {arr.shape}) has {len(bad)} non-finite value(s), first at {bad[:3].tolist()}")


def assert_zero(tree, what: str):
    leaves, _ = jax.tree_util.tree_flatten(tree)
    for k, leaf in enumerate(leaves):
        arr = _as_np(leaf)
        assert np.all(arr == 0.0), f"{what}: leaf {k} should be exactly 0, max |value| = {np.max(np.abs(arr)):.3e}"


# -- derivatives -------------------------------------------------------------------------------
# Each helper below runs as ONE jitted computation per function object and input shapes (the
# function is a static argument), so that checking many points costs one compilation.
# Compilation dominates the test time and the checked programs run for milliseconds, so XLA's
# backend optimisations are turned down (about a third less compile time); the arithmetic is
# unchanged IEEE float math either way (the tolerances above do not depend on it).
_FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def _jit(static_argnums):
    return functools.partial(jax.jit, static_argnums=static_argnums, compiler_options=_FAST_COMPILE)


def _flat_out(y):
    return ravel_pytree(y)[0]


def _tmap(fn, *trees):
    return jax.tree_util.tree_map(fn, *trees)


@_jit((0, 5))
def _derivs(f, args, tangents, cotangent, eps, fd: bool):
    """Value, VJP of a cotangent, and for a batch of tangents (leading axis): JVPs and FDs."""
    y, pull = jax.vjp(lambda *a: _flat_out(f(*a)), *args)
    pulled = pull(cotangent)

    def one(t):
        _, jv = jax.jvp(f, args, t)
        if not fd:
            return _flat_out(jv), None, None, None
        fp = _flat_out(f(*_tmap(lambda a, t: a + eps * t, args, t)))
        fm = _flat_out(f(*_tmap(lambda a, t: a - eps * t, args, t)))
        return _flat_out(jv), (fp - fm) / (2 * eps), (fp - y) / eps, (y - fm) / eps

    return y, pulled, jax.vmap(one)(tangents)


@_jit((0,))
def _call(f, args):
    return f(*args)


@_jit((0,))
def _jvp(f, args, tangents):
    return jax.jvp(f, args, tangents)


def jvp(f, args, tangents):
    """Jitted ``jax.jvp(f, args, tangents)`` (cached per function object)."""
    return _jvp(f, tuple(args), tuple(tangents))


def call(f, args):
    return _call(f, tuple(args))


def _stack_tangents(unravel, dirs, dtype):
    ts = [unravel(jnp.asarray(v, dtype)) for v in dirs]
    return _tmap(lambda *x: jnp.stack(x), *ts)


def check_grads(
    f,
    args,
    *,
    eps: float,
    rtol: float,
    atol: float,
    name: str,
    seed: int = 0,
    n_random: int = 3,
    basis: bool | tuple[int, ...] | None = None,
    argnums: tuple[int, ...] | None = None,
):
    """Check forward and reverse mode of ``f(*args)`` against central finite differences.

    Tangent directions: every coordinate axis of the inputs ``basis`` (a tuple of argument
    indices; ``True`` means ``argnums``; default ``True`` when ``argnums`` hold at most 12
    scalars), so that each parameter is checked on its own, plus ``n_random`` random unit
    directions over the inputs ``argnums`` (default all). For each direction ``v`` the JVP ``J v``
    is compared with the FD, and for a random cotangent ``u`` the VJP ``(u^T J) . v`` with
    ``u . FD``. All directions run in one compiled computation. Returns the primal output.
    """
    args = tuple(_tmap(jnp.asarray, args))
    flat, unravel = ravel_pytree(args)
    argnums = tuple(range(len(args))) if argnums is None else tuple(argnums)

    def coords(nums):
        # The flat coordinates that belong to the inputs ``nums``.
        m = ravel_pytree(tuple(_tmap(lambda a, i=i: jnp.full(a.shape, float(i in nums)), x) for i, x in enumerate(args)))[0]
        return np.flatnonzero(np.asarray(m) > 0)

    idx = coords(argnums)
    if basis is None:
        basis = idx.size <= 12
    bidx = coords(argnums if basis is True else tuple(basis)) if basis else []
    rng = np.random.default_rng(seed)
    dirs, labels = [], []
    if basis:
        for j, i in enumerate(bidx):
            v = np.zeros(flat.size)
            v[i] = 1.0
            dirs.append(v)
            labels.append(f"axis {j}")
    for k in range(n_random):
        v = np.zeros(flat.size)
        v[idx] = rng.standard_normal(idx.size)
        dirs.append(v / np.linalg.norm(v))
        labels.append(f"random direction {k}")
    u = rng.standard_normal(_out_size(f, args))
    y0, pulled, (jv, fd, _, _) = _derivs(
        f, args, _stack_tangents(unravel, dirs, flat.dtype), jnp.asarray(u, _out_dtype(f, args)), eps, True
    )
    assert_finite(pulled, f"{name}: VJP")
    ct_flat = np.asarray(ravel_pytree(pulled)[0], np.float64)
    fd = np.asarray(fd, np.float64)
    for k, (v, label) in enumerate(zip(dirs, labels, strict=True)):
        assert_close(jv[k], fd[k], rtol=rtol, atol=atol, what=f"{name}: JVP vs central FD ({label})")
        # Reverse mode: (u^T J) . v must equal u . (J v); compared with the FD, scaled by |u||FD|.
        rev = float(ct_flat @ v)
        ref = float(u @ fd[k])
        scale = float(np.linalg.norm(u) * np.linalg.norm(fd[k]))
        assert_close(rev, ref, rtol=rtol, atol=atol + rtol * scale, what=f"{name}: VJP vs central FD ({label})")
    return y0


_OUT_STRUCTS: dict = {}


def _out_struct(f, args):
    """``f``'s output leaves as shapes and dtypes: one trace per function and input structure.

    A render traced by ``eval_shape`` costs about as much as tracing it for compilation, and a
    gradient test asks for the size and the dtype at every point it checks. The cache keeps
    ``f`` alive (its key holds it), so an ``id`` is never reused for another function.
    """
    leaves, treedef = jax.tree_util.tree_flatten(args)
    key = (f, treedef, tuple(jax.typeof(x) for x in leaves))  # shape, dtype and weak type (Python scalars too)
    if key not in _OUT_STRUCTS:
        _OUT_STRUCTS[key] = jax.tree_util.tree_leaves(jax.eval_shape(f, *args))
    return _OUT_STRUCTS[key]


def _out_size(f, args):
    # Shape only (no compilation): the size of the flattened output.
    return sum(int(np.prod(x.shape)) for x in _out_struct(f, args))


def _out_dtype(f, args):
    return jnp.result_type(*_out_struct(f, args))


def one_sided_fds(f, args, tangents, eps: float, k: int = 3):
    """``(jvp, central FD, forward FD, backward FD)`` (flattened) along one tangent.

    The tangent is repeated ``k`` times (default 3, the batch that :func:`check_grads` uses with
    ``n_random=3``), so that both share one compiled computation.
    """
    args = tuple(_tmap(jnp.asarray, args))
    t = _tmap(lambda x: jnp.broadcast_to(jnp.asarray(x), (k,) + jnp.shape(x)), tuple(tangents))
    ct = jnp.zeros(_out_size(f, args), _out_dtype(f, args))
    _, _, (jv, fd, fwd, bwd) = _derivs(f, args, t, ct, eps, True)
    return tuple(np.asarray(x[0], np.float64) for x in (jv, fd, fwd, bwd))


def check_one_sided(f, args, tangents, *, eps: float, rtol: float, atol: float, name: str):
    """At a point a distance > eps from a kink, both one-sided FDs agree with the JVP (no jump hidden)."""
    jv, _, fwd, bwd = one_sided_fds(f, args, tangents, eps)
    assert_close(jv, fwd, rtol=rtol, atol=atol, what=f"{name}: JVP vs forward FD")
    assert_close(jv, bwd, rtol=rtol, atol=atol, what=f"{name}: JVP vs backward FD")


def check_f32_against_f64(f, args64, *, name: str, seed: int = 0, rtol: float | None = None, atol: float | None = None, k: int = 3):
    """Forward and reverse derivatives of ``f`` in float32 agree with float64 ones at the same inputs.

    ``args64`` are float64 pytrees; they are rounded to float32 first and the float64 reference
    is evaluated at the rounded values, so the comparison measures only float32 arithmetic.
    ``k`` random tangents (pick the ``k`` of an earlier :func:`check_grads` on the same function
    to share its compiled float64 computation).
    """
    rtol = F32_VS_F64["rtol"] if rtol is None else rtol
    atol = F32_VS_F64["atol"] if atol is None else atol
    args32 = tuple(_tmap(lambda a: jnp.asarray(a, jnp.float32), a) for a in args64)
    args64 = tuple(_tmap(lambda a: jnp.asarray(a, jnp.float64), a) for a in args32)
    flat, unravel = ravel_pytree(args64)
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((k, flat.size))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    u = rng.standard_normal(_out_size(f, args64))
    out = {}
    for dt, a in ((jnp.float32, args32), (jnp.float64, args64)):
        t = _tmap(lambda x, dt=dt: x.astype(dt), _stack_tangents(unravel, v, jnp.float64))
        # float64 with fd=True: the same compiled computation as check_grads(n_random=3) uses.
        out[dt] = _derivs(f, a, t, jnp.asarray(u, dt), 1e-6, dt == jnp.float64)
    y32, p32, (j32, *_) = out[jnp.float32]
    y64, p64, (j64, *_) = out[jnp.float64]
    assert y32.dtype == jnp.float32, f"{name}: float32 inputs gave a {y32.dtype} output"
    assert_finite((y32, j32, p32), f"{name}: float32 value/JVP/VJP")
    assert_close(y32, y64, rtol=rtol, atol=atol, what=f"{name}: float32 value vs float64")
    jscale = max(1.0, float(np.max(np.abs(np.asarray(j64)))))
    assert_close(j32, j64, rtol=rtol, atol=atol * jscale, what=f"{name}: float32 JVP vs float64 JVP")
    p64f = ravel_pytree(p64)[0]
    scale = max(1.0, float(np.max(np.abs(np.asarray(p64f))))) if flat.size else 1.0
    assert_close(ravel_pytree(p32)[0], p64f, rtol=rtol, atol=atol * scale, what=f"{name}: float32 VJP vs float64 VJP")


@_jit((0, 4))
def _finite_derivs(f, args, tangents, cotangent, jac_argnums):
    y, jv = jax.jvp(f, args, tangents)
    _, pull = jax.vjp(lambda *a: _flat_out(f(*a)), *args)
    jac = jax.jacfwd(lambda *a: _flat_out(f(*a)), argnums=jac_argnums)(*args) if jac_argnums else ()
    return y, jv, pull(cotangent), jac


class Derivs(NamedTuple):
    value: object
    jvp: object
    vjp: object
    jac: object


def all_derivatives_finite(f, args, *, name: str, seed: int = 0, jac_argnums: tuple[int, ...] | None = None) -> Derivs:
    """Value, JVP (random tangent), VJP (random cotangent) and ``jacfwd`` are free of NaN/Inf.

    A random tangent and cotangent expose any non-finite Jacobian entry (a NaN or Inf cannot
    cancel in a sum with random non-zero weights); ``jacfwd`` is also formed explicitly with
    respect to ``jac_argnums`` (default: the inputs with at most 64 scalars, to keep it cheap).
    Returns the value, the JVP, the VJP (a tuple over the inputs) and the Jacobians.
    """
    args = tuple(_tmap(jnp.asarray, args))
    if jac_argnums is None:
        jac_argnums = tuple(i for i, a in enumerate(args) if ravel_pytree(a)[0].size <= 64)
    flat, unravel = ravel_pytree(args)
    rng = np.random.default_rng(seed)
    t = unravel(jnp.asarray(rng.standard_normal(flat.size), flat.dtype))
    ct = jnp.asarray(rng.standard_normal(_out_size(f, args)), _out_dtype(f, args))
    y, jv, pulled, jac = _finite_derivs(f, args, t, ct, tuple(jac_argnums))
    assert_finite((y, jv), f"{name}: value/JVP")
    assert_finite(pulled, f"{name}: VJP")
    assert_finite(jac, f"{name}: jacfwd")
    return Derivs(y, jv, pulled, jac)


# -- inputs ------------------------------------------------------------------------------------
def unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_units(rng: np.random.Generator, n: int) -> np.ndarray:
    return unit(rng.standard_normal((n, 3)))


def smooth_function(d: np.ndarray) -> np.ndarray:
    """A smooth RGB function of a unit direction (low-order polynomials), values in about [0.1, 0.9]."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack([0.5 + 0.3 * x + 0.1 * y * z, 0.5 + 0.3 * y - 0.1 * x * z, 0.5 + 0.25 * z + 0.1 * x * y], axis=-1)


@functools.lru_cache(maxsize=8)
def _smooth_faces(size: int) -> np.ndarray:
    c = (np.arange(size) + 0.5) / size
    t, s = np.meshgrid(c, c, indexing="ij")
    d = np.stack([face_st_to_direction(np.full(s.shape, f), s, t) for f in range(6)])
    return smooth_function(unit(d))


def smooth_cubemap(size: int = 16, dtype=jnp.float64) -> de.CubeMap:
    """Cube map from a smooth function of direction at each texel centre (``CubeMap.from_faces``)."""
    return de.CubeMap.from_faces(_smooth_faces(size), dtype=dtype)


def random_cubemap(size: int, seed: int = 0, dtype=jnp.float64) -> de.CubeMap:
    return de.CubeMap.from_faces(np.random.default_rng(seed).uniform(0.0, 1.0, (6, size, size, 3)), dtype=dtype)


def cast_tree(tree, dtype):
    """Cast every floating leaf of a pytree (e.g. a Sphere or Scene) to ``dtype``."""

    def c(x):
        if eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(dtype)
        return x

    return jax.tree_util.tree_map(c, tree)


def grid(core, skip=lambda combo: False, **axes):
    """``pytest.mark.parametrize`` over every combination of ``axes`` (in order) for which ``skip``
    is false; those not in ``core`` are marked slow (each combination is one more compilation: the
    default run keeps one of each kind)."""
    out = []
    for combo in itertools.product(*axes.values()):
        if skip(combo):
            continue
        marks = () if combo in core else (pytest.mark.slow,)
        out.append(pytest.param(*combo, marks=marks, id="-".join(map(str, combo))))
    return pytest.mark.parametrize(",".join(axes), out)
