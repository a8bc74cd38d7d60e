"""Gradient checks for the GLSL optics (reflect, refract, fresnel_weight, phong) and the safe math.

Forward (jvp) and reverse (vjp) derivatives against central finite differences in float64 at
random points; float32 derivatives against float64 ones; the singular and piecewise points
(normal incidence, the Fresnel clamp, TIR onset, zero vectors) as named tests.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    FD64,
    all_derivatives_finite,
    assert_close,
    assert_finite,
    assert_zero,
    cast_tree,
    check_f32_against_f64,
    check_grads,
    check_one_sided,
    jvp,
    one_sided_fds,
    random_units,
    unit,
)
from hypothesis import given, settings
from hypothesis import strategies as st

import diffenv as de
from diffenv.safemath import dot

HYP = settings(max_examples=12, deadline=None, derandomize=True)


# -- module-level functions: jitted once per shape ---------------------------------------------
def reflect_fn(I, N):
    return de.reflect(I, N)


def refract_fn(I, N, eta):
    return de.refract(I, N, eta)


def refract_rgb_fn(eta_rgb, I, N):
    # Chromatic dispersion: one refraction per channel eta (conventions.md §3.5).
    return jax.vmap(lambda e: de.refract(I, N, e))(eta_rgb)


def fresnel_fn(I, N, bias, scale, power):
    return de.fresnel_weight(I, N, bias, scale, power)


def fresnel_params_fn(bias, scale, power, I, N):
    return de.fresnel_weight(I, N, bias, scale, power)


LIGHTS = {
    "directional": (de.Light((0.3, 1.0, 0.5), (1.0, 0.9, 0.8), "directional"),),
    "point": (de.Light((2.0, 3.0, 4.0), (0.8, 0.8, 1.0), "point"), de.Light((-3.0, 1.0, 2.0), (0.5, 0.4, 0.3), "point")),
}


def phong_fn(kind):
    lights = LIGHTS[kind]

    def f(ambient, diffuse, specular, shininess, position, N, V):
        return de.phong(position, N, V, lights, ambient, diffuse, specular, shininess)

    return f


PHONG = {k: phong_fn(k) for k in LIGHTS}


def facing_pairs(rng, n, min_cos=0.05):
    """Unit I and unit N with dot(N, I) <= -min_cos (N faces the incoming ray)."""
    I = random_units(rng, n)
    N = random_units(rng, n)
    d = np.sum(I * N, axis=-1, keepdims=True)
    N = np.where(d > 0, -N, N)
    d = np.abs(d)
    bad = d[:, 0] < min_cos
    # Tilt the nearly grazing ones towards -I so that every pair is well inside the smooth region.
    N[bad] = unit(N[bad] - 0.5 * I[bad])
    return I, N


# -- reflect -----------------------------------------------------------------------------------
def test_reflect_grads_match_fd():
    rng = np.random.default_rng(0)
    I, N = facing_pairs(rng, 16)
    check_grads(reflect_fn, (I, N), **FD64, name="reflect(I, N)", n_random=3)


# -- refract -----------------------------------------------------------------------------------
def _refract_points(rng, n, eta_lo, eta_hi, k_margin=0.05):
    I, N = facing_pairs(rng, 16 * n)
    eta = rng.uniform(eta_lo, eta_hi, 16 * n)
    d = np.sum(I * N, -1)
    k = 1 - eta**2 * (1 - d**2)
    keep = np.flatnonzero(k > k_margin)[:n]  # away from TIR onset, where sqrt(k) has a kink
    assert keep.size == n
    return I[keep], N[keep], eta[keep]


@pytest.mark.parametrize("eta_range", [(0.3, 0.99), (1.01, 2.5)], ids=["entering", "leaving"])
def test_refract_grads_match_fd(eta_range):
    rng = np.random.default_rng(1)
    I, N, eta = _refract_points(rng, 16, *eta_range)
    check_grads(refract_fn, (I, N, eta), **FD64, name=f"refract(I, N, eta in {eta_range})", n_random=3)


def test_refract_grad_wrt_scalar_eta_matches_fd():
    rng = np.random.default_rng(2)
    I, N, _ = _refract_points(rng, 16, 0.6, 0.7)
    f = lambda eta: de.refract(I, N, eta)  # noqa: E731  one scalar eta broadcast over the batch
    check_grads(f, (jnp.asarray(0.667),), **FD64, name="refract wrt scalar eta")


def test_refract_grad_wrt_each_rgb_eta_matches_fd():
    rng = np.random.default_rng(3)
    I, N, _ = _refract_points(rng, 1, 0.6, 0.7)
    # basis=True: each channel's eta is perturbed on its own.
    check_grads(refract_rgb_fn, (jnp.asarray([0.65, 0.667, 0.69]), I[0], N[0]), **FD64, name="refract wrt eta RGB", basis=True)


@pytest.mark.parametrize("eta", [1e-3, 1.0, 10.0], ids=["eta=1e-3", "eta=1", "eta=10"])
def test_refract_extreme_eta_grads_match_fd(eta):
    rng = np.random.default_rng(4)
    n = 8
    N = random_units(rng, n)
    # Near-normal incidence keeps k = 1 - eta^2 (1 - d^2) >= 0.5 even for eta = 10.
    tilt = random_units(rng, n) * (0.05 if eta > 1 else 0.7)
    I = unit(-N + tilt)
    d = np.sum(I * N, -1)
    assert np.all(1 - eta**2 * (1 - d**2) > 0.5)
    e = np.full(n, eta)
    y = check_grads(refract_fn, (I, N, e), **FD64, name=f"refract at eta={eta}", n_random=3)
    if eta == 1.0:
        # eta = 1: no bending, the refracted ray is I itself.
        assert_close(y, I, rtol=0, atol=1e-15, what="refract(I, N, 1) == I")


def test_refract_tir_gradient_is_finite():
    """k < 0 (TIR): the value is GLSL's zero vector and every derivative is exactly 0."""
    I = unit([0.9, 0.0, -0.3])
    N = np.array([0.0, 0.0, 1.0])
    eta = 1.5  # from inside glass: k = 1 - 2.25 * 0.9^2/0.9 < 0
    d = float(I @ N)
    assert 1 - eta**2 * (1 - d**2) < 0
    r = all_derivatives_finite(refract_fn, (I, N, jnp.asarray(eta)), name="refract under TIR")
    assert_zero(r.value, "refract under TIR")
    assert_zero((r.jvp, r.vjp, r.jac), "refract JVP, VJP and jacfwd under TIR")


def _critical_incidence(eta):
    """A direction I with k(I, N=+z, eta) as close to 0 as float64 allows, and that k."""
    s = 1.0 / eta  # sin of the critical angle
    I = np.array([s, 0.0, -np.sqrt(1 - s * s)])
    return I


@pytest.mark.parametrize("side", ["below", "above"])
@pytest.mark.parametrize("gap", [1e-9, 1e-4])
def test_refract_tir_onset_each_side(side, gap):
    """Just above k = 0 the derivative is the analytic one (one-sided FDs agree); just below it is 0."""
    N = np.array([0.0, 0.0, 1.0])
    eta0 = 1.5
    I = _critical_incidence(eta0)
    # k(eta) = 1 - eta^2 (1 - d^2) decreases with eta; dk/deta = -2 eta (1 - d^2) ~ -1.33.
    d = I @ N
    eta = eta0 - gap / (2 * eta0 * (1 - d * d)) if side == "above" else eta0 + gap / (2 * eta0 * (1 - d * d))
    k = 1 - eta**2 * (1 - d * d)
    assert (k > 0) == (side == "above"), k
    args = (I, N, jnp.asarray(eta))
    tangent = (np.zeros(3), np.zeros(3), jnp.asarray(1.0))
    all_derivatives_finite(refract_fn, args, name=f"refract {gap} {side} TIR onset")
    if side == "above":
        # The step must stay on this side: |dk| = 1.33 * h << k. The second derivative of sqrt(k)
        # is ~ k^-1.5, so the FD truncation error relative to the first derivative is ~ h/k.
        h = 1e-4 * gap
        check_one_sided(refract_fn, args, tangent, eps=h, rtol=1e-3, atol=1e-6, name=f"refract {gap} above TIR onset")
        # Analytic: dT/deta = I - (d + d(sqrt k)/deta) N with d(sqrt k)/deta = -eta (1 - d^2)/sqrt(k).
        expect = I - (d - eta * (1 - d * d) / np.sqrt(k)) * N
        _, jv = jvp(refract_fn, args, tangent)
        assert_close(jv, expect, rtol=1e-5, atol=1e-8, what="refract d/deta above TIR onset vs analytic")
    else:
        _, jv = jvp(refract_fn, args, tangent)
        assert_zero(jv, f"refract d/deta {gap} below TIR onset")


def test_refract_at_tir_onset_exactly_is_documented():
    """k = 0 exactly: the GLSL value eta*I - eta*d*N, and the sqrt term's derivative taken as 0."""
    # eta = 1 and a grazing ray: k = 1 - 1*(1 - 0) = 0 in exact arithmetic and in floats.
    N = np.array([0.0, 0.0, 1.0])
    I = np.array([1.0, 0.0, 0.0])
    eta = jnp.asarray(1.0)
    k = 1 - 1.0 * (1 - (I @ N) ** 2)
    assert k == 0.0
    assert not bool(de.tir_mask(I, N, eta))
    y = all_derivatives_finite(refract_fn, (I, N, eta), name="refract at k = 0").value
    assert_close(y, I, rtol=0, atol=0, what="refract at k = 0 (GLSL value eta*I - eta*d*N)")
    _, jv = jvp(refract_fn, (I, N, eta), (np.zeros(3), np.zeros(3), jnp.asarray(1.0)))
    # dT/deta = I - d N - (d sqrt(k)/deta) N with the last term taken as 0.
    assert_close(jv, I, rtol=0, atol=1e-15, what="refract d/deta at k = 0")
    # eta*I.N rounding: for eta != 1 no float direction gives k = 0 independently of the order of
    # the float operations (eta^2 (1 - d^2) = 1 has no dyadic solution but d = 0, eta = 1), so at
    # a few ulps around the critical angle check finiteness and the value up to sqrt(rounding).
    eta2 = 1.5
    z0 = -np.sqrt(1 - 1 / eta2**2)
    for step in range(-6, 7):
        z = z0 + step * np.spacing(1.0)
        I2 = np.array([np.sqrt(1 - z * z), 0.0, z])
        args = (I2, N, jnp.asarray(eta2))
        y = np.asarray(all_derivatives_finite(refract_fn, args, name=f"refract {step} ulp from the critical angle").value)
        glsl_k0 = eta2 * I2 - eta2 * z * N
        ok = np.all(y == 0) or np.max(np.abs(y - glsl_k0)) < 1e-7
        assert ok, f"refract {step} ulp from the critical angle: {y}, expected 0 (TIR) or ~{glsl_k0}"


def test_refract_eta_above_one_from_inside_grads_match_fd():
    """Leaving glass (eta = 1.5, the normal facing the ray inside the object), below the critical angle."""
    rng = np.random.default_rng(5)
    n = 12
    N = random_units(rng, n)
    I = unit(-N + 0.5 * random_units(rng, n))  # within ~30 degrees of the normal: sin < 0.6 < 1/1.5
    d = np.sum(I * N, -1)
    assert np.all(1 - 1.5**2 * (1 - d**2) > 0.1)
    check_grads(refract_fn, (I, N, np.full(n, 1.5)), **FD64, name="refract eta=1.5 from inside", n_random=3)


def test_refract_grazing_incidence_is_finite():
    """d = 0 exactly (grazing) with eta < 1: k = 1 - eta^2 > 0, derivatives finite and FD-correct."""
    N = np.array([0.0, 1.0, 0.0])
    I = np.array([1.0, 0.0, 0.0])
    all_derivatives_finite(refract_fn, (I, N, jnp.asarray(0.667)), name="refract at grazing incidence")
    check_grads(refract_fn, (I, N, jnp.asarray(0.667)), **FD64, name="refract at grazing incidence", basis=True)


# -- Fresnel weight ----------------------------------------------------------------------------
@HYP
@given(
    bias=st.floats(0.0, 0.3),
    scale=st.floats(0.2, 0.6),
    power=st.floats(0.3, 6.0),
    seed=st.integers(0, 2**16),
)
def test_fresnel_weight_grads_match_fd(bias, scale, power, seed):
    rng = np.random.default_rng(seed)
    I, N = facing_pairs(rng, 1, min_cos=0.05)
    I, N = I[0], N[0]
    base = 1 + I @ N
    # w = bias + scale*base^power stays in [0, 0.9]: strictly inside the clamp, a smooth point.
    check_grads(fresnel_fn, (I, N, bias, scale, power), **FD64, name=f"fresnel_weight (base {base:.3f})", basis=True)


@pytest.mark.parametrize("power", [1e-4, 200.0])
def test_fresnel_extreme_power_grads_match_fd(power):
    rng = np.random.default_rng(6)
    n = 8
    I, N = facing_pairs(rng, n, min_cos=0.05)
    base = 1 + np.sum(I * N, -1)
    # base in [0.05, 0.95]: pow(base, 1e-4) ~ 1 - 1e-4*|ln base|, pow(base, 200) underflows to ~0
    # smoothly; both are smooth there. bias/scale keep w inside (0, 1).
    bias, scale = (0.0, 0.9) if power < 1 else (0.1, 0.5)
    f = lambda b, s, p, I, N: de.fresnel_weight(I, N, b, s, p)  # noqa: E731
    args = (jnp.full(n, bias), jnp.full(n, scale), jnp.full(n, power), I, N)
    check_grads(f, args, **FD64, name=f"fresnel_weight power={power} (base {base.min():.2f}..{base.max():.2f})", n_random=4)
    all_derivatives_finite(f, args, name=f"fresnel_weight power={power}")


@pytest.mark.parametrize("power", [0.5, 1.0, 2.0, 1e-4, 200.0])
def test_fresnel_power_gradient_is_zero_at_normal_incidence(power):
    """1 + dot(N, I) = 0 exactly: d/dpower = 0 (the limit of x^p ln x), never NaN; w = bias."""
    I = np.array([0.0, 0.0, -1.0])
    N = np.array([0.0, 0.0, 1.0])
    assert 1 + I @ N == 0.0
    bias, scale = 0.1, 0.9
    args = (jnp.asarray(bias), jnp.asarray(scale), jnp.asarray(power), I, N)
    r = all_derivatives_finite(fresnel_params_fn, args, name=f"fresnel at normal incidence, power {power}")
    assert float(r.value) == bias, f"w at normal incidence should be bias = {bias}, got {float(r.value)}"
    db, ds, dp = (float(np.asarray(j).ravel()[0]) for j in r.jac[:3])  # forward mode (jacfwd)
    assert dp == 0.0, f"d w / d power at normal incidence: expected 0, got {dp}"
    assert ds == 0.0, f"d w / d scale = pow(0, power) = 0, got {ds}"
    assert db == 1.0, f"d w / d bias = 1 inside the clamp, got {db}"
    assert float(r.vjp[2]) == 0.0, f"reverse-mode d w / d power at normal incidence: expected 0, got {float(r.vjp[2])}"
    # One side only exists (base >= 0): approaching normal incidence, d/dpower -> 0 like x^p ln x.
    for x in (1e-6, 1e-10):
        I2 = np.array([0.0, 0.0, -(1 - x)])  # not unit, but base = x exactly as the formula reads it
        r2 = all_derivatives_finite(fresnel_params_fn, args[:3] + (I2, N), name=f"fresnel at base {x}")
        base = 1 + I2 @ N
        expect = scale * base**power * np.log(base)
        assert_close(r2.jac[2], expect, rtol=1e-9, atol=1e-300, what=f"d w / d power at base {base:.1e}")


def test_fresnel_grazing_incidence_grads_match_fd():
    """dot(N, I) = 0: base = 1, pow(1, p) = 1 and d/dp = ln(1) * 1 = 0; w = bias + scale."""
    I = np.array([1.0, 0.0, 0.0])
    N = np.array([0.0, 0.0, 1.0])
    args = (jnp.asarray(0.05), jnp.asarray(0.5), jnp.asarray(3.0), I, N)
    y = check_grads(fresnel_params_fn, args, **FD64, name="fresnel at grazing incidence", basis=False)
    assert_close(y, 0.55, rtol=0, atol=1e-15, what="w at grazing incidence")
    r = all_derivatives_finite(fresnel_params_fn, args, name="fresnel at grazing incidence")
    assert float(np.ravel(r.jac[2])[0]) == 0.0, (
        f"d w / d power at grazing incidence: expected ln(1) = 0, got {float(np.ravel(r.jac[2])[0])}"
    )


@pytest.mark.parametrize("bias,scale", [(1.5, 0.5), (-2.0, 0.5), (1.0 + 1e-9, 0.0), (2.0, -0.5)])
def test_fresnel_saturated_clamp_has_zero_gradient(bias, scale):
    """w clamped to 0 or 1 for every direction: all derivatives exactly 0 and finite."""
    rng = np.random.default_rng(7)
    I, N = facing_pairs(rng, 32, min_cos=0.0)
    I = np.concatenate([I, [[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]])  # plus normal and grazing incidence
    N = np.concatenate([N, [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]])
    n = len(I)
    args = (jnp.full(n, bias), jnp.full(n, scale), jnp.full(n, 2.0), I, N)
    r = all_derivatives_finite(fresnel_params_fn, args, name=f"saturated fresnel bias={bias} scale={scale}", jac_argnums=())
    assert np.all((np.asarray(r.value) == 0.0) | (np.asarray(r.value) == 1.0))
    assert_zero((r.jvp, r.vjp), f"saturated fresnel JVP and VJP bias={bias} scale={scale}")


@pytest.mark.parametrize("scale", [0.5, -0.5, 0.0])
@pytest.mark.parametrize("dtype,power", [(jnp.float32, 200.0), (jnp.float64, 2000.0)], ids=["float32-200", "float64-2000"])
def test_fresnel_weight_overflowing_pow_has_finite_gradient(dtype, power, scale):
    """Regression: a base above 1 (here 1.6: a missed ray's placeholder normal in a render) and a
    large power overflow pow to inf. The VJP was NaN (0 * inf behind the clamp) and the value NaN
    for scale = 0. Now w is its limit (1, 0 or bias) with zero derivatives in scale and power."""
    I = jnp.asarray([0.0, 0.6, 0.8], dtype)
    N = jnp.asarray([0.0, 0.0, 1.0], dtype)
    args = (jnp.asarray(0.1, dtype), jnp.asarray(scale, dtype), jnp.asarray(power, dtype), I, N)
    r = all_derivatives_finite(fresnel_params_fn, args, name=f"fresnel with pow overflow ({dtype.__name__}, scale {scale})")
    expect = {0.5: 1.0, -0.5: 0.0, 0.0: 0.1}[scale]
    assert_close(r.value, expect, rtol=1e-6, atol=0, what="w when pow overflows")
    assert_zero([r.vjp[1], r.vjp[2], r.vjp[3], r.vjp[4]], "VJP in scale, power, I and N when pow overflows")
    assert float(np.ravel(r.jac[0])[0]) == (1.0 if scale == 0.0 else 0.0)


@pytest.mark.parametrize("edge", [0.0, 1.0])
def test_fresnel_weight_derivative_at_clamp_kink_is_one(edge):
    """Regression: at w = 0 or 1 exactly the docstring promises the derivative 1 (jnp.clip gave 1/2).

    Each side is checked with one-sided FDs (inside: slope = the unclamped one; outside: 0), and
    the value at the kink is the clamp edge itself.
    """
    I = jnp.asarray(unit([0.6, 0.0, -0.8]))
    N = jnp.asarray([0.0, 0.0, 1.0])
    power = 2.0
    scale = 0.5
    # bias that puts w exactly on the edge, w = bias + scale*base^p == edge in floats: start from
    # the real-number solution and search the neighbouring floats for an exact hit.
    unclamped = lambda b: jnp.asarray(b) + jnp.asarray(scale) * de.safe_pow(1.0 + dot(N, I), power)  # noqa: E731
    b0 = edge - float(unclamped(0.0))
    hits = [b for b in (b0 + k * np.spacing(max(abs(b0), 1e-300)) for k in range(-8, 9)) if float(unclamped(b)) == edge]
    assert hits, "no float bias puts w exactly on the clamp edge"
    bias_k = jnp.asarray(hits[0])
    assert float(de.fresnel_weight(I, N, bias_k, scale, power)) == edge
    args = lambda b: (b, jnp.asarray(scale), jnp.asarray(power), I, N)  # noqa: E731
    r = all_derivatives_finite(fresnel_params_fn, args(bias_k), name=f"fresnel at the kink w = {edge}")
    assert float(np.ravel(r.jac[0])[0]) == 1.0, (
        f"forward-mode d w/d bias at the kink w = {edge}: expected 1, got {float(np.ravel(r.jac[0])[0])}"
    )
    rev = float(jax.jit(jax.grad(fresnel_params_fn))(*args(bias_k)))
    assert rev == 1.0, f"reverse-mode d w/d bias at the kink w = {edge}: expected 1, got {rev}"
    inward = 1.0 if edge == 0.0 else -1.0
    tangent = (jnp.asarray(1.0), jnp.asarray(0.0), jnp.asarray(0.0), np.zeros(3), np.zeros(3))
    for side, offset, slope in (("inside", inward * 1e-3, 1.0), ("outside", -inward * 1e-3, 0.0)):
        jv, _, fwd, bwd = one_sided_fds(fresnel_params_fn, args(jnp.asarray(bias_k + offset)), tangent, eps=1e-7)
        for name, fd in (("forward", fwd), ("backward", bwd)):
            assert_close(fd, slope, rtol=0, atol=1e-6, what=f"{side} the kink w = {edge}: {name} FD")
        assert float(jv[0]) == slope, f"{side} the kink w = {edge}: AD slope {float(jv[0])}, expected {slope}"


def test_fresnel_clamp_kink_in_power_each_side():
    """The kink where bias + scale*base^power crosses 1, approached by varying power."""
    I = unit([0.8, 0.0, -0.6])
    N = np.array([0.0, 0.0, 1.0])
    base = 1 + I @ N  # 0.4
    bias, scale = 0.5, 2.0
    p_k = np.log((1 - bias) / scale) / np.log(base)  # base^p_k = 0.25: w = 1 exactly at p_k
    args = lambda p: (jnp.asarray(bias), jnp.asarray(scale), jnp.asarray(p), I, N)  # noqa: E731
    tangent = (jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(1.0), np.zeros(3), np.zeros(3))
    # p > p_k: base^p smaller, w < 1 (inside); p < p_k: clamped to 1.
    check_one_sided(fresnel_params_fn, args(p_k + 1e-3), tangent, eps=1e-7, rtol=1e-5, atol=1e-9, name="fresnel in power, inside the clamp")
    check_one_sided(fresnel_params_fn, args(p_k - 1e-3), tangent, eps=1e-7, rtol=0, atol=1e-12, name="fresnel in power, clamped")
    jv_out = one_sided_fds(fresnel_params_fn, args(p_k - 1e-3), tangent, eps=1e-7)[0]
    assert float(jv_out[0]) == 0.0
    jv_in = one_sided_fds(fresnel_params_fn, args(p_k + 1e-3), tangent, eps=1e-7)[0]
    expect = scale * base ** (p_k + 1e-3) * np.log(base)
    assert_close(jv_in, expect, rtol=1e-10, atol=0, what="d w/d power inside the clamp vs analytic")
    all_derivatives_finite(fresnel_params_fn, args(p_k), name="fresnel at the kink in power")


# -- Phong -------------------------------------------------------------------------------------
def _phong_points(rng, n, kind):
    position = rng.uniform(-0.5, 0.5, (n, 3))
    N = random_units(rng, n)
    V = random_units(rng, n)
    lights = LIGHTS[kind]
    Ls = [np.asarray(light.direction_from(jnp.asarray(position))) for light in lights]
    N = np.where((np.sum(N * Ls[0], -1) < 0)[:, None], -N, N)  # face the first light
    # Keep only points where every light is well in front (N.L > 0.1) and the highlight base R.V
    # is away from 0 (the max(., 0) kink), so that the function is smooth in all inputs.
    keep = np.ones(n, bool)
    for L in Ls:
        ndl = np.sum(N * L, -1)
        R = -L + 2 * ndl[:, None] * N
        keep &= (ndl > 0.1) & (np.sum(R * V, -1) > 0.1)
    idx = np.flatnonzero(keep)
    return position[idx], N[idx], V[idx]


@pytest.mark.parametrize("kind", list(LIGHTS))
def test_phong_grads_match_fd(kind):
    rng = np.random.default_rng(8)
    position, N, V = _phong_points(rng, 400, kind)
    position, N, V = position[:6], N[:6], V[:6]
    assert len(position) == 6
    terms = (jnp.asarray([0.05, 0.04, 0.03]), jnp.asarray([0.6, 0.5, 0.4]), jnp.asarray([0.4, 0.45, 0.5]), jnp.asarray(12.0))
    f = PHONG[kind]
    # Each of the 10 Phong scalars (ambient, diffuse, specular RGB, shininess) on its own, plus
    # random directions over everything (terms, positions, normals, view directions).
    check_grads(f, terms + (position, N, V), **FD64, name=f"phong ({kind})", basis=(0, 1, 2, 3))


def test_phong_shininess_gradient_is_finite_where_highlight_vanishes():
    """max(R.V, 0) = 0 (viewer opposite the highlight) and N.L <= 0: finite, zero d/dshininess."""
    f = PHONG["directional"]
    L = unit([0.3, 1.0, 0.5])
    # N = L with the viewer opposite the highlight (R = L, V = -L: R.V = -1, clamped to 0), and
    # N = -L (the light behind the surface; the highlight is masked).
    N = np.stack([L, -L])
    V = np.stack([-L, L])
    terms = (jnp.asarray([0.05] * 3), jnp.asarray([0.6] * 3), jnp.asarray([0.4] * 3))
    for sh in (1e-4, 0.5, 1.0, 200.0):
        args = terms + (jnp.asarray(sh), np.zeros((2, 3)), N, V)
        r = all_derivatives_finite(f, args, name=f"phong at R.V <= 0, shininess {sh}")
        assert_zero(r.jac[3], f"no highlight: d/dshininess at shininess {sh}")


# -- safe math ---------------------------------------------------------------------------------
@HYP
@given(x=st.floats(1e-3, 1e3), p=st.floats(-3.0, 5.0))
def test_safe_pow_grads_match_fd(x, p):
    check_grads(de.safe_pow, (x, p), eps=1e-6 * min(1.0, x), rtol=1e-6, atol=1e-8, name=f"safe_pow({x}, {p})", basis=True)


@HYP
@given(x=st.floats(1e-4, 1e4))
def test_safe_sqrt_grads_match_fd(x):
    check_grads(de.safe_sqrt, (x,), eps=1e-6 * x, rtol=1e-6, atol=1e-10, name=f"safe_sqrt({x})", basis=True)


@HYP
@given(num=st.floats(-10, 10), den=st.one_of(st.floats(-10, -1e-2), st.floats(1e-2, 10)))
def test_safe_div_grads_match_fd(num, den):
    check_grads(de.safe_div, (num, den), eps=1e-6 * min(1.0, abs(den)), rtol=1e-6, atol=1e-8, name=f"safe_div({num}, {den})", basis=True)


def test_safe_normalize_grads_match_fd():
    rng = np.random.default_rng(9)
    v = rng.standard_normal((8, 3)) * np.exp(rng.uniform(-3, 3, (8, 1)))
    check_grads(de.safe_normalize, (v,), **FD64, name="safe_normalize", n_random=4)


def test_safe_sqrt_gradient_at_zero_and_below_is_zero():
    for x in (0.0, -1e-300, -1.0):
        assert float(de.safe_sqrt(x)) == 0.0
        assert float(jax.grad(de.safe_sqrt)(x)) == 0.0
        assert float(jax.jvp(de.safe_sqrt, (x,), (1.0,))[1]) == 0.0
    # One side: just above 0 the derivative is the analytic 1/(2 sqrt(x)), large but finite.
    for x in (1e-300, 1e-12):
        assert_close(jax.grad(de.safe_sqrt)(x), 0.5 / np.sqrt(x), rtol=1e-12, atol=0, what=f"safe_sqrt'({x})")


def test_safe_normalize_zero_vector_has_zero_gradient():
    for dt in (jnp.float32, jnp.float64):
        # The zero vector, and vectors whose squared length underflows (1e-30 in float32, 1e-170
        # in float64): mapped to 0 with zero derivatives (see the report on tiny vectors).
        v = jnp.asarray([[0.0, 0.0, 0.0], [-0.0, 0.0, 0.0], [1e-30, 0.0, 0.0], [1e-170, 1e-170, 0.0], [3.0, 4.0, 0.0]], dt)
        r = all_derivatives_finite(de.safe_normalize, (v,), name=f"safe_normalize near 0 ({dt.__name__})")
        assert_zero(r.value[:2], "safe_normalize(0)")
        jac = np.asarray(r.jac[0]).reshape(5, 3, 5, 3)
        assert_zero(jac[:2, :, :2], "safe_normalize Jacobian at 0")
        assert_zero(np.asarray(r.vjp[0])[:2], "safe_normalize VJP at 0")
        assert_close(r.value[4], [0.6, 0.8, 0.0], rtol=0, atol=1e-7, what="safe_normalize((3, 4, 0))")


@pytest.mark.parametrize("p", [0.0, 0.5, 1.0, 2.0])
def test_safe_pow_at_zero_base(p):
    """x = 0: value 0 for p > 0 and 1 for p = 0; d/dp = 0 (the limit); d/dx finite (0)."""
    y = de.safe_pow(0.0, p)
    assert float(y) == (1.0 if p == 0 else 0.0)
    for jac in (jax.jacfwd(de.safe_pow, argnums=(0, 1))(0.0, p), jax.jacrev(de.safe_pow, argnums=(0, 1))(0.0, p)):
        assert_finite(jac, f"safe_pow derivatives at (0, {p})")
        assert float(jac[1]) == 0.0, f"d/dp pow(0, {p}) should be 0, got {float(jac[1])}"
    # Negative bases (rounding below 0) behave like 0.
    assert_zero(jax.grad(de.safe_pow, argnums=(0, 1))(-1e-17, p), f"safe_pow derivatives at (-1e-17, {p})")


def test_safe_div_zero_denominator_is_finite():
    for den in (0.0, -0.0):
        assert float(de.safe_div(1.0, den)) == 0.0
        assert float(de.safe_div(1.0, den, fill=3.0)) == 3.0
        assert_zero(jax.grad(de.safe_div, argnums=(0, 1))(1.0, den), "safe_div gradient at den = 0")


# -- float32 -----------------------------------------------------------------------------------
def test_optics_float32_derivatives_match_float64():
    rng = np.random.default_rng(10)
    I, N, eta = _refract_points(rng, 16, 0.5, 0.95, k_margin=0.2)
    check_f32_against_f64(reflect_fn, (I, N), name="reflect float32")
    check_f32_against_f64(refract_fn, (I, N, eta), name="refract float32")
    base = 1 + np.sum(I * N, -1)
    assert base.min() > 0.02
    check_f32_against_f64(fresnel_fn, (I, N, np.full(16, 0.1), np.full(16, 0.8), np.full(16, 2.5)), name="fresnel float32")
    position, Np, V = _phong_points(rng, 400, "point")
    terms = (np.asarray([0.05, 0.04, 0.03]), np.asarray([0.6, 0.5, 0.4]), np.asarray([0.4, 0.45, 0.5]), np.asarray(8.0))
    # Light() stores float64 arrays (jnp.asarray(..., dtype=float) under x64): cast the lights too.
    lights32 = cast_tree(LIGHTS["point"], jnp.float32)

    def phong32(ambient, diffuse, specular, shininess, position, N, V):
        lights = lights32 if position.dtype == jnp.float32 else LIGHTS["point"]
        return de.phong(position, N, V, lights, ambient, diffuse, specular, shininess)

    check_f32_against_f64(phong32, terms + (position[:8], Np[:8], V[:8]), name="phong float32")


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64], ids=["float32", "float64"])
def test_optics_extremes_are_finite_in_both_dtypes(dtype):
    """Normal/grazing incidence, TIR below/at/above onset, eta 1e-3 and 10, power 1e-4 and 200."""
    N = jnp.asarray([0.0, 0.0, 1.0], dtype)
    dirs = jnp.asarray(
        [[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.6, 0.0, -0.8], [2 / 3, 0.0, -np.sqrt(5) / 3], [0.99, 0.0, -np.sqrt(1 - 0.99**2)]], dtype
    )
    for eta in (1e-3, 0.667, 1.0, 1.5, 10.0):
        for I in dirs:
            e = jnp.asarray(eta, dtype)
            all_derivatives_finite(refract_fn, (I, N, e), name=f"refract {dtype.__name__} eta={eta} I={np.asarray(I)}")
    for power in (1e-4, 0.5, 1.0, 2.0, 200.0):
        for I in dirs:
            args = (jnp.asarray(0.1, dtype), jnp.asarray(0.9, dtype), jnp.asarray(power, dtype), I, N)
            y = all_derivatives_finite(fresnel_params_fn, args, name=f"fresnel {dtype.__name__} power={power} I={np.asarray(I)}").value
            assert y.dtype == dtype
    assert dot(dirs, N).dtype == dtype
