"""Local solves: optimistix from a start point, on the residual vector or on per-view normal equations.

Two paths, chosen by :func:`fitting.fit`'s ``accumulate``:

* the full residual vector (:meth:`fitting.problem.Problem.residuals`) to an optimistix least
  squares solver (``lm``, ``gn``, ``dogleg``), or its robust scalar cost to a minimiser (``bfgs``);
* the normal equations accumulated view by view (:mod:`fitting.normal`) to :class:`NormalLM`,
  with a boolean mask freezing parameters, so that one compiled solve serves every stage of the
  global strategy.

The solver works on the unconstrained point ``z`` of :class:`fitting.params.ParamSpace` (a dict
of arrays; the normal-equations path on its ravelled ``u``). Every residual evaluation reports its
cost to :func:`fitting.progress.record`.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Bool, Float

import diffenv
from diffenv import compileopts, exported

from .normal import NormalLM, Views, masked, normal_equations
from .options import check_solver
from .params import ParamSpace, theta_at
from .problem import Problem
from .progress import Recorder, record

__all__ = [
    "cost_at",
    "free_mask",
    "host_unravel",
    "local_solve",
    "make_solver",
    "normal_at",
    "normal_in_flat",
    "num_steps",
    "per_channel_eta",
    "robust",
]


def make_solver(name: str, rtol: float, atol: float):
    """The optimistix solver for a name: ``lm`` Levenberg-Marquardt (default), ``gn``
    Gauss-Newton, ``dogleg``, or ``bfgs`` (a minimiser, for robust losses)."""
    check_solver(name)
    cls = {"lm": optx.LevenbergMarquardt, "gn": optx.GaussNewton, "dogleg": optx.Dogleg, "bfgs": optx.BFGS}[name]
    return cls(rtol=rtol, atol=atol)


def robust(loss: str, r2: Float[ArrayLike, "*batch"], delta: float) -> Float[Array, "*batch"]:
    """``rho(r^2)``, the robust loss of squared residuals ``r2 >= 0`` at scale ``delta > 0``.

    * ``"l2"``: ``r^2``;
    * ``"huber"``: ``r^2`` for ``|r| <= delta``, else ``2 delta |r| - delta^2`` (continuous with
      a continuous first derivative at ``|r| = delta``);
    * ``"cauchy"``: ``delta^2 log(1 + r^2 / delta^2)``.

    ``|r|`` is :func:`diffenv.safe_sqrt` of ``r2``: at a zero residual (every masked pixel) the
    derivative stays finite in float32 too (``sqrt(r2 + tiny)`` is plain ``sqrt`` there, since the
    tiny offset rounds away, and its derivative at 0 is infinite: NaN through ``0 * inf``).
    """
    r2 = jnp.asarray(r2)
    if loss == "l2":
        return r2
    if loss == "huber":
        a = diffenv.safe_sqrt(r2)
        return jnp.where(a <= delta, r2, 2 * delta * a - delta * delta)
    return delta * delta * jnp.log1p(r2 / (delta * delta))


@compileopts.filter_jit
def _solve(problem, z0, fixed, space, solver, max_steps, loss, delta):
    def residuals(z, args):
        prob, fx = args
        res = prob.residuals(*space.split(space.z_to_theta(z), fx))
        cost = 0.5 * sum(jnp.sum(r * r) for r in jax.tree.leaves(res))
        jax.debug.callback(record, cost, z)
        return res

    if isinstance(solver, optx.AbstractMinimiser):

        def scalar(z, args):
            res = residuals(z, args)
            return 0.5 * sum(jnp.sum(robust(loss, r * r, delta)) for r in jax.tree.leaves(res))

        return optx.minimise(scalar, solver, z0, (problem, fixed), max_steps=max_steps, throw=False)
    return optx.least_squares(residuals, solver, z0, (problem, fixed), max_steps=max_steps, throw=False)


def _normal_fn(space: ParamSpace):
    """The objective of the normal-equations solve: ``u -> (cost, (g, H, cost))``, masked."""

    def fn(u, args):
        views_, fx, mask_, unravel = args
        c, g, H = normal_equations(lambda z: space.split(space.z_to_theta(z), fx), unravel(u), views_, per_channel_eta(space))
        g, H = masked(g, H, mask_)
        # The structure _normal_structs promises: u, the targets and the weights are all of dtype
        # float (fitting.problem, fitting.params), so this cast changes nothing today; it pins it.
        c, g, H = (x.astype(u.dtype) for x in (c, g, H))
        return c, (g, H, c)

    return fn


def _normal_structs(u0: Float[Array, " p"]):
    """``(f_struct, aux_struct)`` of :func:`_normal_fn`'s objective at ``u0``, without tracing it."""
    p, dt = u0.shape[0], u0.dtype
    scalar = jax.ShapeDtypeStruct((), dt)
    return scalar, (jax.ShapeDtypeStruct((p,), dt), jax.ShapeDtypeStruct((p, p), dt), scalar)


_TAGS = frozenset()


def _strong(tree):
    """``tree`` with every weakly typed array (optimistix's ``jnp.array(1.0)`` step sizes) made
    strongly typed, same dtype and value: the solver state then has one type on every step, and
    :mod:`diffenv.exported` can keep the programs (it does not keep weakly typed outputs)."""
    return jax.tree.map(lambda v: jnp.asarray(v, dtype=v.dtype) if getattr(v, "weak_type", False) else v, tree)


@exported.filter_jit
def _normal_init(views, z0, fixed, space, mask, rtol, atol, stop):
    u0, unravel = jax.flatten_util.ravel_pytree(z0)
    fn, args = _normal_fn(space), (views, fixed, mask, unravel)
    f_struct, aux_struct = _normal_structs(u0)
    return u0, _strong(NormalLM(rtol=rtol, atol=atol, sigma_tol=stop[0], dof=stop[1]).init(fn, u0, args, {}, f_struct, aux_struct, _TAGS))


@exported.filter_jit
def _normal_step(views, z0, u, state, fixed, space, mask, rtol, atol, stop):
    """One Levenberg-Marquardt step: ``(u, state, aux, done, result)``."""
    unravel = jax.flatten_util.ravel_pytree(z0)[1]
    fn, args = _normal_fn(space), (views, fixed, mask, unravel)
    solver = NormalLM(rtol=rtol, atol=atol, sigma_tol=stop[0], dof=stop[1])
    u, state, aux = solver.step(fn, u, args, {}, state, _TAGS)
    done, result = solver.terminate(fn, u, args, {}, state, _TAGS)
    return _strong((u, state, aux, done, result))


def _solve_normal(views, z0, fixed, space, mask, max_steps, rtol, atol, stop, recorder: Recorder | None = None) -> optx.Solution:
    """Levenberg-Marquardt on per-view normal equations (``fitting.normal``); ``mask`` freezes entries.

    Stepped from Python (optimistix's ``init``/``step``/``terminate``, each compiled once): every
    evaluation is reported to ``recorder`` between steps, so the compiled programs hold no host
    callback, and JAX's persistent compilation cache can keep them (it does not store programs
    with callbacks). ``recorder`` raises :class:`fitting.progress.Stopped` after an interrupt.
    """
    u, state = _normal_init(views, z0, fixed, space, mask, rtol, atol, stop)
    unravel = host_unravel(z0)
    aux, result, steps = None, optx.RESULTS.nonlinear_max_steps_reached, 0
    while steps < max_steps:
        if recorder is not None:
            recorder.check()
        u, state, aux, done, res = _normal_step(views, z0, u, state, fixed, space, mask, rtol, atol, stop)
        steps += 1
        if recorder is not None:
            recorder(state.last_f, unravel(state.last_y))
        if bool(done):
            result = res
            break
    if aux is None:  # max_steps 0: the start's terms
        c, g, H = normal_at(views, z0, fixed, space)
        aux = (*masked(g, H, mask), c)
    # "statistical": the solve stopped on the statistical test (NormalLM's sigma_tol), not the tolerances.
    stats = {"num_steps": np.asarray(steps), "max_steps": max_steps, "statistical": bool(state.statistical)}
    return optx.Solution(value=u, result=result, aux=aux, stats=stats, state=state)


@exported.filter_jit
def cost_at(problem: Problem, z: dict, fixed: dict, space: ParamSpace) -> Float[Array, ""]:
    """``0.5 * sum(residual^2)`` at the unconstrained point ``z`` (the problem's per-view passes)."""
    res = problem.residuals(*space.split(space.z_to_theta(z), fixed))
    return 0.5 * sum(jnp.sum(r * r) for r in jax.tree.leaves(res))


@exported.filter_jit
def normal_at(views: Views, z: dict, fixed: dict, space: ParamSpace) -> tuple[Float[Array, ""], Float[Array, " p"], Float[Array, "p p"]]:
    """``(cost, g, H)`` at ``z`` in the solver's ravelled ``u`` (see :func:`fitting.normal.normal_equations`)."""
    return normal_equations(lambda z_: space.split(space.z_to_theta(z_), fixed), z, views, per_channel_eta(space))


def per_channel_eta(space: ParamSpace) -> bool:
    """Dispersion or a dielectric with a free RGB eta: channel c depends on eta[c] only (the
    one forward tangent for the three eta entries, :func:`fitting.normal.view_terms`)."""
    return space.model in ("dispersion", "dielectric") and not space.ordered and space.shapes.get("eta") == (3,) and "eta" in space.free


def normal_in_flat(space: ParamSpace, z: dict, H_u: Float[ArrayLike, "p p"]) -> Float[np.ndarray, "p p"]:
    """``J^T J`` in the natural parameters (the report's units) from ``H`` in the solver's ``u``.

    ``J_flat = J_u A^-1`` with ``A = d flat / d u`` (the reparametrisation, invertible), so
    ``H_flat = A^-T H_u A^-1``.
    """
    A = np.asarray(_reparam_jacobian(space, z))
    Ainv = np.linalg.inv(A)
    return Ainv.T @ np.asarray(H_u) @ Ainv


@exported.filter_jit
def _reparam_jacobian(space: ParamSpace, z: dict) -> Float[Array, "p p"]:
    """``d flat / d u`` at ``z`` (one compiled program: eagerly, jacfwd runs a dozen small ones)."""
    u, unravel = jax.flatten_util.ravel_pytree(z)
    return jax.jacfwd(lambda v: space.theta_to_flat(space.z_to_theta(unravel(v))))(u)


def free_mask(space: ParamSpace, names) -> Bool[Array, " p"]:
    """Boolean mask over the solver's flat ``u`` (ravel order: names sorted) that is True for ``names``.

    Built on the host (no small XLA programs): ``ravel_pytree`` orders a dict's keys sorted.
    """
    marks = [np.full(int(np.prod(space.shapes[n])), n in names) for n in sorted(space.free)]
    return jax.device_put(np.concatenate(marks) if marks else np.zeros(0, bool))


def num_steps(sol) -> int:
    """The solver steps of an optimistix ``Solution`` (0 when it has no step count)."""
    try:
        return int(sol.stats["num_steps"])
    except Exception:
        return 0


def local_solve(
    problem: Problem,
    space: ParamSpace,
    theta: dict,
    solver,
    max_steps: int,
    loss: str,
    delta: float,
    recorder: Recorder,
    views: Views | None = None,
    names=None,
    rtol=1e-8,
    atol=1e-10,
    sigma_tol: float = 0.0,
    label: str = "joint solve",
) -> tuple[dict, optx.Solution]:
    """One local solve from the natural parameters ``theta``; returns ``(theta, solution)``.

    Without ``views``: ``solver`` on the problem's residuals (``loss`` and ``delta`` apply to a
    minimiser). With ``views`` (the normal-equations path): :class:`NormalLM` at ``rtol``,
    ``atol`` (arrays, so that different tolerances share one compiled solve), and ``names``
    restricts the solve to those parameters (the others stay at ``theta``). ``label`` names the
    stage in the recorder (its best point is a candidate for an interrupted fit).

    Raises :class:`fitting.progress.Stopped` if the fit was interrupted before it started.
    """
    recorder.check()  # interrupted between stages
    z0 = space.theta_to_z(theta)
    recorder.begin(space, label)
    if views is not None:
        mask = free_mask(space, space.free if names is None else names)
        # The statistical stop's scale: the residual's degrees of freedom in the solved entries.
        dof = max(problem.num_residuals - int(np.sum(np.asarray(mask))), 1)
        dt = jnp.result_type(*jax.tree.leaves(z0))  # u's dtype (ravel_pytree's), without an eager concatenation
        stop = (jnp.asarray(sigma_tol, dt), jnp.asarray(dof, dt))
        sol = _solve_normal(views, z0, space.fixed_arrays(), space, mask, max_steps, rtol, atol, stop, recorder)
        z = host_unravel(z0)(sol.value)
    else:
        sol = _solve(problem, z0, space.fixed_arrays(), space, solver, max_steps, loss, delta)
        z = sol.value
    return theta_at(space, z), sol


def host_unravel(z: dict) -> Callable[[ArrayLike], dict]:
    """``u -> z``: the inverse of ``ravel_pytree(z)`` on the host (numpy, no XLA program): the
    solver's flat ``u`` back to ``{name: array}``, in ``ravel_pytree``'s order (keys sorted)."""
    leaves, treedef = jax.tree.flatten(z)
    shapes = [np.shape(x) for x in leaves]
    ends = np.cumsum([int(np.prod(sh)) for sh in shapes])[:-1]

    def unravel(u):
        parts = np.split(np.asarray(u), ends)
        return jax.tree.unflatten(treedef, [p.reshape(sh) for p, sh in zip(parts, shapes, strict=True)])

    return unravel
