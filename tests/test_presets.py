"""Speed/accuracy presets: the table, apply_preset, the fit schedule and the CLI flags."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffenv
import fitting
from diffenv.presets import Preset, downsample_cubemap
from diffenv_cli.main import main


def _scene(size=64):
    env = diffenv.procedural_envmap(size, "checker")
    cam = diffenv.Camera.look_at((0, 0.5, 4), (0, 0, 0), (0, 1, 0), 30, 16, 12)
    return diffenv.Scene(cam, diffenv.Sphere(), env, "dispersion")


def test_the_three_presets_exist_and_order_by_cost():
    assert set(diffenv.PRESETS) == {"fast", "balanced", "accurate"}
    f, b, a = (diffenv.PRESETS[k] for k in ("fast", "balanced", "accurate"))
    # More samples and wider floats never get cheaper along fast -> balanced -> accurate.
    assert f.spp <= b.spp <= a.spp
    assert [np.dtype(p.dtype).itemsize for p in (f, b, a)] == sorted(np.dtype(p.dtype).itemsize for p in (f, b, a))


def test_apply_preset_sets_the_knobs_and_keeps_the_physics():
    s = _scene(64)
    p = Preset("t", filter="nearest", edges="seamless", spp=4, cube_size=16, dtype="float32")
    out = diffenv.apply_preset(s, p)
    assert (out.filter, out.edges, out.camera.spp, out.envmap.size) == ("nearest", "seamless", 4, 16)
    assert out.model == s.model and out.interfaces == s.interfaces
    assert out.envmap.faces.dtype == jnp.float32 and out.camera.eye.dtype == jnp.float32
    assert out.camera.seed == s.camera.seed


def test_downsample_cubemap_is_the_box_average():
    faces = np.random.default_rng(0).random((6, 8, 8, 3))
    out = np.asarray(downsample_cubemap(diffenv.CubeMap(faces), 2).faces)
    ref = faces.reshape(6, 2, 4, 2, 4, 3).mean(axis=(2, 4))
    np.testing.assert_allclose(out, ref, rtol=1e-12)
    # Already small enough: unchanged; odd sizes cannot be halved and stay as they are.
    assert downsample_cubemap(diffenv.CubeMap(faces), 8).size == 8
    assert downsample_cubemap(diffenv.CubeMap(np.zeros((6, 6, 6, 3))), 2).size == 3


def test_unknown_preset_and_bad_fields_name_what_is_wrong():
    with pytest.raises(diffenv.InputError, match="preset: unknown preset 'quick'"):
        diffenv.get_preset("quick")
    with pytest.raises(diffenv.InputError, match=r"preset 'x'\.filter"):
        Preset("x", filter="cubic")
    with pytest.raises(diffenv.InputError, match=r"schedule"):
        Preset("x", schedule=(2,))


def test_float64_preset_needs_x64():
    with jax.enable_x64(False):
        with pytest.raises(diffenv.InputError, match="float64.*jax_enable_x64"):
            diffenv.apply_preset(_scene(), "accurate")


# ~20 s on 2 cores (two resolution levels, each compiled): -m slow.
@pytest.mark.slow
def test_fit_with_a_schedule_runs_coarse_then_fine():
    s = _scene(32)
    truth = diffenv.Dispersion(jnp.array([0.66, 0.67, 0.68]), 0.1, 0.9, 2.0)
    target = np.asarray(diffenv.render(s, truth))
    p = Preset("two", filter="bilinear", edges="clamp", spp=1, dtype="float64", schedule=(2, 1))
    r = fitting.fit(s, target, init=dict(eta=[0.67] * 3, bias=0.1, scale=0.9, power=2.0), strategy="local", preset=p)
    levels = [x for x in r.strategy if x.startswith("level ")]
    assert levels[0].startswith("level 1/2: 8x6") and levels[1].startswith("level 2/2: 16x12")
    np.testing.assert_allclose(np.asarray(r.params.eta), [0.66, 0.67, 0.68], atol=1e-6)


@pytest.mark.slow  # a CLI render of examples/sphere.json; apply_preset and the fit presets stay in the default run
def test_render_cli_preset_and_explicit_option_wins(tmp_path, capsys):
    scene = "examples/sphere.json"
    out = tmp_path / "a.npy"
    assert main(["render", scene, "-o", str(out), "--preset", "fast", "--size", "16x12", "--filter", "nearest", "-q"]) == 0
    img = np.load(out)
    assert img.shape == (12, 16, 3) and img.dtype == np.float32
    # The same image from the library: the preset, then the explicit filter on top of it.
    import dataclasses

    sf = diffenv.load_scene(scene, width=16, height=12)
    s = diffenv.apply_preset(sf.scenes[0], "fast")
    want = diffenv.render(dataclasses.replace(s, filter="nearest"), sf.params)
    np.testing.assert_allclose(img, want, rtol=0, atol=1e-6)  # float32 rendering of one program
    # ...and not the preset's own bilinear image (the override did something).
    assert np.abs(img - np.asarray(diffenv.render(s, sf.params))).max() > 1e-3
    with pytest.raises(SystemExit) as e:
        main(["render", scene, "-o", str(tmp_path / "b.npy"), "--preset", "slow"])
    assert e.value.code != 0
    assert "invalid choice: 'slow'" in capsys.readouterr().err
