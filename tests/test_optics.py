"""GLSL optics (docs/conventions.md §3) against an independent numpy float64 implementation."""

import _reference as ref
import jax.numpy as jnp
import numpy as np
import pytest

import diffenv
from diffenv.optics import Light

# float64 throughout (conftest enables x64): both sides evaluate the same closed forms, so they
# agree to a few ulps; 1e-12 leaves room for differently ordered sums.
TOL = 1e-12


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@pytest.fixture(scope="module")
def rays():
    """Random unit I and unit N facing the ray (dot(N, I) <= 0), seeded."""
    rng = np.random.default_rng(1234)
    I = _unit(rng.normal(size=(500, 3)))
    N = _unit(rng.normal(size=(500, 3)))
    N = np.where(np.sum(N * I, axis=-1, keepdims=True) > 0, -N, N)
    return I, N, rng


def test_reflect_matches_glsl_formula_on_random_inputs(rays):
    I, N, _ = rays
    np.testing.assert_allclose(np.asarray(diffenv.reflect(I, N)), ref.reflect(I, N), atol=TOL)


def test_reflect_preserves_unit_length_and_angle(rays):
    I, N, _ = rays
    R = np.asarray(diffenv.reflect(I, N))
    np.testing.assert_allclose(np.linalg.norm(R, axis=-1), 1.0, atol=TOL)
    # Angle of reflection equals angle of incidence: dot(R, N) = -dot(I, N).
    np.testing.assert_allclose(np.sum(R * N, axis=-1), -np.sum(I * N, axis=-1), atol=TOL)


def test_reflect_at_normal_incidence_reverses_the_ray():
    np.testing.assert_allclose(np.asarray(diffenv.reflect([0.0, 0.0, -1.0], [0.0, 0.0, 1.0])), [0, 0, 1], atol=0)


def test_reflect_at_45_degrees_hand_checked():
    I = np.array([1.0, -1.0, 0.0]) / np.sqrt(2)
    np.testing.assert_allclose(np.asarray(diffenv.reflect(I, [0.0, 1.0, 0.0])), [1 / np.sqrt(2), 1 / np.sqrt(2), 0], atol=TOL)


@pytest.mark.parametrize("eta", [0.667, 1.0, 1.3, 1.5, 2.0])
def test_refract_matches_glsl_formula_on_random_inputs(rays, eta):
    I, N, _ = rays
    got = np.asarray(diffenv.refract(I, N, eta))
    np.testing.assert_allclose(got, ref.refract(I, N, eta), atol=TOL)


def test_refract_with_per_ray_eta_matches_reference(rays):
    I, N, rng = rays
    eta = rng.uniform(0.5, 2.0, size=I.shape[0])
    np.testing.assert_allclose(np.asarray(diffenv.refract(I, N, eta)), ref.refract(I, N, eta), atol=TOL)


def test_refract_obeys_snell_and_stays_unit_length(rays):
    I, N, _ = rays
    eta = 0.667
    T = np.asarray(diffenv.refract(I, N, eta))
    cos_i = -np.sum(I * N, axis=-1)
    sin_i = np.sqrt(1 - cos_i**2)
    sin_t = np.linalg.norm(np.cross(T, N), axis=-1)
    np.testing.assert_allclose(np.linalg.norm(T, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(sin_t, eta * sin_i, atol=1e-12)
    # The transmitted ray continues through the surface (dot(T, N) < 0).
    assert np.all(np.sum(T * N, axis=-1) < 0)


def test_refract_at_normal_incidence_does_not_bend():
    for eta in (0.5, 0.667, 1.5):
        np.testing.assert_allclose(np.asarray(diffenv.refract([0.0, 0.0, -1.0], [0.0, 0.0, 1.0], eta)), [0, 0, -1], atol=TOL)


def test_refract_with_eta_one_does_not_bend(rays):
    I, N, _ = rays
    np.testing.assert_allclose(np.asarray(diffenv.refract(I, N, 1.0)), I, atol=1e-12)


def test_refract_grazing_air_to_glass_reaches_critical_angle():
    # I along the surface (dot(N, I) = 0): k = 1 - eta^2, T leaves at the critical angle asin(eta).
    eta = 0.667
    T = np.asarray(diffenv.refract([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], eta))
    np.testing.assert_allclose(T, [eta, -np.sqrt(1 - eta**2), 0.0], atol=TOL)


def _at_angle(sin_i):
    return np.array([sin_i, -np.sqrt(1 - sin_i**2), 0.0]), np.array([0.0, 1.0, 0.0])


def test_refract_returns_zero_vector_under_tir():
    eta = 1.5  # glass to air: critical sin = 1/1.5
    I, N = _at_angle(0.9)
    np.testing.assert_array_equal(np.asarray(diffenv.refract(I, N, eta)), [0.0, 0.0, 0.0])
    assert bool(diffenv.tir_mask(I, N, eta))


def test_refract_at_tir_boundary_k_just_above_and_below_zero():
    eta = 1.5
    crit = 1 / eta
    # k = 1 - eta^2 sin^2: positive just inside the critical angle, negative just past it.
    I_in, N = _at_angle(crit * (1 - 1e-9))
    I_out, _ = _at_angle(crit * (1 + 1e-9))
    k_in = 1 - eta**2 * (1 - np.dot(N, I_in) ** 2)
    k_out = 1 - eta**2 * (1 - np.dot(N, I_out) ** 2)
    assert k_in > 0 > k_out
    T_in = np.asarray(diffenv.refract(I_in, N, eta))
    np.testing.assert_allclose(T_in, ref.refract(I_in, N, eta), atol=TOL)
    # Just inside the critical angle the ray leaves (almost) along the surface, unit length.
    np.testing.assert_allclose(np.linalg.norm(T_in), 1.0, atol=1e-6)
    assert abs(T_in[1]) < 1e-3
    np.testing.assert_array_equal(np.asarray(diffenv.refract(I_out, N, eta)), 0.0)
    assert not bool(diffenv.tir_mask(I_in, N, eta)) and bool(diffenv.tir_mask(I_out, N, eta))


def test_tir_mask_matches_sign_of_k(rays):
    I, N, _ = rays
    eta = 1.4
    k = 1 - eta**2 * (1 - np.sum(N * I, axis=-1) ** 2)
    np.testing.assert_array_equal(np.asarray(diffenv.tir_mask(I, N, eta)), k < 0)
    assert 0 < np.sum(k < 0) < len(k)  # the random set really has both cases


def test_optics_broadcast_over_leading_dims():
    rng = np.random.default_rng(7)
    I = _unit(rng.normal(size=(4, 5, 3)))
    N = _unit(rng.normal(size=(5, 3)))  # broadcasts against (4, 5)
    N_full = np.broadcast_to(N, I.shape)
    eta = rng.uniform(0.6, 1.6, size=(4, 1))  # broadcasts against (4, 5)
    assert diffenv.reflect(I, N).shape == (4, 5, 3)
    np.testing.assert_allclose(np.asarray(diffenv.reflect(I, N)), ref.reflect(I, N_full), atol=TOL)
    np.testing.assert_allclose(np.asarray(diffenv.refract(I, N, eta)), ref.refract(I, N_full, np.broadcast_to(eta, (4, 5))), atol=TOL)
    w = diffenv.fresnel_weight(I, N, 0.1, 0.9, 2.0)
    assert w.shape == (4, 5)
    np.testing.assert_allclose(np.asarray(w), ref.fresnel_weight(I, N_full, 0.1, 0.9, 2.0), atol=TOL)


@pytest.mark.parametrize("bias,scale,power", [(0.1, 0.9, 2.0), (0.0, 1.0, 5.0), (0.3, 2.5, 0.7), (-0.2, 0.5, 1.0)])
def test_fresnel_weight_matches_lecture_formula(rays, bias, scale, power):
    I, N, _ = rays
    got = np.asarray(diffenv.fresnel_weight(I, N, bias, scale, power))
    np.testing.assert_allclose(got, ref.fresnel_weight(I, N, bias, scale, power), atol=TOL)


def test_fresnel_weight_is_clamped_to_unit_interval(rays):
    I, N, _ = rays
    hi = np.asarray(diffenv.fresnel_weight(I, N, 0.5, 3.0, 1.0))  # unclamped up to 3.5
    lo = np.asarray(diffenv.fresnel_weight(I, N, -0.5, 1.2, 1.0))  # unclamped -0.5 .. 0.7
    assert hi.max() == 1.0 and lo.min() == 0.0
    assert np.all((hi >= 0) & (hi <= 1) & (lo >= 0) & (lo <= 1))
    # Some values are strictly inside, i.e. the clamp is not just a constant.
    assert np.any((hi > 0) & (hi < 1)) and np.any((lo > 0) & (lo < 1))


def test_fresnel_weight_power_applies_to_one_plus_cosine():
    # The code's pow(1 + dot(N, I), power), not the slide's typo pow(dot(I, N), power).
    I, N = _at_angle(np.sin(np.radians(60)))  # dot(N, I) = -cos 60 = -0.5
    np.testing.assert_allclose(float(diffenv.fresnel_weight(I, N, 0.1, 0.9, 2.0)), 0.1 + 0.9 * 0.5**2, atol=TOL)


def test_fresnel_weight_at_normal_and_grazing_incidence():
    I, N = np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0])
    # Normal incidence: base 1 + dot = 0, pow = 0 -> w = bias.
    assert float(diffenv.fresnel_weight(I, N, 0.1, 0.9, 2.0)) == pytest.approx(0.1, abs=TOL)
    # Grazing: base 1 -> w = bias + scale.
    assert float(diffenv.fresnel_weight([1.0, 0.0, 0.0], N, 0.1, 0.8, 3.0)) == pytest.approx(0.9, abs=TOL)


def test_fresnel_weight_never_nan_when_rounding_makes_base_negative():
    # dot(N, I) a hair below -1 (non-unit input from rounding): base < 0 is treated as 0.
    w = diffenv.fresnel_weight([0.0, 0.0, -1.0 - 1e-15], [0.0, 0.0, 1.0], 0.2, 0.8, 0.5)
    assert float(w) == pytest.approx(0.2, abs=TOL)


def _phong_case(rng, n=200):
    pos = rng.normal(size=(n, 3))
    N = _unit(rng.normal(size=(n, 3)))
    V = _unit(rng.normal(size=(n, 3)))
    V = np.where(np.sum(V * N, axis=-1, keepdims=True) < 0, -V, V)
    return pos, N, V


def test_phong_matches_reference_for_point_and_directional_lights():
    rng = np.random.default_rng(99)
    pos, N, V = _phong_case(rng)
    lights = [("point", [3.0, 4.0, 5.0], [1.0, 0.9, 0.8]), ("directional", [-1.0, 2.0, 0.5], [0.3, 0.4, 0.5])]
    jl = [Light(v, c, kind) for kind, v, c in lights]
    amb, dif, spec, shin = [0.05, 0.1, 0.15], [0.6, 0.5, 0.4], [0.4, 0.4, 0.4], 16.0
    got = np.asarray(diffenv.phong(pos, N, V, jl, amb, dif, spec, shin))
    np.testing.assert_allclose(got, ref.phong(pos, N, V, lights, amb, dif, spec, shin), atol=1e-12)


def test_phong_hand_checked_headlight():
    # Light, eye and normal all along +z: N.L = 1, R = V, so colour = ambient + diffuse + specular.
    got = diffenv.phong([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [Light([0.0, 0.0, 1.0])], 0.1, 0.5, 0.25, 8.0)
    np.testing.assert_allclose(np.asarray(got), [0.85, 0.85, 0.85], atol=TOL)


def test_phong_has_no_highlight_from_a_light_behind_the_surface():
    # N.L < 0: no diffuse and no specular, only ambient (even though R.V > 0 for this layout).
    got = diffenv.phong([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [Light([0.0, 0.0, -1.0])], 0.1, 0.5, 0.25, 8.0)
    np.testing.assert_allclose(np.asarray(got), [0.1, 0.1, 0.1], atol=TOL)


def test_point_light_direction_depends_on_position():
    light = Light([0.0, 2.0, 0.0], kind="point")
    L = np.asarray(light.direction_from(jnp.array([[0.0, 0.0, 0.0], [2.0, 2.0, 0.0]])))
    np.testing.assert_allclose(L, [[0, 1, 0], [-1, 0, 0]], atol=TOL)


def test_light_rejects_unknown_kind():
    with pytest.raises(ValueError, match="kind"):
        Light([0.0, 1.0, 0.0], kind="spot")
