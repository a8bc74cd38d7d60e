"""Fits of closed glass objects: a Fresnel-weighted exit (exit="fresnel") and the dielectric model."""

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import diffenv
import fitting
from fitting.normal import stack_views
from fitting.scan import profile_batch


@pytest.fixture(scope="module")
def exit_scene():
    env = diffenv.procedural_envmap(32, "studio")
    cam = diffenv.Camera.look_at((0, 0.4, 3.5), (0, 0, 0), (0, 1, 0), 40, 16, 16)
    return diffenv.Scene(cam, diffenv.Sphere(), env, "fresnel", edges="seamless", interfaces=2, exit="fresnel")


@pytest.fixture(scope="module")
def exit_target(exit_scene):
    return np.asarray(eqx.filter_jit(diffenv.render)(exit_scene, diffenv.Fresnel(0.7, 0.05, 1.1, 2.5)))


def test_profile_scan_runs_on_a_fresnel_exit_scene(exit_scene, exit_target):
    # The scan's mirror and glass planes cannot keep exit="fresnel" (Scene rejects it for them):
    # they are rendered with exit="transmit", and the scan's best eta is still the truth's.
    views = stack_views(fitting.Problem.build(exit_scene, exit_target))
    grid = np.linspace(0.5, 0.9, 9)
    prof = np.asarray(profile_batch(views, jnp.asarray(grid)))
    assert np.all(np.isfinite(prof))
    assert abs(grid[int(np.argmin(prof))] - 0.7) < 1e-9, prof


def test_refitting_a_fresnel_exit_scene_with_another_model_drops_the_exit(exit_scene, exit_target):
    problem = fitting.Problem.build(exit_scene, exit_target, model="glass")
    assert problem.scenes[0].exit == "transmit"
    assert fitting.Problem.build(exit_scene, exit_target, model="dispersion").scenes[0].exit == "fresnel"


@pytest.mark.slow
def test_fit_recovers_fresnel_parameters_through_a_fresnel_exit(exit_scene, exit_target):
    # About 20 s: the global scan (exit="transmit" planes), then stages 2-3 and the joint solve
    # on the real scene. Noise-free float64 targets converge to round-off.
    res = fitting.fit(exit_scene, exit_target)
    got = res.params_dict
    for k, v in {"eta": 0.7, "bias": 0.05, "scale": 1.1, "power": 2.5}.items():
        assert abs(got[k] - v) < 1e-6, (k, got[k], v)
    assert res.flags == {}


def _dielectric_scene(size, interfaces, max_bounces=4):
    env = diffenv.procedural_envmap(32, "studio")
    cam = diffenv.Camera.look_at((0, 0.4, 3.5), (0, 0, 0), (0, 1, 0), 40, size, size)
    return diffenv.Scene(cam, diffenv.Sphere(), env, "dielectric", edges="seamless", interfaces=interfaces, max_bounces=max_bounces)


# Off the scan's grid (0.4 + 0.01 k): the refinement and the joint solve must do the last digits.
ETA = 0.6731
ETA_RGB = [0.6613, 0.6718, 0.6839]


@pytest.mark.parametrize(
    "interfaces, eta, init",
    [
        pytest.param(1, ETA, None, marks=pytest.mark.slow),  # the RGB case below covers the one-interface fit
        (1, ETA_RGB, {"eta": [0.72] * 3}),
        pytest.param(2, ETA, None, marks=pytest.mark.slow),  # about 15 s (the internal chain compiles slowly)
        pytest.param(2, ETA_RGB, {"eta": [0.72] * 3}, marks=pytest.mark.slow),  # about 30 s
    ],
    ids=["one-scalar", "one-rgb", "two-scalar", "two-rgb"],
)
def test_fit_recovers_dielectric_eta(interfaces, eta, init):
    # The scan renders the dielectric itself (no closed form) over the default range, per
    # channel for an RGB eta (asked for by a 3-value start); default start otherwise.
    scene = _dielectric_scene(12, interfaces, max_bounces=2)
    target = np.asarray(eqx.filter_jit(diffenv.render)(scene, diffenv.Dielectric(np.asarray(eta))))
    res = fitting.fit(scene, target, init=init)
    assert res.model == "dielectric" and res.labels == (["eta"] if init is None else ["eta[0]", "eta[1]", "eta[2]"])
    np.testing.assert_allclose(res.params_dict["eta"], eta, atol=1e-6)
    assert np.all(np.asarray(res.stderr["eta"]) < 1e-6) and res.flags == {}
    assert any(line.startswith("eta scan") for line in res.strategy)


def test_cli_fits_a_dielectric_scene_file(tmp_path, capsys):
    import json

    from diffenv_cli.main import main

    cam = {"eye": [0, 0.4, 3.5], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 40, "width": 12, "height": 12, "image": "view0.npy"}
    scene = {
        "model": "dielectric",
        "geometry": {"type": "sphere", "center": [0, 0, 0], "radius": 1.0},
        "envmap": {"procedural": "studio", "size": 32},
        "render": {"filter": "bilinear", "edges": "seamless"},
        "cameras": [cam],
    }
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    sf = diffenv.load_scene(tmp_path / "scene.json")
    np.save(tmp_path / "view0.npy", np.asarray(eqx.filter_jit(diffenv.render)(sf.scenes[0], diffenv.Dielectric(ETA))))
    assert main(["fit", str(tmp_path), "-q", "--noise", "0.01"]) == 0
    printed = capsys.readouterr().out
    data = json.loads((tmp_path / "fit" / "result.json").read_text())
    assert data["model"] == "dielectric" and abs(data["params"]["eta"] - ETA) < 1e-6
    # The verdict's fields (fitting.verdict): the given noise, and a round-off residual is no flag.
    assert data["noise"] == 0.01 and data["noise_source"] == "given" and data["residual_ratio"] < 1e-6
    assert "model" not in data["flags"] and "residual rmse / noise" in printed
    # --model dielectric over a scene file of another model (a scalar eta: the compiled fit is shared).
    scene["model"] = "fresnel"
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    assert main(["fit", str(tmp_path), "-q", "--model", "dielectric", "--force"]) == 0
    data = json.loads((tmp_path / "fit" / "result.json").read_text())
    assert data["model"] == "dielectric" and abs(data["params"]["eta"] - ETA) < 1e-6
    assert data["noise_source"] == "estimated"


def test_auto_candidates_add_two_interface_models_for_closed_objects(exit_scene):
    from fitting.selection import auto_candidates

    labels = [c.label for c in auto_candidates([exit_scene])]  # a sphere, set up with 2 interfaces already
    assert labels == ["glass", "fresnel", "dispersion", "dielectric, 2 interfaces", "dielectric (RGB), 2 interfaces"]
    assert [c.rgb for c in auto_candidates([exit_scene])] == [False] * 4 + [True]
    one = [dataclasses.replace(exit_scene, interfaces=1, exit="transmit")]
    cands = auto_candidates(one)
    assert [c.label for c in cands][3:] == ["dispersion, 2 interfaces", "dielectric, 2 interfaces", "dielectric (RGB), 2 interfaces"]
    assert all(s.interfaces == 2 for s in cands[4].scenes(one)) and cands[0].scenes(one)[0].interfaces == 1
    flat = [dataclasses.replace(one[0], geometry=diffenv.Plane((0.0, -1.0, 0.0), (0.0, 1.0, 0.0)))]
    assert [c.label for c in auto_candidates(flat)] == ["glass", "fresnel", "dispersion"]  # open: no path through it


def test_auto_candidate_starts_keep_an_rgb_eta_for_the_rgb_dielectric():
    """The RGB dielectric candidate starts from the given eta per channel (not their mean three
    times); the scalar-eta candidates start from the mean; dispersion keeps the RGB start; a
    scalar start is copied to the three channels; a fixed eta is left to ``fixed``."""
    from fitting.options import FitOptions
    from fitting.selection import candidate_options

    rgb = FitOptions("auto", init={"eta": [0.6, 0.65, 0.7], "bias": 0.1})
    assert candidate_options(rgb, "dielectric", rgb=True).init == {"eta": [0.6, 0.65, 0.7]}
    assert candidate_options(rgb, "dielectric").init["eta"] == pytest.approx(0.65, abs=1e-15)
    assert candidate_options(rgb, "fresnel").init == {"eta": pytest.approx(0.65, abs=1e-15), "bias": 0.1}
    assert candidate_options(rgb, "dispersion").init["eta"] == [0.6, 0.65, 0.7]
    assert candidate_options(FitOptions("auto", init={"eta": 0.62}), "dielectric", rgb=True).init == {"eta": [0.62] * 3}
    held = candidate_options(FitOptions("auto", fixed={"eta": 0.62}), "dielectric", rgb=True)
    assert "eta" not in held.init and held.fixed == {"eta": 0.62}


@pytest.mark.slow
def test_auto_picks_a_two_interface_model_for_a_dielectric_sphere():
    # About 70 s: six fits. Images of a real glass sphere (the dielectric, light through both
    # interfaces), noisy; the scene as a user would set it up (one interface).
    truth = _dielectric_scene(12, 2, max_bounces=2)
    img = np.asarray(eqx.filter_jit(diffenv.render)(truth, diffenv.Dielectric(ETA)))
    img = img + np.random.default_rng(7).normal(0.0, 0.005, img.shape)
    res = fitting.fit(dataclasses.replace(truth, model="fresnel", interfaces=1), img, model="auto")
    sel = res.selection
    bics = {k: v["bic"] for k, v in sel["candidates"].items()}
    print(sel["reason"], bics)  # the README's BIC figures come from this line
    assert sel["chosen"] == "dielectric, 2 interfaces" and sel["interfaces"] == 2, sel["reason"]
    assert sel["reason"].startswith(sel["chosen"] + " has the lowest BIC")
    assert min(bics, key=bics.get) == sel["chosen"] and len(bics) == 6
    # A scalar truth: the RGB dielectric fits no better, and its two extra parameters cost it.
    assert bics["dielectric (RGB), 2 interfaces"] > bics["dielectric, 2 interfaces"]
    assert res.model == "dielectric" and abs(res.params_dict["eta"] - ETA) < 5e-3
