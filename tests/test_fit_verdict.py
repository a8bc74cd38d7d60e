"""The verdict on a fit (fitting.verdict): the images' noise estimate, and the flag for a model that does not explain them."""

import dataclasses

import equinox as eqx
import numpy as np
import pytest

import diffenv
import fitting
from fitting.verdict import NOISE_FLOOR, RATIO_THRESHOLD, estimate_noise, model_verdict

_render = eqx.filter_jit(diffenv.render)


def _sphere(kind, size, model="fresnel", interfaces=1):
    env = diffenv.procedural_envmap(32, kind)
    cam = diffenv.Camera.look_at((0, 0.4, 3.5), (0, 0, 0), (0, 1, 0), 40, size, size)
    return diffenv.Scene(cam, diffenv.Sphere(), env, model, edges="seamless", interfaces=interfaces)


@pytest.fixture(scope="module")
def renders():
    # "ramp": smooth; "studio": checker floor and walls; "checker": a colourful lat-long checker.
    return {k: np.asarray(_render(_sphere(k, 64), diffenv.Fresnel(0.7, 0.1, 1.0, 2.0))) for k in ("ramp", "studio", "checker")}


@pytest.mark.parametrize("kind", ["ramp", "studio", "checker"])
def test_noise_estimate_within_20_percent(renders, kind):
    img = renders[kind]
    rng = np.random.default_rng(1)
    for sigma in (0.005, 0.01, 0.02, 0.05):
        got = estimate_noise([img + rng.normal(0.0, sigma, img.shape)])
        print(f"{kind} sigma {sigma}: estimate / sigma = {got / sigma:.3f}")  # the README's figure
        assert abs(got / sigma - 1) < 0.2, (kind, sigma, got)
    # Noise-free: far below the smallest noise above (the renders' own high frequencies).
    assert estimate_noise([img]) < 0.2 * 0.005


def test_noise_estimate_counts_only_fitted_windows(renders):
    img = renders["ramp"] + np.random.default_rng(2).normal(0.0, 0.01, renders["ramp"].shape)
    mask = np.zeros(img.shape[:2])
    mask[:, :32] = 1.0
    wild = img.copy()
    wild[:, 32:] = np.random.default_rng(3).uniform(size=wild[:, 32:].shape)  # unfitted: ignored
    assert abs(estimate_noise([wild], [mask]) / 0.01 - 1) < 0.2
    assert estimate_noise([img[:2]]) is None  # no 3x3 window
    assert estimate_noise([img], [np.zeros(img.shape[:2])]) is None


def test_model_verdict_threshold_and_floor():
    assert model_verdict(0.02, None) == (None, None)
    ratio, flag = model_verdict(0.02, 0.01)
    assert ratio == pytest.approx(2.0) and flag is None
    ratio, flag = model_verdict(0.05, 0.01)
    assert ratio == pytest.approx(5.0) and "does not explain the images" in flag and "5.0 times" in flag
    # A noise-free estimate is floored at 8-bit quantisation: round-off residuals are no evidence.
    ratio, flag = model_verdict(1e-9, 1e-12)
    assert ratio == pytest.approx(1e-9 / NOISE_FLOOR) and flag is None
    assert RATIO_THRESHOLD == 3.0
    assert model_verdict(0.05, 0.01)[1].endswith("try another model")  # no scenes: nothing more specific to advise
    # The advice fits the scenes: a closed object with one interface, few samples per pixel.
    one = _sphere("studio", 8, "glass")
    _, flag = model_verdict(0.05, 0.01, [one])
    assert "interfaces=2" in flag and "spp 1 now" in flag and flag.endswith("another model")
    two = dataclasses.replace(one, interfaces=2, camera=one.camera.with_spp(16))
    _, flag = model_verdict(0.05, 0.01, [two])
    assert "interfaces=2" not in flag and "spp" not in flag
    flat = dataclasses.replace(one, geometry=diffenv.Plane((0.0, -1.0, 0.0), (0.0, 1.0, 0.0)), camera=one.camera.with_spp(4))
    _, flag = model_verdict(0.05, 0.01, [flat])
    assert "interfaces=2" not in flag and "spp 4 now" in flag
    with pytest.raises(diffenv.InputError, match="noise"):
        fitting.fit(_sphere("studio", 8, "glass"), np.zeros((8, 8, 3)), noise=-1.0)


@pytest.mark.slow  # about 13 s (a dispersion fit that does not converge quickly: it cannot fit)
def test_single_interface_fit_of_a_glass_sphere_is_flagged():
    # Images of a glass sphere (light enters and leaves: interfaces=2) fitted with the lecture's
    # single-interface dispersion model: it converges, but to a residual far above the noise.
    truth = _sphere("studio", 16, "glass", interfaces=2)
    target = np.asarray(_render(truth, diffenv.Glass(0.67)))
    target = target + np.random.default_rng(4).normal(0.0, 0.005, target.shape)
    # The noise is given: at 16x16 the studio's checkers are not resolved, and the estimate from
    # the images (about 0.04) is mostly texture; it errs towards no flag (ratio about 1).
    res = fitting.fit(_sphere("studio", 16, "dispersion"), target, noise=0.005)
    assert res.noise_source == "given" and res.residual_ratio > RATIO_THRESHOLD
    assert "does not explain the images" in res.flags["model"]
    data = res.to_json()
    assert data["flags"]["model"] == res.flags["model"] and data["residual_ratio"] == pytest.approx(res.residual_ratio)
    assert "flag model:" in res.summary()


def test_right_model_on_noisy_images_is_not_flagged():
    scene = _sphere("studio", 32, "glass")
    target = np.asarray(_render(scene, diffenv.Glass(0.67)))
    target = target + np.random.default_rng(5).normal(0.0, 0.01, target.shape)
    res = fitting.fit(scene, target)
    assert "model" not in res.flags and 0.7 < res.residual_ratio < 1.3, res.residual_ratio
    assert abs(res.noise / 0.01 - 1) < 0.2 and res.noise_source == "estimated"
    given = fitting.fit(scene, target, noise=0.01, strategy="local", init={"eta": float(res.params_dict["eta"])})
    assert given.noise == 0.01 and given.noise_source == "given" and "model" not in given.flags
    assert given.residual_ratio == pytest.approx(given.rmse / 0.01)
