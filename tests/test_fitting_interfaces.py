"""Fitting with two refracting interfaces (the exit point moves with eta inside the solver)."""

import equinox as eqx
import numpy as np
import pytest

import diffenv
import fitting


@pytest.fixture(scope="module")
def two_interface_scene():
    env = diffenv.procedural_envmap(32, "studio")
    cam = diffenv.Camera.look_at((0, 0.4, 3.5), (0, 0, 0), (0, 1, 0), 40, 32, 32)
    return diffenv.Scene(cam, diffenv.Sphere(), env, "fresnel", edges="seamless", interfaces=2)


@pytest.mark.slow
def test_fit_recovers_fresnel_parameters_through_two_interfaces(two_interface_scene):
    truth = diffenv.Fresnel(0.7, 0.05, 1.1, 2.5)
    target = np.asarray(eqx.filter_jit(diffenv.render)(two_interface_scene, truth))
    res = fitting.fit(two_interface_scene, target, init={"eta": 0.85, "bias": 0.2, "scale": 0.5, "power": 5.0})
    got = res.params_dict
    # Noise-free float64 targets: the solver converges to round-off, far inside 1e-4.
    for k, v in {"eta": 0.7, "bias": 0.05, "scale": 1.1, "power": 2.5}.items():
        assert abs(got[k] - v) < 1e-4, (k, got[k], v)
    assert res.flags == {}


# ~20 s on 2 cores (a two-interface fit): -m slow.
@pytest.mark.slow
def test_camera_inside_glass_sphere_is_not_traced_through_again():
    # From inside, the first hit is the exit: with interfaces=2 the colour must equal the
    # single-interface colour (the ray refracts once, with 1/eta, and leaves).
    env = diffenv.procedural_envmap(16, "studio")
    cam = diffenv.Camera.look_at((0, 0, 4), (0, 0, 0), (0, 1, 0), 40, 8, 8)
    one = diffenv.Scene(cam, diffenv.Torus(major=1.0, minor=0.5, axis=(0, 0, 1)), env, "glass")
    two = diffenv.Scene(cam, one.geometry, env, "glass", interfaces=2)
    cam_in = diffenv.Camera.look_at((1.0, 0, 0), (1.0, 1.0, 0), (0, 0, 1), 30, 8, 8)
    one_in = diffenv.Scene(cam_in, one.geometry, env, "glass")
    two_in = diffenv.Scene(cam_in, one.geometry, env, "glass", interfaces=2)
    p = diffenv.Glass(0.67)
    np.testing.assert_allclose(np.asarray(diffenv.render(two_in, p)), np.asarray(diffenv.render(one_in, p)), atol=1e-12)
    # Outside the tube the two differ (the control: the comparison above can fail).
    assert np.abs(np.asarray(diffenv.render(two, p)) - np.asarray(diffenv.render(one, p))).max() > 1e-3


def test_exit_fresnel_needs_a_fresnel_model():
    env = diffenv.procedural_envmap(8)
    cam = diffenv.Camera.look_at((0, 0, 3), (0, 0, 0), (0, 1, 0), 40, 4, 4)
    with pytest.raises(diffenv.InputError, match="scene.exit"):
        diffenv.Scene(cam, diffenv.Sphere(), env, "glass", interfaces=2, exit="fresnel")
