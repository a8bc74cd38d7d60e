"""Normal equations accumulated view by view, and Levenberg-Marquardt over them (an optimistix minimiser).

For a fit over many views the Jacobian of every residual (``64 views x 256^2 pixels x 3
channels x 6 parameters`` is 600 MB in float64, before the solver's QR copies) need not exist at
once: Gauss-Newton and Levenberg-Marquardt only need

    cost = 0.5 * sum r^2,    g = J^T r,    H = J^T J        (p x p)

and each view adds its own terms. :func:`normal_equations` computes a view's residual planes
and forward-mode Jacobian (``p`` tangents), folds them into ``(cost, g, H)`` and moves on:
memory is one view's Jacobian, time grows linearly with the views. Views that share their
structure (camera size, model, geometry type, ...) are stacked and scanned (``lax.scan``: the
compiled program does not grow with the view count); with several JAX devices the stacked views
are split across them with ``jax.shard_map`` and the terms summed with ``psum``.

:class:`NormalLM` is an optimistix minimiser that takes ``(cost, (g, H))`` from the function it
minimises: optimistix's own damped-Newton descent and classical trust region (the pieces of
``optx.LevenbergMarquardt``) on ``H + lambda I``. A boolean mask freezes parameters (their rows
of ``g`` and ``H`` are zeroed, ``H`` gets 1 on their diagonal), so one compiled solve serves the
Fresnel-only stage and the joint stage of the global strategy. Its step uses only optimistix's
public API, plus two small documented equivalents of optimistix internals
(:func:`cauchy_converged`, :func:`filter_cond`), so that a change inside optimistix shows at import
or in the tests rather than at a solver's first step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jax.sharding import PartitionSpec as P
from jaxtyping import Array, ArrayLike, Bool, Float, PyTree

import diffenv
from diffenv import InputError

from .kernelterms import kernel_terms as _kernel_terms
from .nuisance import render_planes
from .params import flat_indices
from .problem import Problem
from .report import NULL_TOL

__all__ = [
    "NormalLM",
    "Views",
    "cauchy_converged",
    "check_solver_for_normal",
    "filter_cond",
    "gauss_newton_within",
    "masked",
    "normal_equations",
    "stack_views",
    "sum_over_views",
    "view_terms",
]


class Views(eqx.Module):
    """The views of a :class:`~fitting.problem.Problem`, grouped for scanning.

    Attributes:
        groups: tuple of ``(batched, shared)``: per group of same-structure views, the stacked
            leaves (leading axis ``counts[i]``, padded to a multiple of the device count with
            zero-weight copies) and the leaves shared by every view of the group.
        counts: the (padded) number of views in each group (static).
        devices: number of devices the groups are split over (1: a plain scan).
    """

    groups: tuple
    counts: tuple = eqx.field(static=True)
    devices: int = eqx.field(static=True, default=1)


def _items(problem):
    return [
        (s, (gp, problem.texture(i), t, w))
        for i, (s, gp, t, w) in enumerate(zip(problem.scenes, problem.passes, problem.targets, problem.weights, strict=True))
    ]


def _signature(item):
    leaves, treedef = jax.tree.flatten(item)
    return treedef, tuple((tuple(np.shape(x)), str(jnp.result_type(x))) if eqx.is_array_like(x) else (type(x),) for x in leaves)


def stack_views(problem: Problem, devices: int = 1) -> Views:
    """Group the problem's views by structure and stack each group (see :class:`Views`).

    ``devices > 1`` pads each group to a multiple of ``devices`` with copies of its last view
    whose weights are 0 (they add nothing to the normal equations).
    """
    from diffenv.parallel import split_views

    groups: dict = {}
    for item in _items(problem):
        groups.setdefault(_signature(item), []).append(item)
    out = []
    for items in groups.values():
        pad = -len(items) % devices
        if pad:
            s, (gp, tex, t, w) = items[-1]
            items = items + [(s, (gp, tex, t, jnp.zeros_like(w)))] * pad
        batched, shared = split_views(items)
        out.append(((batched, shared), len(items)))
    return Views(tuple(g for g, _ in out), tuple(n for _, n in out), devices)


def view_terms(
    material_fn: Callable[[dict], Any], u: Float[Array, " p"], view: tuple, per_channel_eta: bool = False
) -> tuple[Float[Array, ""], Float[Array, " p"], Float[Array, "p p"]]:
    """``(cost, g, H)`` of one view at the flat unconstrained point ``u`` ``(p,)``.

    ``view`` is ``(scene, (pass, texture, target, weight), unravel)``: a view as
    :func:`sum_over_views` passes it, plus the ``unravel`` of ``jax.flatten_util.ravel_pytree(z)``.
    ``material_fn`` takes the parameter dict ``z`` (``u`` is ``ravel_pytree(z)``, keys sorted) and
    returns the material, or ``(material, nuisance)`` with the exposure and pose of
    :mod:`fitting.nuisance` (a pose recomputes the view's geometry pass).
    All tangents go forward at once, the primal shared. With ``per_channel_eta`` (dispersion or a
    dielectric with a free RGB ``eta``: channel ``c`` depends only on ``eta[c]``) the three eta
    entries are one tangent, whose derivative in plane ``c`` is plane ``c``'s eta column (``p - 2``
    tangents instead of ``p``). Measured on one 256x256 dispersion view (float32, one interface):
    26.5-27.4 ms and 3.1-3.2 s of compilation, against 30.2-31.1 ms and 3.4-3.5 s for the blocks
    formerly used with one interface (a tangent per channel through that channel's refraction
    only, the others with ``eta`` constant), same ``g`` and ``H``; with two interfaces the blocks
    cost more still. Without ``per_channel_eta`` all ``p`` tangents go through everything.
    """
    scene, (gp, tex, t, w), unravel = view
    sw = jnp.sqrt(w[..., 0])
    fused = _kernel_terms(material_fn, u, scene, gp, tex, t, sw, unravel)
    if fused is not None:
        return fused

    def res_z(z):
        out = material_fn(z)
        material, nuisance = out if isinstance(out, tuple) else (out, None)
        planes = render_planes(scene, material, nuisance, gp, tex)
        return tuple(None if pl is None else sw * (pl - t[..., c]) for c, pl in enumerate(planes))

    p = u.shape[0]
    eye = np.eye(p)
    if per_channel_eta:
        eta_idx = flat_indices(unravel(u), ["eta"])
        other_idx = np.setdiff1d(np.arange(p), eta_idx)
        eye = np.concatenate([eye[eta_idx].sum(axis=0, keepdims=True), eye[other_idx]])
    r, J = jax.vmap(lambda e: jax.jvp(lambda v: res_z(unravel(v)), (u,), (e,)), out_axes=(None, 0))(jnp.asarray(eye, u.dtype))
    if per_channel_eta:
        # Back to one row per parameter: plane c's eta row is its own eta[c] column.
        rows = [np.concatenate([[eta_idx[c]], other_idx]) for c in range(3)]
        J = tuple(jnp.zeros((p,) + r[c].shape, u.dtype).at[rows[c]].set(J[c]) for c in range(3))
    cost = 0.5 * sum(jnp.sum(x * x) for x in r)
    g = sum(jnp.einsum("phw,hw->p", Jc, rc) for Jc, rc in zip(J, r, strict=True))
    H = sum(jnp.einsum("phw,qhw->pq", Jc, Jc) for Jc in J)
    return cost, g, H


def _scan_group(view_fn, batched, shared, length):
    # A leaf that is None in `batched` is shared; scan only over the stacked leaves. The terms
    # are stacked (small per view), then added view after view by a second, cheap scan whose
    # zeros come from the stacked arrays: a carry through the first scan would need zeros of
    # view_fn's output, a second trace of it through eval_shape. Adding in view order (not a
    # jnp.sum, which XLA's CPU backend reduces as a tree past 32 entries) keeps the rounding
    # and the dtypes of one sequential sum.
    _, terms = jax.lax.scan(lambda carry, b: (carry, view_fn(eqx.combine(b, shared))), None, batched, length=length)
    zeros = jax.tree.map(lambda y: jnp.zeros(y.shape[1:], y.dtype), terms)
    total, _ = jax.lax.scan(lambda acc, y: (jax.tree.map(jnp.add, acc, y), None), zeros, terms)
    return total


def sum_over_views(view_fn: Callable[[tuple], PyTree], views: Views) -> PyTree:
    """``sum_v view_fn(view_v)`` over every view, one view at a time (a scan per group).

    ``view_fn`` takes one view ``(scene, (pass, texture, target, weight))`` and returns a pytree
    of arrays, small ones (terms such as ``(cost, g, H)``, not images): a group's outputs are
    stacked over its views and then summed. With ``views.devices > 1`` each device scans its share of every group
    (``jax.shard_map`` over the ``"views"`` axis) and ``psum`` adds the shares.
    """
    total = None
    for (batched, shared), count in zip(views.groups, views.counts, strict=True):
        if views.devices > 1:
            n = views.devices
            mesh = diffenv.device_mesh(jax.devices()[:n], "views")
            leaves, treedef = jax.tree.flatten(batched)

            def local(leaves_, treedef=treedef, shared=shared, count=count, n=n):
                # Each device scans its own count/n views; psum adds the devices' terms.
                part = _scan_group(view_fn, jax.tree.unflatten(treedef, leaves_), shared, count // n)
                return jax.lax.psum(part, "views")

            specs = [P("views")] * len(leaves)
            terms = jax.shard_map(local, mesh=mesh, in_specs=(specs,), out_specs=P(), check_vma=False)(leaves)
        else:
            terms = _scan_group(view_fn, batched, shared, count)
        total = terms if total is None else jax.tree.map(jnp.add, total, terms)
    return total


def normal_equations(
    material_fn: Callable[[dict], Any], z: dict, views: Views, per_channel_eta: bool = False
) -> tuple[Float[Array, ""], Float[Array, " p"], Float[Array, "p p"]]:
    """``(cost, g, H)`` summed over every view: ``0.5*sum r^2``, ``J^T r``, ``J^T J``.

    Args:
        material_fn: maps the parameter dict ``z`` to a material pytree.
        z: the point, a dict of arrays; ``g`` and ``H`` are in the order of
            ``jax.flatten_util.ravel_pytree(z)`` (keys sorted, entries raveled).
        views: from :func:`stack_views`.
        per_channel_eta: use the block structure of a free RGB ``eta`` (see :func:`view_terms`);
            only valid when channel ``c`` depends on ``eta[c]`` alone (dispersion, not ordered).

    Residuals are ``sqrt(weight) * (render - target)`` per channel plane (as
    :meth:`fitting.problem.Problem.residuals`). Forward mode, one view at a time.
    """
    u, unravel = jax.flatten_util.ravel_pytree(z)
    return sum_over_views(lambda view: view_terms(material_fn, u, (*view, unravel), per_channel_eta), views)


def masked(g: Float[Array, " p"], H: Float[Array, "p p"], mask: Bool[ArrayLike, " p"]) -> tuple[Float[Array, " p"], Float[Array, "p p"]]:
    """Freeze the parameters where ``mask`` is False: zero their gradient and Hessian rows and
    columns, and put 1 on their diagonal (so the damped Newton step leaves them where they are)."""
    m = mask.astype(g.dtype)
    return g * m, H * jnp.outer(m, m) + jnp.diag(1.0 - m)


# --- the minimiser ---------------------------------------------------------------------------

_T = TypeVar("_T")


def cauchy_converged(
    rtol: float | Array, atol: float | Array, norm: Callable[[PyTree], Array], y: PyTree, y_diff: PyTree, f: PyTree, f_diff: PyTree
) -> Bool[Array, ""]:
    """Optimistix's Cauchy termination test: the last step is small both in ``y`` and in ``f``.

    True when ``norm(|y_diff| / (atol + rtol |y|)) < 1`` and ``norm(|f_diff| / (atol + rtol |f|)) < 1``
    (elementwise over the pytrees, then ``norm``, e.g. :func:`optimistix.max_norm`), as
    optimistix's own solvers decide (reproduced here so as not to depend on a private optimistix
    name; ``tests/test_normal.py`` checks the rule on hand-worked cases).
    With ``atol = 0`` a zero ``y`` or ``f`` gives ``0/0``: NaN, never below 1, so not converged.
    """

    def small(diff, ref):
        scaled = jax.tree.map(lambda d, r: jnp.abs(d) / (atol + rtol * jnp.abs(r)), diff, ref)
        return norm(scaled) < 1

    return small(y_diff, y) & small(f_diff, f)


def gauss_newton_within(
    g: Float[Array, " p"], H: Float[Array, "p p"], f: Float[Array, ""], dof: float | Array, sigma_tol: float | Array
) -> Bool[Array, ""]:
    """True when the predicted Gauss-Newton step from here, ``dy = -H^+ g``, is shorter than
    ``sigma_tol`` standard errors: ``dy^T H dy = g^T H^+ g <= sigma_tol^2 s^2`` with
    ``s^2 = 2 f / dof`` (the residual variance of ``f = 0.5 |r|^2`` over ``dof`` degrees of freedom).

    ``s^2 H^+`` is the parameters' covariance (as :mod:`fitting.report` estimates it), so the
    bound holds for the step's Mahalanobis length, and each entry of that step is within
    ``sigma_tol`` times its own standard error (Cauchy-Schwarz). ``H^+`` is taken on the
    column-scaled ``H`` by its eigen-decomposition. Directions whose singular value is at most
    ``fitting.report.NULL_TOL`` of the largest (combinations the images do not determine, which
    the report flags) count for nothing. Where an eigenvalue lies between that cut and the float
    type's resolution (``10 p eps`` of the largest: float32 cannot tell such a direction's
    curvature from rounding) the answer is False, and the tolerances decide.
    False for ``sigma_tol <= 0`` (the rule off) and for a non-finite ``g``, ``H`` or ``f``.
    """
    p = H.shape[0]
    d = jnp.sqrt(jnp.maximum(jnp.diag(H), 0.0))
    live = d > 0
    d_safe = jnp.where(live, d, 1.0)
    # Divided in two stages: the product of two tiny column norms underflows in float32.
    Hs = jnp.where(live[:, None] & live[None, :], (H / d_safe[:, None]) / d_safe[None, :], 0.0)
    gs = jnp.where(live, g / d_safe, 0.0)
    lam, V = jnp.linalg.eigh(0.5 * (Hs + Hs.T))
    top = jnp.max(lam)
    keep = lam > NULL_TOL**2 * top
    resolved = jnp.all(~keep | (lam > 10 * p * jnp.finfo(H.dtype).eps * top))
    proj = V.T @ gs
    decrement = jnp.sum(jnp.where(keep, proj * proj / jnp.where(keep, lam, 1.0), 0.0))
    dead = jnp.any(~live & (g != 0))  # a gradient along a column of H that is zero: no Newton step
    finite = jnp.isfinite(f) & jnp.all(jnp.isfinite(g)) & jnp.all(jnp.isfinite(H))
    on = jnp.asarray(sigma_tol) > 0
    return on & finite & resolved & ~dead & (decrement <= jnp.asarray(sigma_tol) ** 2 * 2.0 * f / dof)


def filter_cond(pred: Bool[ArrayLike, ""], true_fun: Callable[..., _T], false_fun: Callable[..., _T], *operands: Any) -> _T:
    """``lax.cond`` over pytrees that also hold non-array leaves (functions, strings, ...).

    The array leaves of ``operands`` go through the ``cond``; the other leaves are closed over.
    Both branches must return the same structure with equal non-array leaves (the non-array
    part of the output is taken from the branches' tracing, not from the ``cond``). The same
    behaviour as optimistix's internal helper of that name, without depending on a private name.

    Raises ``ValueError`` when the branches' non-array outputs differ.
    """
    dynamic, static = eqx.partition(operands, eqx.is_array)
    statics = []

    def branch(fun):
        def run(dyn):
            out_dynamic, out_static = eqx.partition(fun(*eqx.combine(dyn, static)), eqx.is_array)
            statics.append(out_static)
            return out_dynamic

        return run

    out_dynamic = jax.lax.cond(pred, branch(true_fun), branch(false_fun), dynamic)
    # lax.cond traces both branches (one only when it runs eagerly under jax.disable_jit).
    if len(statics) == 2 and not eqx.tree_equal(statics[0], statics[1]):
        raise ValueError("filter_cond: the branches return different non-array values")
    return eqx.combine(out_dynamic, statics[0])


class _NormalState(eqx.Module):
    first_step: jax.Array
    y_eval: jax.Array
    search_state: Any
    f_info: optx.FunctionInfo.EvalGradHessian
    aux: Any
    descent_state: Any
    terminate: jax.Array
    result: optx.RESULTS
    # The point the last step evaluated and its cost (for a caller that steps the solver itself
    # and reports every evaluation; NaN before the first step).
    last_y: jax.Array
    last_f: jax.Array
    # The solve stopped on the statistical test alone (gauss_newton_within), not the Cauchy test.
    statistical: jax.Array


def _info(fn, y, args):
    f, aux = fn(y, args)
    g, H = aux[0], aux[1]
    op = lx.MatrixLinearOperator(H, lx.positive_semidefinite_tag)
    return optx.FunctionInfo.EvalGradHessian(f, g, op), aux


def _zeros_like_struct(tree):
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype) if isinstance(s, jax.ShapeDtypeStruct) else s, tree)


class NormalLM(optx.AbstractMinimiser):
    """Levenberg-Marquardt on normal equations supplied by the objective.

    The function minimised returns ``(cost, (g, H, ...))`` with ``g`` the gradient and ``H`` a
    positive semidefinite Gauss-Newton Hessian ``(p, p)`` at ``y`` (flat ``(p,)``); use with
    ``optx.minimise(fn, NormalLM(...), y0, args, has_aux=True)``. The step is optimistix's
    :class:`~optimistix.DampedNewtonDescent` (``(H + lambda I) dy = -g``, ``lambda = 1/step``)
    with its :class:`~optimistix.ClassicalTrustRegion`, exactly the pieces of
    ``optx.LevenbergMarquardt``. It stops on optimistix's Cauchy test on ``y`` and ``cost``
    (:func:`cauchy_converged`), or (``sigma_tol > 0``) where the accepted point's Gauss-Newton
    step is shorter than ``sigma_tol`` standard errors of a residual with ``dof`` degrees of
    freedom (:func:`gauss_newton_within`); never at the first step.
    ``Solution.aux`` holds ``(g, H, ...)`` at the returned point.
    """

    rtol: float
    atol: float
    sigma_tol: float | Array = 0.0
    dof: float | Array = 1.0
    norm: Callable = optx.max_norm
    descent: optx.DampedNewtonDescent = optx.DampedNewtonDescent(linear_solver=lx.QR())
    search: optx.ClassicalTrustRegion = optx.ClassicalTrustRegion()

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        # The function information's structure from f_struct and aux_struct alone: tracing fn
        # again (eval_shape) would cost a whole trace of the normal equations.
        f_info_struct = eqx.filter_eval_shape(lambda f, aux: _info(lambda _y, _a: (f, aux), y, args)[0], f_struct, aux_struct)
        return _NormalState(
            first_step=jnp.array(True),
            y_eval=y,
            search_state=self.search.init(y, f_info_struct),
            f_info=_zeros_like_struct(f_info_struct),
            aux=_zeros_like_struct(aux_struct),
            descent_state=self.descent.init(y, f_info_struct),
            terminate=jnp.array(False),
            result=optx.RESULTS.successful,
            last_y=y,
            last_f=jnp.full((), jnp.nan, f_info_struct.f.dtype),
            statistical=jnp.array(False),
        )

    def step(self, fn, y, args, options, state, tags):
        f_eval_info, aux_eval = _info(fn, state.y_eval, args)
        step_size, accept, search_result, search_state = self.search.step(
            state.first_step, y, state.y_eval, state.f_info, f_eval_info, state.search_state
        )

        def accepted(descent_state):
            descent_state = self.descent.query(state.y_eval, f_eval_info, descent_state)
            cauchy = cauchy_converged(
                self.rtol, self.atol, self.norm, state.y_eval, state.y_eval - y, f_eval_info.f, f_eval_info.f - state.f_info.f
            )
            statistical = gauss_newton_within(aux_eval[0], aux_eval[1], f_eval_info.f, self.dof, self.sigma_tol) & ~cauchy
            terminate = jnp.where(state.first_step, False, cauchy | statistical)
            return state.y_eval, f_eval_info, aux_eval, descent_state, terminate, statistical & terminate

        def rejected(descent_state):
            return y, state.f_info, state.aux, descent_state, jnp.array(False), jnp.array(False)

        y, f_info, aux, descent_state, terminate, statistical = filter_cond(accept, accepted, rejected, state.descent_state)
        y_descent, descent_result = self.descent.step(step_size, descent_state)
        result = optx.RESULTS.where(search_result == optx.RESULTS.successful, descent_result, search_result)
        new = _NormalState(
            first_step=jnp.array(False),
            y_eval=y + y_descent,
            search_state=search_state,
            f_info=f_info,
            aux=aux,
            descent_state=descent_state,
            terminate=terminate,
            result=result,
            last_y=state.y_eval,
            last_f=f_eval_info.f,
            statistical=statistical,
        )
        return y, new, aux

    def terminate(self, fn, y, args, options, state, tags):
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}


def check_solver_for_normal(solver: str, loss: str) -> None:
    """The normal-equations path is Levenberg-Marquardt on the l2 loss only."""
    if solver != "lm" or loss != "l2":
        raise InputError(
            f"accumulate=True (per-view normal equations) needs solver 'lm' and loss 'l2', got {solver!r} and {loss!r}",
            field="accumulate",
        )
