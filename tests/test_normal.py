"""Per-view normal equations, the NormalLM minimiser, and the sharded fit (2 emulated devices)."""

import math
import os
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import diffenv
import fitting
import fitting.local
from fitting.normal import (
    NormalLM,
    Views,
    cauchy_converged,
    filter_cond,
    gauss_newton_within,
    masked,
    normal_equations,
    stack_views,
    sum_over_views,
)
from fitting.params import ParamSpace
from fitting.problem import Problem

TRUTH = diffenv.Dispersion(jnp.array([0.66, 0.67, 0.68]), 0.1, 0.9, 2.0)


_render = eqx.filter_jit(diffenv.render)  # one compile per shape instead of op-by-op dispatch


def _views(sizes=((20, 16), (20, 16), (12, 10))):
    env = diffenv.procedural_envmap(16, "checker")
    scenes, targets = [], []
    for i, (w, h) in enumerate(sizes):
        a = 2 * math.pi * i / len(sizes)
        cam = diffenv.Camera.look_at((3.5 * math.sin(a), 0.4, 3.5 * math.cos(a)), (0, 0, 0), (0, 1, 0), 35, w, h)
        s = diffenv.Scene(cam, diffenv.Sphere(), env, "dispersion", edges="seamless")
        scenes.append(s)
        targets.append(np.asarray(_render(s, TRUTH)) + 0.01 * np.sin(np.arange(w * h * 3)).reshape(h, w, 3))
    return scenes, targets


def _space_and_point():
    """The dispersion space, a point ``z`` in it, and ``z -> material``."""
    space = ParamSpace.build("dispersion")
    theta = space.init_theta(dict(eta=[0.7, 0.69, 0.71], bias=0.12, scale=0.8, power=1.7))
    fixed = space.fixed_arrays()
    return space, space.theta_to_z(theta), lambda zz: space.material(space.z_to_theta(zz), fixed)


def test_normal_equations_equal_jacobian_products():
    # Independent computation: the full residual vector and its jacfwd (all views at once).
    # Three views of one size: one stacked group, scanned (the sum over several groups is
    # test_sum_over_views_adds_every_group's, without the renders' compile per group).
    scenes, targets = _views(((20, 16),) * 3)
    problem = Problem.build(scenes, targets)
    space, z, material = _space_and_point()
    u, unravel = jax.flatten_util.ravel_pytree(z)

    def resid(v):
        return jnp.concatenate([jnp.ravel(r) for r in jax.tree.leaves(problem.residuals(material(unravel(v))))])

    # Jitted: op-by-op dispatch of a jacfwd over three views takes most of a minute.
    r = jax.jit(resid)(u)
    J = jax.jit(jax.jacfwd(resid))(u)
    views = stack_views(problem)
    assert views.counts == (3,)  # one group of three stacked views
    for per_channel in (False, True):  # one Jacobian J for both (it is the expensive part)
        c, g, H = jax.jit(lambda zz, vw, pc=per_channel: normal_equations(material, zz, vw, pc))(z, views)
        np.testing.assert_allclose(c, 0.5 * r @ r, rtol=1e-12)
        np.testing.assert_allclose(g, J.T @ r, rtol=1e-10, atol=1e-12 * float(jnp.abs(J.T @ r).max()))
        np.testing.assert_allclose(H, J.T @ J, rtol=1e-10, atol=1e-12 * float(jnp.abs(J.T @ J).max()))


# Slow (20 s of compilation each): the default run checks the two-interface terms through the
# kernel against the reference's (tests/test_kernel_interfaces.py), and the dielectric's fits end to
# end (tests/test_fit_dielectric.py).
@pytest.mark.slow
@pytest.mark.parametrize("model", ["dielectric", "dispersion"])
def test_two_interface_normal_equations_with_one_eta_tangent_equal_jacobian_products(model):
    # Two interfaces and a free RGB eta: the three eta entries go through the trace as one
    # tangent (channel c depends on eta[c] only). Checked against the jacfwd of the residuals,
    # which pushes each entry on its own; a channel that depended on another's eta would show.
    env = diffenv.procedural_envmap(16, "checker")
    cam = diffenv.Camera.look_at((0.4, 0.3, 3.5), (0, 0, 0), (0, 1, 0), 35, 12, 10)
    # No internal reflection (max_bounces=0): the channels' independence does not need any.
    scene = diffenv.Scene(cam, diffenv.Sphere(), env, model, interfaces=2, max_bounces=0)
    init = {"eta": [0.7, 0.69, 0.71]} if model == "dielectric" else dict(eta=[0.7, 0.69, 0.71], bias=0.12, scale=0.8, power=1.7)
    space = ParamSpace.build(model, rgb=model == "dielectric")
    assert fitting.local.per_channel_eta(space)
    theta = space.init_theta(init)
    fixed = space.fixed_arrays()
    z = space.theta_to_z(theta)
    material = lambda zz: space.material(space.z_to_theta(zz), fixed)
    target = 0.5 + 0.3 * np.sin(np.arange(12 * 10 * 3)).reshape(10, 12, 3)  # any image: r and J are checked, not a fit
    problem = Problem.build([scene], [target])
    u, unravel = jax.flatten_util.ravel_pytree(z)

    def resid(v):
        return jnp.concatenate([jnp.ravel(r) for r in jax.tree.leaves(problem.residuals(material(unravel(v))))])

    r = jax.jit(resid)(u)
    J = jax.jit(jax.jacfwd(resid))(u)
    assert np.count_nonzero(np.asarray(J)) > 0
    c, g, H = jax.jit(lambda zz, vw: normal_equations(material, zz, vw, True))(z, stack_views(problem))
    np.testing.assert_allclose(c, 0.5 * r @ r, rtol=1e-12)
    np.testing.assert_allclose(g, J.T @ r, rtol=1e-10, atol=1e-12 * float(jnp.abs(J.T @ r).max()))
    np.testing.assert_allclose(H, J.T @ J, rtol=1e-10, atol=1e-12 * float(jnp.abs(J.T @ J).max()))


def test_sum_over_views_adds_every_group():
    # Two image sizes: two groups, each scanned; the sum must cover every view of both, with
    # each view's own leaves (a term per view that names its target and weight sums).
    scenes, targets = _views()
    # Distinct weights per view and pixel: a weight paired with another view's target shows.
    masks = [0.5 + 0.5 * np.cos(np.arange(t.shape[0] * t.shape[1]) * (k + 1)).reshape(t.shape[:2]) for k, t in enumerate(targets)]
    problem = Problem.build(scenes, targets, masks)
    views = stack_views(problem)
    assert views.counts == (2, 1)

    def terms(view):
        _, (_, _, t, w) = view
        return jnp.sum(t), jnp.sum(w * t[..., :1]), jnp.array([jnp.sum(t[..., 0]), t.size])

    got = sum_over_views(terms, views)
    want = (
        sum(float(np.sum(t)) for t in problem.targets),
        sum(float(np.sum(np.asarray(w) * np.asarray(t)[..., :1])) for t, w in zip(problem.targets, problem.weights, strict=True)),
        np.array([sum(float(np.sum(np.asarray(t)[..., 0])) for t in problem.targets), sum(np.size(t) for t in problem.targets)]),
    )
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12)


@pytest.mark.slow  # padding matters only on several devices (the sharded test is slow too)
def test_zero_weight_padding_adds_nothing():
    scenes, targets = _views(((16, 12),) * 3)
    problem = Problem.build(scenes, targets)
    space, z, material = _space_and_point()
    plain = normal_equations(material, z, stack_views(problem))
    padded = stack_views(problem, devices=2)  # 3 views padded to 4 with a zero-weight copy
    assert padded.counts == (4,)
    # Evaluate the padded stack on one device (devices=1 scans all four views).
    one = normal_equations(material, z, Views(padded.groups, padded.counts, devices=1))
    for a, b in zip(plain, one, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)


def test_masked_freezes_entries():
    g = jnp.array([1.0, 2.0, 3.0])
    H = jnp.arange(9.0).reshape(3, 3) + 10 * jnp.eye(3)
    gm, Hm = masked(g, H, jnp.array([True, False, True]))
    np.testing.assert_array_equal(gm, [1.0, 0.0, 3.0])
    np.testing.assert_array_equal(Hm[1], [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(Hm[:, 1], [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(Hm[0, 2], H[0, 2])


def _rosenbrock_fn(y, args):
    r = jnp.stack([10.0 * (y[1] - y[0] ** 2), 1.0 - y[0], 0.3 * (y[2] - 2.0)])
    J = jax.jacfwd(lambda v: jnp.stack([10.0 * (v[1] - v[0] ** 2), 1.0 - v[0], 0.3 * (v[2] - 2.0)]))(y)
    return 0.5 * r @ r, (J.T @ r, J.T @ J)


def test_normal_lm_solves_rosenbrock_like_optimistix_lm():
    y0 = jnp.array([-1.2, 1.0, 0.0])
    sol = optx.minimise(_rosenbrock_fn, NormalLM(rtol=1e-10, atol=1e-12), y0, has_aux=True, max_steps=200)
    np.testing.assert_allclose(sol.value, [1.0, 1.0, 2.0], atol=1e-8)
    ref = optx.least_squares(
        lambda y, a: jnp.stack([10.0 * (y[1] - y[0] ** 2), 1.0 - y[0], 0.3 * (y[2] - 2.0)]),
        optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12),
        y0,
        max_steps=200,
    )
    np.testing.assert_allclose(sol.value, ref.value, atol=1e-8)
    # aux holds the normal equations at the solution: the gradient vanishes there.
    assert float(jnp.abs(sol.aux[0]).max()) < 1e-8


def test_gauss_newton_within_follows_the_documented_rule():
    """Against numpy float64 written from the rule ``g^T H^+ g <= sigma_tol^2 * 2 f / dof``: just
    inside and just outside the bound (a full-rank ``H``), a rank-deficient ``H`` with ``g`` in
    its range (the pseudo-inverse), a weak direction that counts, frozen entries, float32 (and
    its unresolved directions), ``sigma_tol = 0`` (off), a non-finite ``g``, ``H`` or ``f``."""
    rng = np.random.default_rng(11)
    M = rng.standard_normal((4, 4)) * np.array([1.0, 10.0, 0.1, 3.0])  # columns of unlike scale
    H, g = M.T @ M, rng.standard_normal(4)
    f, dof = 2.5, 17.0
    dec = g @ np.linalg.solve(H, g)
    tol = np.sqrt(dec * dof / (2 * f))  # the sigma_tol at which the step is exactly on the bound
    within = lambda g_, H_, st: bool(gauss_newton_within(jnp.asarray(g_), jnp.asarray(H_), jnp.asarray(f), dof, st))  # noqa: E731
    assert within(g, H, tol * (1 + 1e-6)) and not within(g, H, tol * (1 - 1e-6))
    B = M[:, :3] @ rng.standard_normal((3, 4))  # rank 3
    Hr = B.T @ B
    gr = Hr @ rng.standard_normal(4)  # in the range of Hr, as J^T r is in that of J^T J
    tol_r = np.sqrt((gr @ np.linalg.pinv(Hr, hermitian=True) @ gr) * dof / (2 * f))
    assert within(gr, Hr, tol_r * (1 + 1e-6)) and not within(gr, Hr, tol_r * (1 - 1e-6))
    # A weak but determined direction (eigenvalue 1e-9 of the largest, singular value 3e-5: above
    # the report's rank cut of 1e-7) counts in full; numpy's solve in float64 carries it to ~1e-7.
    Q = np.linalg.qr(rng.standard_normal((4, 4)))[0]
    Hw = (Q * np.array([2.0, 1.0, 0.5, 1e-9])) @ Q.T
    gw = rng.standard_normal(4)
    tol_w = np.sqrt((gw @ np.linalg.solve(Hw, gw)) * dof / (2 * f))
    assert within(gw, Hw, tol_w * (1 + 1e-4)) and not within(gw, Hw, tol_w * (1 - 1e-4))
    # Frozen entries (fitting.normal.masked: g zeroed, 1 on H's diagonal) add nothing: the free block's rule.
    m = np.array([True, False, True, True])
    gm, Hm = (np.asarray(x) for x in masked(jnp.asarray(g), jnp.asarray(H), jnp.asarray(m)))
    free = np.ix_(m, m)
    tol_m = np.sqrt((g[m] @ np.linalg.solve(H[free], g[m])) * dof / (2 * f))
    assert within(gm, Hm, tol_m * (1 + 1e-6)) and not within(gm, Hm, tol_m * (1 - 1e-6))
    # float32: a well-resolved H follows the same rule (to float32's rounding); an eigenvalue
    # between the rank cut and float32's resolution (1e-7 of the largest, against 10 p eps =
    # 4.8e-6) makes it False at any sigma_tol: the tolerances decide.
    within32 = lambda g_, H_, st: bool(
        gauss_newton_within(jnp.asarray(g_, jnp.float32), jnp.asarray(H_, jnp.float32), jnp.float32(f), dof, st)
    )  # noqa: E731
    H4 = (Q * np.array([2.0, 1.0, 0.5, 0.25])) @ Q.T
    tol_4 = np.sqrt((gw @ np.linalg.solve(H4, gw)) * dof / (2 * f))
    assert within32(gw, H4, tol_4 * (1 + 1e-3)) and not within32(gw, H4, tol_4 * (1 - 1e-3))
    H7 = (Q * np.array([2.0, 1.0, 0.5, 1e-7])) @ Q.T
    assert not within32(gw, H7, 1e6) and within(gw, H7, 1e6)
    # Off, and not finite: False.
    assert not within(np.zeros(4), H, 0.0) and not within(g, H, 0.0)
    assert not within(np.array([np.nan, 0.0, 0.0, 0.0]), H, 1e3)
    assert not within(g, np.where(np.eye(4) > 0, np.nan, H), 1e3)
    assert not bool(gauss_newton_within(jnp.asarray(g), jnp.asarray(H), jnp.asarray(np.inf), dof, 1e3))


def test_the_statistical_stop_stays_within_sigma_tol_of_the_tight_minimum():
    """A large-residual problem (noise 0.3 on a decay plus a sine: Gauss-Newton converges only
    linearly there): the solve with ``sigma_tol = 0.01`` stops in fewer steps than the tight
    tolerances alone, and every parameter lies within 0.01 of its standard error (``s^2 H^-1``,
    ``s^2 = |r|^2 / dof`` at the tight minimum) of the tight solve's."""
    t = jnp.linspace(0.0, 4.0, 40)
    y = 2.0 * jnp.exp(-1.3 * t) + 0.3 * jnp.asarray(np.random.default_rng(0).standard_normal(40))
    residual = lambda p: p[0] * jnp.exp(-p[1] * t) + p[2] * jnp.sin(p[3] * t) - y  # noqa: E731

    def fn(p, args):
        r, J = residual(p), jax.jacfwd(residual)(p)
        return 0.5 * r @ r, (J.T @ r, J.T @ J)

    p0, dof = jnp.array([1.0, 0.5, 0.1, 1.0]), 40.0 - 4.0
    tight, stat = (
        optx.minimise(fn, NormalLM(rtol=1e-12, atol=1e-14, sigma_tol=st, dof=dof), p0, has_aux=True, max_steps=500) for st in (0.0, 0.01)
    )
    steps = int(stat.stats["num_steps"]), int(tight.stats["num_steps"])
    assert steps[0] < steps[1], steps
    assert bool(stat.state.statistical) and not bool(tight.state.statistical)  # which test stopped each
    r = np.asarray(residual(tight.value))
    J = np.asarray(jax.jacfwd(residual)(tight.value))
    se = np.sqrt(np.diag((r @ r / dof) * np.linalg.inv(J.T @ J)))
    assert np.all(np.abs(np.asarray(stat.value - tight.value)) <= 0.01 * se), (stat.value, tight.value, se)


CAUCHY_CASES = [
    # (rtol, atol, y, y_diff, f, f_diff): converged, not converged in y, not in f, a boundary
    # (norm exactly 1: not < 1), zeros with atol 0 (0/0 = NaN: not converged), a pytree y.
    (1e-8, 1e-10, jnp.array([1.0, -2.0, 3.0]), jnp.array([1e-10, 0.0, -2e-9]), jnp.array(5.0), jnp.array(-1e-9)),
    (1e-8, 1e-10, jnp.array([1.0, -2.0, 3.0]), jnp.array([1e-6, 0.0, 0.0]), jnp.array(5.0), jnp.array(0.0)),
    (1e-8, 1e-10, jnp.array([1.0, -2.0, 3.0]), jnp.array([0.0, 0.0, 0.0]), jnp.array(5.0), jnp.array(1e-6)),
    (0.5, 0.0, jnp.array([2.0]), jnp.array([1.0]), jnp.array(4.0), jnp.array(0.0)),
    (1e-3, 0.0, jnp.array([0.0, 0.0]), jnp.array([0.0, 0.0]), jnp.array(0.0), jnp.array(0.0)),
    (
        1e-5,
        1e-7,
        {"a": jnp.array([1.0, 2.0]), "b": jnp.array(-3.0)},
        {"a": jnp.array([1e-6, 0.0]), "b": jnp.array(2e-5)},
        jnp.array(1.0),
        jnp.array(1e-8),
    ),
    (
        1e-5,
        1e-7,
        {"a": jnp.array([1.0, 2.0]), "b": jnp.array(-3.0)},
        {"a": jnp.array([1e-6, 0.0]), "b": jnp.array(4e-5)},
        jnp.array(1.0),
        jnp.array(1e-8),
    ),
]


# Worked out by hand from the rule norm(|diff| / (atol + rtol |ref|)) < 1 for y and for f:
# 1: max(1e-10/1.0e-8, 0, 2e-9/3e-8) = 0.067 and 1e-9/5e-8 = 0.02: converged. 2: 1e-6/1e-8 = 100 in y.
# 3: 1e-6/5e-8 = 20 in f. 4: 1/(0.5*2) = 1, not < 1. 5: 0/0 = NaN, never < 1. 6: y: 1e-6/1.01e-5,
# 2e-5/3.01e-5 = 0.66 (rms 0.39); f: 1e-8/1.01e-5: converged. 7: 4e-5/3.01e-5 = 1.33 (rms 0.77 with
# the other leaves: (0.099^2 + 0 + 1.33^2)/3 = 0.59): not converged for max_norm, converged for rms.
CAUCHY_EXPECTED = {
    "max": [True, False, False, False, False, True, False],
    "rms": [True, False, False, False, False, True, True],
}


@pytest.mark.parametrize("case", range(len(CAUCHY_CASES)))
def test_cauchy_converged_follows_the_documented_rule(case):
    rtol, atol, y, y_diff, f, f_diff = CAUCHY_CASES[case]
    for name, norm in (("max", optx.max_norm), ("rms", optx.rms_norm)):
        ours = cauchy_converged(rtol, atol, norm, y, y_diff, f, f_diff)
        assert ours.shape == () and ours.dtype == jnp.bool_
        assert bool(ours) is CAUCHY_EXPECTED[name][case], (case, name)
        assert bool(jax.jit(cauchy_converged, static_argnums=2)(rtol, atol, norm, y, y_diff, f, f_diff)) is bool(ours)


def test_filter_cond_takes_the_branch_and_keeps_non_array_leaves():
    # Operands and outputs with non-array leaves (a function, a string, None) beside arrays.
    operands = ({"x": jnp.array([1.0, 2.0]), "name": "state", "fn": jnp.sin}, jnp.array(3.0))

    def true_fun(state, s):
        return {"x": state["x"] * s, "name": state["name"], "fn": state["fn"]}, s + 1.0, None

    def false_fun(state, s):
        return {"x": state["x"] - s, "name": state["name"], "fn": state["fn"]}, s - 1.0, None

    for pred in (True, False):
        # filter_jit: the non-array leaves are static.
        jitted = eqx.filter_jit(lambda p, ops: filter_cond(p, true_fun, false_fun, *ops))(jnp.asarray(pred), operands)
        eager = filter_cond(jnp.asarray(pred), true_fun, false_fun, *operands)
        with jax.disable_jit():  # lax.cond then runs only the branch taken
            unjitted = filter_cond(jnp.asarray(pred), true_fun, false_fun, *operands)
        for got in (jitted, eager, unjitted):
            assert got[0]["name"] == "state" and got[0]["fn"] is jnp.sin and got[2] is None
            np.testing.assert_array_equal(got[0]["x"], [3.0, 6.0] if pred else [-2.0, -1.0])
            np.testing.assert_array_equal(got[1], 4.0 if pred else 2.0)


def test_filter_cond_rejects_branches_with_different_static_outputs():
    with pytest.raises(ValueError, match="non-array"):
        filter_cond(jnp.asarray(True), lambda x: (x, "a"), lambda x: (x, "b"), jnp.array(1.0))


@pytest.mark.slow  # two full fits; every default fit runs the accumulated path
def test_fit_accumulated_equals_full_residual_lm():
    scenes, targets = _views(((12, 10), (12, 10)))
    # sigma_tol 0: both solves run to the tolerances (the statistical stop is the accumulated
    # path's alone, and would leave it up to 0.01 standard errors from the other's minimum).
    kw = dict(init=dict(eta=[0.67, 0.67, 0.67], bias=0.1, scale=0.9, power=2.0), strategy="local", sigma_tol=0.0)
    a = fitting.fit(scenes, targets, accumulate=True, **kw)
    b = fitting.fit(scenes, targets, accumulate=False, **kw)
    assert "normal equations" in a.strategy[0]
    # Same minimum (the 0.01 perturbation makes it a non-zero-residual problem).
    np.testing.assert_allclose(np.asarray(a.params.eta), np.asarray(b.params.eta), atol=1e-7)
    for k in ("bias", "scale", "power"):
        np.testing.assert_allclose(float(getattr(a.params, k)), float(getattr(b.params, k)), atol=1e-6)
    np.testing.assert_allclose(a.cost, b.cost, rtol=1e-8)
    # Standard errors from J^T J accumulated per view equal those from the full Jacobian.
    for k in ("bias", "scale", "power"):
        np.testing.assert_allclose(a.stderr[k], b.stderr[k], rtol=1e-4)
    np.testing.assert_allclose(a.stderr["eta"], b.stderr["eta"], rtol=1e-4)


def test_accumulate_needs_lm_and_l2():
    scenes, targets = _views(((8, 8),))
    with pytest.raises(diffenv.InputError, match="accumulate.*'lm'"):
        fitting.fit(scenes, targets, solver="gn", accumulate=True)


SHARDED = textwrap.dedent(
    """
    import math, jax, numpy as np, jax.numpy as jnp
    assert len(jax.devices()) == 2, jax.devices()
    import diffenv, fitting, jax.flatten_util
    from fitting.normal import normal_equations, stack_views
    from fitting.params import ParamSpace
    from fitting.problem import Problem
    truth = diffenv.Dispersion(jnp.array([0.66, 0.67, 0.68]), 0.1, 0.9, 2.0)
    env = diffenv.procedural_envmap(16, "checker")
    scenes, targets = [], []
    for i in range(3):
        a = 2 * math.pi * i / 3
        cam = diffenv.Camera.look_at((3.5 * math.sin(a), 0.4, 3.5 * math.cos(a)), (0, 0, 0), (0, 1, 0), 35, 16, 12)
        s = diffenv.Scene(cam, diffenv.Sphere(), env, "dispersion", edges="seamless")
        scenes.append(s)
        targets.append(np.asarray(diffenv.render(s, truth)) + 0.01 * np.cos(np.arange(16 * 12 * 3)).reshape(12, 16, 3))
    problem = Problem.build(scenes, targets)
    space = ParamSpace.build("dispersion")
    z = space.theta_to_z(space.init_theta(dict(eta=[0.7, 0.69, 0.71], bias=0.12, scale=0.8, power=1.7)))
    u, unravel = jax.flatten_util.ravel_pytree(z)
    mat = lambda zz: space.material(space.z_to_theta(zz), space.fixed_arrays())
    one = jax.jit(lambda v, w: normal_equations(mat, v, w, True))(z, stack_views(problem, 1))
    two = jax.jit(lambda v, w: normal_equations(mat, v, w, True))(z, stack_views(problem, 2))
    for a, b in zip(one, two):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-13)
    kw = dict(init=dict(eta=[0.67, 0.67, 0.67], bias=0.1, scale=0.9, power=2.0), strategy="local")
    r1 = fitting.fit(scenes, targets, devices=1, **kw)
    r2 = fitting.fit(scenes, targets, **kw)
    assert "2 device(s)" in r2.strategy[0], r2.strategy[0]
    np.testing.assert_allclose(np.asarray(r1.params.eta), np.asarray(r2.params.eta), atol=1e-9)
    np.testing.assert_allclose(r1.cost, r2.cost, rtol=1e-9)
    print("SHARDED OK")
    """
)


# ~35 s on 2 cores (a subprocess with 2 emulated devices compiling the sharded fit): -m slow.
@pytest.mark.slow
def test_sharded_normal_equations_and_fit_equal_one_device():
    # The psum over devices reorders float additions: equal to ~1e-15 relative; 1e-11 leaves
    # room for the LM iterates to differ by rounding while a wrong shard (a view lost or
    # counted twice) would change the terms by O(1/3).
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu", JAX_ENABLE_X64="1")
    out = subprocess.run([sys.executable, "-c", SHARDED], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "SHARDED OK" in out.stdout


def test_the_solver_state_is_strongly_typed_so_the_command_line_keeps_its_programs():
    """diffenv.exported does not keep a program with a weakly typed output (it would come back
    strongly typed): the normal-equations init and step must return none, or a warm ``diffenv fit``
    traces its largest program again."""
    from fitting import local

    scenes, targets = _views(((12, 10),))
    views = stack_views(Problem.build(scenes, targets, model="dispersion"), 1)
    space, z, _ = _space_and_point()
    args = (space.fixed_arrays(), space, local.free_mask(space, space.free), jnp.asarray(1e-6), jnp.asarray(1e-8))
    args += ((jnp.asarray(0.01, jnp.float64), jnp.asarray(100.0, jnp.float64)),)  # sigma_tol, dof as local_solve passes them
    u, state = local._normal_init(views, z, *args)
    step = eqx.filter_eval_shape(local._normal_step.__wrapped__, views, z, u, state, *args)
    for name, out in (("init", (u, state)), ("step", step)):
        weak = [jax.tree_util.keystr(p) for p, v in jax.tree_util.tree_leaves_with_path(out) if getattr(v, "weak_type", False)]
        assert not weak, f"{name}: weakly typed {weak}"
