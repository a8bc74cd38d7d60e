"""Tests of ``fitting``: recovery of material parameters, uncertainty, identifiability, solvers.

Everything runs in float64 (``conftest`` enables x64) on small images that share one shape
(32x32, a 32^2-face procedural cube map), so the jitted solves compile once per parameter space
and are reused across tests.

Tolerances:
* Noise-free recovery, ``1e-4`` absolute (the brief's figure): the targets are float64 renders of
  the same model, so the exact truth is a zero-residual minimum; LM converges quadratically there
  and lands within ~1e-10 of it (the rtol/atol of the solver), far inside 1e-4. Truth values are
  chosen off the eta scan grid (0.40, 0.41, ... and its 0.0025 refinement) so the final local
  solve has real work to do.
* Everything else states its own tolerance where it is used.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import diffenv
import fitting
from diffenv import InputError
from fitting import ParamSpace
from fitting.params import BOUNDS, PLAUSIBLE

SIZE = 32
ENV = diffenv.procedural_envmap(32, "studio")
SPHERE = diffenv.Sphere([0.0, 0.0, 0.0], 1.0)
CAM_A = diffenv.Camera.look_at([0.0, 0.5, 4.0], [0, 0, 0], [0, 1, 0], 38.0, SIZE, SIZE)
CAM_B = diffenv.Camera.look_at([2.8, 0.8, 2.8], [0, 0, 0], [0, 1, 0], 38.0, SIZE, SIZE)
LIGHT = diffenv.Light([1.0, 1.0, 1.0], [1.0, 1.0, 1.0], "directional")

_render = eqx.filter_jit(diffenv.render)

# Truths (off the eta scan grid, see the module docstring).
DISP_TRUTH = {"eta": [0.6613, 0.6718, 0.6839], "bias": 0.1, "scale": 0.9, "power": 2.0}
FRESNEL_TRUTH = {"eta": 0.7137, "bias": 0.05, "scale": 1.2, "power": 3.0}
GLASS_TRUTH = {"eta": 0.6873}
GLOSSY_TRUTH = {"w": 0.4, "ambient": [0.05, 0.05, 0.05], "diffuse": [0.6, 0.3, 0.2], "specular": [0.4, 0.4, 0.4], "shininess": 24.0}

# Non-trivial starts inside the plausible box (fitting.PLAUSIBLE): eta [0.5, 0.95], bias [0, 0.5],
# scale [0, 2], power [0.5, 8]; per-channel etas deliberately unordered and far from the truth.
FRESNEL_STARTS = [
    {"eta": 0.55, "bias": 0.4, "scale": 0.3, "power": 6.0},
    {"eta": 0.90, "bias": 0.02, "scale": 1.8, "power": 0.8},
    {"eta": 0.78, "bias": 0.25, "scale": 1.2, "power": 4.0},
]
DISP_STARTS = [
    {"eta": [0.55, 0.90, 0.70], "bias": 0.4, "scale": 0.3, "power": 6.0},
    {"eta": [0.90, 0.60, 0.52], "bias": 0.02, "scale": 1.8, "power": 0.8},
    {"eta": [0.80, 0.80, 0.80], "bias": 0.25, "scale": 1.2, "power": 4.0},
]
GLOSSY_STARTS = [
    {"w": 0.7, "ambient": 0.2, "diffuse": 0.3, "specular": 0.1, "shininess": 8.0},
    {"w": 0.2, "ambient": 0.0, "diffuse": 0.8, "specular": 0.8, "shininess": 50.0},
    {},  # the defaults of fitting.params.DEFAULT_INIT
]
RECOVERY_ATOL = 1e-4
# Moderate starts for tests of something other than the global strategy (local solves only).
NEAR = {"eta": 0.70, "bias": 0.1, "scale": 1.0, "power": 2.5}
DISP_NEAR = {"eta": [0.65, 0.68, 0.69], "bias": 0.15, "scale": 1.0, "power": 2.5}


def scene(model, camera=CAM_A, env=ENV):
    lights = (LIGHT,) if model == "glossy" else ()
    return diffenv.Scene(camera, SPHERE, env, model, filter="bilinear", edges="seamless", lights=lights)


def target(model, truth, camera=CAM_A, noise=0.0, seed=0, env=ENV):
    img = np.asarray(_render(scene(model, camera, env), diffenv.make_params(model, truth)), dtype=np.float64)
    if noise:
        img = img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return img


def max_abs_err(result, truth):
    got = result.params_dict
    return {k: float(np.max(np.abs(np.asarray(got[k], dtype=float) - np.asarray(v, dtype=float)))) for k, v in truth.items()}


def assert_recovered(result, truth, atol=RECOVERY_ATOL, what=""):
    err = max_abs_err(result, truth)
    bad = {k: e for k, e in err.items() if not e <= atol}
    assert not bad, f"{what}: not recovered to {atol:g}: errors {err}; got {result.params_dict}; log {result.strategy}"


@pytest.fixture(scope="module")
def disp_target():
    return target("dispersion", DISP_TRUTH)


@pytest.fixture(scope="module")
def fresnel_target():
    return target("fresnel", FRESNEL_TRUTH)


@pytest.fixture(scope="module")
def disp_noisy():
    """Dispersion target with Gaussian pixel noise sigma 0.01 (fixed seed) and its fit."""
    img = target("dispersion", DISP_TRUTH, noise=0.01, seed=7)
    return img, fitting.fit(scene("dispersion"), img, init=DISP_STARTS[2])


# -- recovery from noise-free targets ------------------------------------------------------------
@pytest.mark.parametrize("start", range(3))
def test_recovers_dispersion(disp_target, start):
    res = fitting.fit(scene("dispersion"), disp_target, init=DISP_STARTS[start])
    assert_recovered(res, DISP_TRUTH, what=f"dispersion from start {start}")
    assert res.result == "successful"
    assert res.flags == {}


@pytest.mark.parametrize("start", range(3))
@pytest.mark.slow  # fresnel fits stay in the default run via test_solvers and test_free_restricts
def test_recovers_fresnel(fresnel_target, start):
    res = fitting.fit(scene("fresnel"), fresnel_target, init=FRESNEL_STARTS[start])
    assert_recovered(res, FRESNEL_TRUTH, what=f"fresnel from start {start}")
    assert np.shape(res.params.eta) == ()  # a fresnel scene fits one scalar eta


@pytest.mark.slow  # glass fits stay in the default run via test_fit_verdict
def test_recovers_glass_eta_only():
    img = target("glass", GLASS_TRUTH)
    for s in FRESNEL_STARTS:
        res = fitting.fit(scene("glass"), img, init={"eta": s["eta"]})
        assert_recovered(res, GLASS_TRUTH, what=f"glass from eta {s['eta']}")
        # Model only what the scene requires: glass carries eta and nothing else.
        assert res.labels == ["eta"]
        assert set(res.params_dict) == {"eta"} and set(res.stderr) == {"eta"}


def test_recovers_glossy():
    img = target("glossy", GLOSSY_TRUTH)
    for i, s in enumerate(GLOSSY_STARTS):
        res = fitting.fit(scene("glossy"), img, init=s)
        assert_recovered(res, GLOSSY_TRUTH, what=f"glossy from start {i}")
        assert set(res.params_dict) == set(GLOSSY_TRUTH)


@pytest.mark.slow
def test_recovers_dispersion_on_checker_map():
    """The rough checkered map of MEASUREMENTS.md (small here): the default scan strategy still recovers."""
    env = diffenv.procedural_envmap(32, "checker")
    img = target("dispersion", DISP_TRUTH, env=env)
    for i, s in enumerate(DISP_STARTS):
        res = fitting.fit(scene("dispersion", env=env), img, init=s)
        assert_recovered(res, DISP_TRUTH, what=f"checker dispersion from start {i}")


# -- noisy targets: the truth lies within the reported uncertainty -------------------------------
def test_noisy_truth_within_three_stderr(disp_noisy):
    _, res = disp_noisy
    got, se = res.params_dict, res.stderr
    assert set(se) == set(DISP_TRUTH)
    for k, v in DISP_TRUTH.items():
        g, s, t = np.atleast_1d(got[k]), np.atleast_1d(se[k]), np.atleast_1d(v)
        assert np.all(np.isfinite(s)) and np.all(s > 0), f"{k}: stderr {s}"
        z = np.abs(g - t) / s
        assert np.all(z <= 3.0), f"{k}: fitted {g}, truth {t}, stderr {s}: |error|/stderr = {z}"
    # rmse estimates the noise level: sigma 0.01 over ~3000 residuals, ~2.5% relative spread.
    assert 0.009 < res.rmse < 0.011


def test_the_statistical_stop_moves_no_parameter_by_a_hundredth_of_its_stderr(disp_noisy):
    """The default fit (``sigma_tol = 0.01``) against the same fit run to the tolerances alone
    (``sigma_tol = 0``): the statistical stop ends the joint solve earlier (measured: 4 steps
    against 7), and no parameter differs by more than 0.01 of its standard error."""
    img, res = disp_noisy
    tight = fitting.fit(scene("dispersion"), img, init=DISP_STARTS[2], sigma_tol=0.0)
    assert res.steps < tight.steps
    assert "within 0.01 standard errors" in res.strategy[-1] and "standard errors" not in tight.strategy[-1]
    for k in DISP_TRUTH:
        d = np.abs(np.atleast_1d(res.params_dict[k]) - np.atleast_1d(tight.params_dict[k]))
        assert np.all(d <= 0.01 * np.atleast_1d(tight.stderr[k])), (k, d, tight.stderr[k])


# -- the parameter set is what the scene requires ------------------------------------------------
def test_mirror_has_nothing_to_fit():
    img = np.asarray(_render(scene("mirror"), None))
    res = fitting.fit(scene("mirror"), img)
    assert res.params_dict == {} and res.stderr == {} and res.labels == [] and res.flags == {}
    assert res.interrupted is False and res.steps == 0
    d = res.to_json()
    assert d["params"] == {} and d["stderr"] == {}
    json.dumps(d, allow_nan=False)


@pytest.mark.parametrize("kw", [{"fixed": {"eta": 0.7}}, {"free": ["eta"]}, {"init": {"eta": 0.7}}])
def test_mirror_rejects_eta(kw):
    img = np.zeros((SIZE, SIZE, 3))
    with pytest.raises(InputError) as e:
        fitting.fit(scene("mirror"), img, **kw)
    assert "eta" in str(e.value)


@pytest.mark.slow  # held parameters stay in the default run via test_free_restricts_and_holds_the_rest_at_init
def test_fixed_parameters_stay_exact(fresnel_target):
    res = fitting.fit(scene("fresnel"), fresnel_target, init=NEAR, fixed={"power": 3.0}, strategy="local")
    assert float(res.params.power) == 3.0  # exactly: a fixed value is never transformed
    assert res.stderr["power"] == 0.0
    assert "power" not in res.labels and res.fixed == {"power": 3.0}
    assert_recovered(res, FRESNEL_TRUTH, what="fresnel with power fixed at the truth")


def test_free_restricts_and_holds_the_rest_at_init(fresnel_target):
    # Only eta moves; bias/scale/power are held at their init values (here the truth).
    init = {"eta": 0.6, "bias": 0.05, "scale": 1.2, "power": 3.0}
    res = fitting.fit(scene("fresnel"), fresnel_target, init=init, free=["eta"], strategy="local")
    assert res.labels == ["eta"]
    for k in ("bias", "scale", "power"):
        assert float(getattr(res.params, k)) == init[k], k
        assert res.stderr[k] == 0.0
    assert abs(float(res.params.eta) - FRESNEL_TRUTH["eta"]) <= RECOVERY_ATOL


def test_free_unknown_name_raises():
    with pytest.raises(InputError, match="w"):
        fitting.fit(scene("fresnel"), np.zeros((SIZE, SIZE, 3)), free=["eta", "w"])


# -- identifiability -----------------------------------------------------------------------------
@pytest.mark.slow  # identifiability flags stay in the default run via test_eta_flagged_when_bias_fixed_at_one
def test_power_flagged_when_scale_fixed_at_zero(fresnel_target):
    res = fitting.fit(scene("fresnel"), fresnel_target, init=FRESNEL_STARTS[2], fixed={"scale": 0.0}, strategy="local")
    assert "power" in res.flags, res.flags
    assert "eta" not in res.flags and "bias" not in res.flags
    assert res.stderr["power"] == math.inf


@pytest.mark.slow  # identifiability flags stay in the default run via test_eta_flagged_when_bias_fixed_at_one
def test_power_flagged_when_scale_fitted_to_zero():
    img = target("fresnel", {"eta": 0.7137, "bias": 0.2, "scale": 0.0, "power": 3.0})
    res = fitting.fit(scene("fresnel"), img, init={"eta": 0.70, "bias": 0.1, "scale": 1.0, "power": 2.5}, strategy="local")
    assert abs(float(res.params.scale)) < 1e-8
    assert "power" in res.flags, res.flags


def test_eta_flagged_when_bias_fixed_at_one(fresnel_target):
    # bias = 1 and scale >= 0: w = clamp(1 + scale*pow(...)) = 1 everywhere, refraction invisible.
    res = fitting.fit(scene("fresnel"), fresnel_target, fixed={"bias": 1.0}, init={"scale": 0.5}, strategy="local")
    assert "eta" in res.flags, res.flags
    assert res.stderr["eta"] == math.inf
    assert res.stderr["bias"] == 0.0
    json.dumps(res.to_json(), allow_nan=False)  # infinite stderr become null in JSON


def test_well_posed_fit_has_no_flags(disp_noisy):
    _, res = disp_noisy
    assert res.flags == {}
    assert math.isfinite(res.condition_number) and res.condition_number >= 1.0
    assert res.rank == len(res.labels) == 6


# -- uncertainty ---------------------------------------------------------------------------------
def test_stderr_matches_finite_difference_jacobian(disp_noisy):
    """Independent: numpy central differences of the residual at the solution, J^T J, s^2 = RSS/(n - p).

    Tolerance 1e-5 relative. Central differences with h = 1e-6 in float64: truncation
    ~h^2 |r'''| ~ 1e-12 and rounding ~eps |r| / h ~ 1e-16 / 1e-6 = 1e-10 per entry; the measured
    agreement is ~2e-10 (h = 1e-5: 7e-11, h = 1e-7: 2e-9, the rounding trend). Bilinear lookups
    are only piecewise smooth: a pixel whose ray crossed a texel boundary within +-h would change
    J^T J by ~1/3000 and fail this check; none does for these fixed inputs. A wrong variance
    formula (s^2 missing, wrong dof, the transform Jacobian left out) is off by percent or more.
    """
    img, res = disp_noisy
    sc = scene("dispersion")
    p0 = res.params_dict
    theta = np.array(p0["eta"] + [p0["bias"], p0["scale"], p0["power"]], dtype=np.float64)

    def resid(v):
        m = {"eta": v[:3], "bias": v[3], "scale": v[4], "power": v[5]}
        return (np.asarray(_render(sc, diffenv.make_params("dispersion", m)), dtype=np.float64) - img).ravel()

    r0 = resid(theta)
    h = 1e-6
    J = np.empty((r0.size, theta.size))
    for j in range(theta.size):
        e = np.zeros_like(theta)
        e[j] = h
        J[:, j] = (resid(theta + e) - resid(theta - e)) / (2 * h)
    n, p = r0.size, theta.size
    s2 = float(r0 @ r0) / (n - p)
    cov = s2 * np.linalg.inv(J.T @ J)
    se_fd = np.sqrt(np.diag(cov))
    se = np.array(res.stderr["eta"] + [res.stderr["bias"], res.stderr["scale"], res.stderr["power"]])
    np.testing.assert_allclose(se, se_fd, rtol=1e-5, err_msg="stderr vs numpy FD-Jacobian stderr")
    corr_fd = cov / np.outer(se_fd, se_fd)
    np.testing.assert_allclose(res.correlation, corr_fd, rtol=0, atol=1e-5, err_msg="correlation vs FD")
    # RSS/cost reported consistently.
    np.testing.assert_allclose(2 * res.cost, float(r0 @ r0), rtol=1e-9)
    np.testing.assert_allclose(res.rmse, math.sqrt(float(r0 @ r0) / n), rtol=1e-9)


def test_correlation_symmetric_unit_diagonal(disp_noisy):
    _, res = disp_noisy
    C = np.asarray(res.correlation)
    assert C.shape == (6, 6)
    np.testing.assert_allclose(C, C.T, atol=1e-12)
    np.testing.assert_allclose(np.diag(C), 1.0, atol=1e-12)
    assert np.all(np.abs(C) <= 1.0 + 1e-12)


# -- views and masks -----------------------------------------------------------------------------
@pytest.mark.slow
def test_two_views_fit_jointly():
    imgs = [target("dispersion", DISP_TRUTH, CAM_A), target("dispersion", DISP_TRUTH, CAM_B)]
    scenes = [scene("dispersion", CAM_A), scene("dispersion", CAM_B)]
    # A local solve from a moderate start keeps this test to one compile of the two-view problem;
    # the global strategy over two views is exercised by the slow test below.
    res = fitting.fit(scenes, imgs, init=DISP_NEAR, strategy="local")
    assert_recovered(res, DISP_TRUTH, what="two views")
    assert res.num_residuals == 2 * SIZE * SIZE * 3
    # Each view is matched (the residual of the joint fit is ~0 in both).
    for sc, img in zip(scenes, imgs, strict=True):
        assert np.max(np.abs(np.asarray(_render(sc, res.params)) - img)) < 1e-8


@pytest.mark.slow
def test_two_views_global_strategy():
    imgs = [target("dispersion", DISP_TRUTH, CAM_A), target("dispersion", DISP_TRUTH, CAM_B)]
    res = fitting.fit([scene("dispersion", CAM_A), scene("dispersion", CAM_B)], imgs, init=DISP_STARTS[0])
    assert_recovered(res, DISP_TRUTH, what="two views, scan")


def test_mismatched_views_raise():
    with pytest.raises(InputError):
        fitting.fit([scene("dispersion", CAM_A), scene("dispersion", CAM_B)], [np.zeros((SIZE, SIZE, 3))] * 3)
    with pytest.raises(InputError, match="targets"):
        fitting.fit(scene("dispersion"), np.zeros((SIZE, SIZE + 1, 3)))


def test_masked_pixels_do_not_influence_the_fit(disp_target):
    mask = np.ones((SIZE, SIZE))
    mask[:, : SIZE // 3] = 0.0  # a third of the image, sphere included
    mask[5:9, 20:30] = 0.0
    garbage = disp_target.copy()
    rng = np.random.default_rng(3)
    garbage[mask == 0] = rng.uniform(-50.0, 50.0, (int((mask == 0).sum()), 3))
    # An HDR capture's dead or clipped pixels: NaN/Inf are allowed where the weight is 0.
    garbage[6, 21] = [math.nan, math.inf, -math.inf]
    garbage[0, 0, 1] = math.nan
    sc = scene("dispersion")
    clean = fitting.fit(sc, disp_target, init=DISP_STARTS[1], masks=[mask])
    dirty = fitting.fit(sc, garbage, init=DISP_STARTS[1], masks=[mask[..., None]])
    assert_recovered(dirty, DISP_TRUTH, what="masked garbage")
    # Weight 0 multiplies the garbage by exactly 0: the two fits do identical arithmetic.
    for k in DISP_TRUTH:
        np.testing.assert_allclose(np.asarray(dirty.params_dict[k]), np.asarray(clean.params_dict[k]), rtol=0, atol=1e-12, err_msg=k)
    assert dirty.num_residuals == int(mask.sum()) * 3
    # Without the mask the garbage ruins the fit (the check above is not vacuous).
    # (The NaN/Inf replaced: unmasked, they are an error, test_nan_target_raises.)
    assert fitting.fit(sc, np.nan_to_num(garbage, posinf=50.0, neginf=-50.0), init=DISP_STARTS[1], strategy="local").rmse > 1.0


def test_mask_of_wrong_size_raises(disp_target):
    with pytest.raises(InputError, match="mask"):
        fitting.fit(scene("dispersion"), disp_target, masks=[np.ones((SIZE, SIZE - 1))])


@pytest.mark.parametrize("bad", [math.nan, -1.0, math.inf])
def test_mask_with_bad_weights_raises(disp_target, bad):
    mask = np.ones((SIZE, SIZE))
    mask[2, 3] = bad
    with pytest.raises(InputError) as e:
        fitting.fit(scene("dispersion"), disp_target, masks=[mask])
    assert e.value.field == "masks[0]"


def test_nan_target_raises(disp_target):
    bad = disp_target.copy()
    bad[1, 2, 0] = math.nan
    with pytest.raises(InputError, match="NaN"):
        fitting.fit(scene("dispersion"), bad)


def test_nan_target_where_the_mask_gives_weight_raises(disp_target):
    """A non-finite value is allowed only where the weight is 0: a mask that weighs its pixel (here
    a 3-channel mask whose mean there is 1/3) does not hide it."""
    bad = disp_target.copy()
    bad[1, 2, 0] = math.inf
    mask = np.ones((SIZE, SIZE, 3))
    mask[1, 2] = [0.0, 0.0, 1.0]
    with pytest.raises(InputError, match="1 NaN/Inf value.*where the mask gives weight") as e:
        fitting.Problem.build(scene("dispersion"), bad, [mask])
    assert e.value.field == "targets[0]"
    mask[1, 2] = 0.0
    problem = fitting.Problem.build(scene("dispersion"), bad, [mask])
    assert np.all(np.isfinite(np.asarray(problem.targets[0])))


def test_targets_are_checked_before_any_geometry_pass(disp_target, monkeypatch):
    """A bad target in the last view fails before the earlier views' passes are computed (each
    compiles a program: seconds at 256x256)."""
    import fitting.problem

    def no_pass(scene):
        raise AssertionError("a geometry pass was computed before the targets were checked")

    monkeypatch.setattr(fitting.problem, "view_pass", no_pass)
    bad = disp_target.copy()
    bad[4, 4, 2] = math.nan
    with pytest.raises(InputError) as e:
        fitting.Problem.build([scene("dispersion")] * 2, [disp_target, bad])
    assert e.value.field == "targets[1]"


def test_float32_targets_beyond_its_range_are_an_error_only_where_weighed(disp_target):
    """In float32 a finite 1e39 becomes Inf: an error where the pixel weighs, and 0 (no NaN cost)
    where its weight is 0."""
    with jax.enable_x64(False):
        sc = jax.tree.map(lambda x: x.astype(jnp.float32) if eqx.is_inexact_array(x) else x, scene("dispersion"))
        big = disp_target.copy()
        big[2, 2] = 1e39
        with pytest.raises(InputError, match="beyond the range of float32"):
            fitting.Problem.build(sc, big)
        mask = np.ones((SIZE, SIZE))
        mask[2, 2] = 0.0
        problem = fitting.Problem.build(sc, big, [mask])
        assert problem.targets[0].dtype == jnp.float32
        assert np.all(np.isfinite(np.asarray(problem.targets[0])))


# -- solvers and strategies ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "solver,loss",
    [
        ("lm", "l2"),
        pytest.param("gn", "l2", marks=pytest.mark.slow),
        pytest.param("dogleg", "l2", marks=pytest.mark.slow),
        pytest.param("bfgs", "l2", marks=pytest.mark.slow),
        pytest.param("bfgs", "huber", marks=pytest.mark.slow),
    ],
)
def test_solvers(fresnel_target, solver, loss):
    res = fitting.fit(scene("fresnel"), fresnel_target, init=NEAR, strategy="local", solver=solver, loss=loss)
    # bfgs is a general minimiser (no Gauss-Newton model): noise-free it stops within ~1e-10.
    assert_recovered(res, FRESNEL_TRUTH, what=f"{solver}/{loss}")
    assert isinstance(res.solution, optx.Solution)
    assert res.result == "successful"


def test_robust_loss_needs_bfgs(fresnel_target):
    with pytest.raises(InputError, match="bfgs"):
        fitting.fit(scene("fresnel"), fresnel_target, solver="lm", loss="huber")


@pytest.mark.parametrize("kw", [{"solver": "newton"}, {"strategy": "global"}, {"loss": "l1"}, {"model": "metal"}])
def test_bad_options_raise(fresnel_target, kw):
    with pytest.raises(InputError):
        fitting.fit(scene("fresnel"), fresnel_target, **kw)


def test_fit_options_are_frozen_and_validated():
    from fitting.options import FitOptions

    o = FitOptions(model="fresnel", init={"eta": 0.8})
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.solver = "gn"
    assert o.replace(strategy="local").strategy == "local" and o.strategy == "scan"
    bad = [({"solver": "newton"}, "solver"), ({"strategy": "global"}, "strategy"), ({"loss": "l1"}, "loss")]
    bad += [({"sigma_tol": v}, "sigma_tol") for v in (-0.01, float("nan"), True, "0.01")]
    for kw, field in bad:
        with pytest.raises(InputError) as err:
            FitOptions(model="fresnel", **kw)
        assert err.value.field == field
        with pytest.raises(InputError):
            o.replace(**kw)


def test_local_vs_scan_strategy(fresnel_target):
    loc = fitting.fit(scene("fresnel"), fresnel_target, init=NEAR, strategy="local")
    scan = fitting.fit(scene("fresnel"), fresnel_target, init=NEAR, strategy="scan")
    assert_recovered(loc, FRESNEL_TRUTH, what="local")
    assert_recovered(scan, FRESNEL_TRUTH, what="scan")
    assert any("profile scan" in s for s in scan.strategy)
    assert not any("scan" in s for s in loc.strategy)


@pytest.mark.slow
def test_ordered_dispersion_recovers_an_ordered_truth():
    # The ordered parametrisation is two-parameter (eta_g = base, eta_r/b = base*exp(+-spread)),
    # so the truth is taken from that family: eta_r >= eta_g >= eta_b, physically ordered.
    base, spread = 0.6718, 0.017
    truth = {"eta": [base * math.exp(spread), base, base * math.exp(-spread)], "bias": 0.1, "scale": 0.9, "power": 2.0}
    img = target("dispersion", truth)
    res = fitting.fit(scene("dispersion"), img, ordered=True, init={"eta": [0.9, 0.8, 0.55], "bias": 0.4, "scale": 0.3, "power": 6.0})
    assert_recovered(res, truth, what="ordered")
    eta = np.asarray(res.params.eta)
    assert eta[0] >= eta[1] >= eta[2]
    assert res.labels == ["eta_base", "eta_spread", "bias", "scale", "power"]
    assert len(res.stderr["eta"]) == 3  # delta method back to the RGB eta
    with pytest.raises(InputError, match="init.eta"):
        fitting.fit(scene("dispersion"), img, ordered=True, init={"eta": [0.6, 0.7, 0.8]})


@pytest.mark.slow
def test_auto_picks_fresnel_for_scalar_eta():
    img = target("fresnel", FRESNEL_TRUTH, noise=0.01, seed=11)
    res = fitting.fit(scene("fresnel"), img, model="auto", init={"eta": 0.8})
    assert res.model == "fresnel", res.selection
    assert res.selection["chosen"] == "fresnel"
    assert "fresnel" in res.selection["reason"] and "BIC" in res.selection["reason"]
    # A sphere is closed: the two physical two-interface paths are candidates too (fitting.selection).
    assert set(res.selection["candidates"]) == {
        "glass",
        "fresnel",
        "dispersion",
        "dispersion, 2 interfaces",
        "dielectric, 2 interfaces",
        "dielectric (RGB), 2 interfaces",
    }


@pytest.mark.slow
def test_auto_picks_dispersion_for_dispersive_truth():
    truth = {"eta": [0.64, 0.6718, 0.71], "bias": 0.1, "scale": 0.9, "power": 2.0}
    img = target("dispersion", truth, noise=0.01, seed=12)
    res = fitting.fit(scene("dispersion"), img, model="auto")
    assert res.model == "dispersion", res.selection
    assert isinstance(res.selection["reason"], str) and "dispersion" in res.selection["reason"]


# -- bounds and the reparametrisation ------------------------------------------------------------
@pytest.mark.parametrize(
    "init,field",
    [
        ({"bias": 1.5}, "init.bias"),
        ({"eta": -0.1}, "init.eta"),
        ({"power": 0.0}, "init.power"),
        ({"scale": 4.0}, "init.scale"),
        ({"eta": [0.7, 0.7, math.nan]}, "init.eta"),
    ],
)
def test_init_outside_bounds_raises(init, field):
    model = "dispersion" if np.ndim(init.get("eta", 0)) else "fresnel"
    with pytest.raises(InputError) as e:
        fitting.fit(scene(model), np.zeros((SIZE, SIZE, 3)), init=init)
    assert e.value.field == field and field in str(e.value)


def test_fixed_outside_bounds_raises():
    with pytest.raises(InputError) as e:
        fitting.fit(scene("fresnel"), np.zeros((SIZE, SIZE, 3)), fixed={"scale": 4.5})
    assert e.value.field == "fixed.scale"


def _sigmoid(z):
    return 1.0 / (1.0 + np.exp(-z))


# The closed-form maps of the fitting.params docstring.
CLOSED_FORM = {
    "eta": np.exp,
    "power": np.exp,
    "shininess": np.exp,
    "bias": lambda z: -1 + 2 * _sigmoid(z),
    "scale": lambda z: -1 + 5 * _sigmoid(z),
    "w": lambda z: -0.5 + 2 * _sigmoid(z),
    "ambient": lambda z: z,
    "diffuse": lambda z: z,
    "specular": lambda z: z,
    "eta_base": np.exp,
    "eta_spread": np.exp,
}


@pytest.mark.parametrize(
    "model,ordered", [("glass", False), ("fresnel", False), ("dispersion", False), ("dispersion", True), ("glossy", False)]
)
@settings(max_examples=25, deadline=None)
@given(zs=st.lists(st.floats(-4.0, 4.0), min_size=11, max_size=11))
def test_reparametrisation_closed_form_and_round_trip(model, ordered, zs):
    space = ParamSpace.build(model, ordered=ordered)
    it = iter(zs)
    z = {n: np.array([next(it) for _ in range(int(np.prod(space.shapes[n])))]).reshape(space.shapes[n]) for n in space.free}
    theta = space.z_to_theta(z)
    for n in space.free:
        # float64 elementwise maps: exp/sigmoid agree with jax's to a few ulp.
        np.testing.assert_allclose(np.asarray(theta[n]), CLOSED_FORM[n](z[n]), rtol=1e-13, atol=1e-15, err_msg=n)
        lo, hi = BOUNDS[n]
        assert np.all(np.asarray(theta[n]) > lo) and np.all(np.asarray(theta[n]) < hi)
    back = space.theta_to_z({n: np.asarray(v) for n, v in theta.items()})
    for n in space.free:
        # theta -> z inverts with log / logit; |z| <= 4 keeps sigmoid away from 0/1, so the round
        # trip loses at most ~1e-16/(u(1-u)) ~ 1e-14 absolute.
        np.testing.assert_allclose(np.asarray(back[n]), z[n], rtol=0, atol=1e-12, err_msg=n)
    if ordered:
        m = space.material_dict(theta)
        b, s = float(theta["eta_base"]), float(theta["eta_spread"])
        np.testing.assert_allclose(np.asarray(m["eta"]), [b * np.exp(s), b, b * np.exp(-s)], rtol=1e-14)
        eta = np.asarray(m["eta"])
        assert eta[0] >= eta[1] >= eta[2]


def test_param_space_structure():
    assert ParamSpace.build("mirror").free == ()
    assert ParamSpace.build("glass").free == ("eta",) and ParamSpace.build("glass").shapes["eta"] == ()
    assert ParamSpace.build("dispersion").shapes["eta"] == (3,)
    assert ParamSpace.build("dispersion").size == 6
    assert ParamSpace.build("glossy").size == 1 + 3 * 3 + 1
    assert ParamSpace.build("fresnel", fixed={"power": 2.0}).free == ("eta", "bias", "scale")
    assert ParamSpace.build("dispersion", ordered=True).labels() == ["eta_base", "eta_spread", "bias", "scale", "power"]
    with pytest.raises(InputError):
        ParamSpace.build("fresnel", ordered=True)
    # the plausible box lies inside the bounds
    for n, (lo, hi) in PLAUSIBLE.items():
        assert BOUNDS[n][0] < lo < hi < BOUNDS[n][1]


# -- the FitResult ---------------------------------------------------------------------------------
def test_fit_result_solution_history_and_json(disp_target):
    res = fitting.fit(scene("dispersion"), disp_target, init=DISP_STARTS[0])
    assert isinstance(res.solution, optx.Solution)
    h = res.history
    assert len(h) >= 2 and all(math.isfinite(c) for c in h)
    assert res.cost <= h[0]
    # The final cost is the lowest evaluated (rounding aside: the report re-evaluates the
    # residual outside the solver's jit; 1e-20 absolute covers a zero residual).
    assert res.cost <= min(h) * (1 + 1e-9) + 1e-20
    running_min = np.minimum.accumulate(h)
    assert np.all(np.diff(running_min) <= 0)
    d = res.to_json()
    for k in ("model", "params", "stderr", "flags", "rmse", "steps", "seconds"):
        assert k in d, k
    assert d["model"] == "dispersion"
    assert set(d["params"]) == set(DISP_TRUTH) and len(d["params"]["eta"]) == 3
    assert isinstance(d["steps"], int) and d["steps"] == res.steps > 0
    assert d["seconds"] > 0 and d["interrupted"] is False
    json.loads(json.dumps(d, allow_nan=False))
    assert "eta" in res.summary()


# -- interruption (Ctrl-C) -------------------------------------------------------------------------
def test_quiet_stop_filter_is_installed_only_while_recording():
    """The filter that hides jax's traceback for our own stop request exists only during a fit."""
    import logging

    from fitting.params import ParamSpace as Space
    from fitting.progress import Recorder, Stopped, record, recording

    logger = logging.getLogger("jax._src.debugging")
    before = list(logger.filters)
    rec = Recorder(Space.build("glass"), None)

    def log_record(exc):
        return logging.LogRecord("jax._src.debugging", logging.ERROR, __file__, 1, "callback failed", None, (type(exc), exc, None))

    record(1.0, {})  # no fit in progress: nothing records
    with recording(rec):
        added = [f for f in logger.filters if f not in before]
        assert len(added) == 1
        assert not added[0].filter(log_record(Stopped("fit interrupted")))
        assert added[0].filter(log_record(ValueError("a real failure")))
        record(2.0, {"eta": np.zeros(())})
    record(3.0, {})
    assert logger.filters == before
    assert rec.history == [2.0]


def test_interrupt_returns_best_so_far_and_stops_the_worker(fresnel_target):
    """Ctrl-C during the fit (simulated with interrupt_main at the first residual evaluation).

    The first evaluation is in the Fresnel sub-solve at the profile scan's eta, so the best point
    so far already holds that eta (near the truth 0.7137, while the start is 0.9). The worker
    thread must be finished when fit() returns (a worker left inside XLA aborted the process at
    exit and recorded into later fits).
    """
    import _thread
    import threading

    fired = []

    def progress(i, cost):
        if not fired:
            fired.append(cost)
            _thread.interrupt_main()
            # A real Ctrl-C lands while the fit runs. The main thread polls every 50 ms
            # (fitting.progress._wait), and with the fused kernel this whole fit can finish
            # within that; hold this evaluation until the main thread has seen the interrupt.
            time.sleep(0.5)

    # Count Python threads only: XLA's own callback threads appear as _DummyThread entries.
    def python_threads():
        return [t for t in threading.enumerate() if not isinstance(t, threading._DummyThread)]

    before = len(python_threads())
    res = fitting.fit(scene("fresnel"), fresnel_target, init=FRESNEL_STARTS[1], progress=progress)
    assert res.interrupted and res.result == "interrupted" and res.solution is None
    assert any("interrupted" in s for s in res.strategy)
    assert len(python_threads()) == before, threading.enumerate()
    assert abs(float(res.params.eta) - FRESNEL_TRUTH["eta"]) < 0.02  # the scan's eta, not the start
    assert res.cost <= fired[0] * (1 + 1e-9)
    json.dumps(res.to_json(), allow_nan=False)
    # The next fit is unaffected.
    again = fitting.fit(scene("fresnel"), fresnel_target, init=FRESNEL_STARTS[1])
    assert not again.interrupted
    assert_recovered(again, FRESNEL_TRUTH, what="after an interrupted fit")


# -- the scans' samples per pixel ----------------------------------------------------------------
def test_scans_cap_the_samples_per_pixel_and_keep_the_targets():
    """Problem.downsample(1, spp=1), what the global scans use on 4-spp cameras: the same targets and
    masks, cameras at 1 spp (same size and seed), new geometry passes of that many samples; a
    problem already at or below the cap is returned as it is."""
    from fitting.problem import Problem

    cam = diffenv.Camera.look_at([0.0, 0.5, 4.0], [0, 0, 0], [0, 1, 0], 38.0, 10, 8, spp=4, seed=3)
    sc = diffenv.Scene(cam, diffenv.Sphere(), diffenv.procedural_envmap(8, "studio"), "glass")
    target = np.linspace(0.0, 1.0, 8 * 10 * 3).reshape(8, 10, 3)
    problem = Problem.build(sc, target)
    scan = problem.downsample(1, spp=1)
    c = scan.scenes[0].camera
    assert (c.spp, c.width, c.height, c.seed) == (1, 10, 8, 3)
    assert scan.passes[0].directions.shape == (1, 8, 10, 3)
    np.testing.assert_array_equal(np.asarray(scan.targets[0]), np.asarray(problem.targets[0]))
    np.testing.assert_array_equal(np.asarray(scan.weights[0]), np.asarray(problem.weights[0]))
    assert scan.downsample(1, spp=1) is scan and problem.downsample(1, spp=4) is problem and problem.downsample(1) is problem
