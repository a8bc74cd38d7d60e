"""The robust losses (fitting.local.robust) in float32: finite gradients at zero residuals, exact values.

Zero residuals are common: every masked pixel has ``sqrt(0) * (render - target) = 0``. The
tests run in float32 explicitly (conftest enables x64 for the session, so every array here is
created as float32 and the loss scale is a Python float, which keeps it float32).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitting.local import robust

DELTA = 0.05
# Zeros (masked pixels), tiny values (r^2 underflows to 0 or subnormal in float32), values
# either side of the Huber corner at |r| = DELTA, and large ones, of both signs.
R = np.array([0.0, -0.0, 1e-30, -1e-23, 1e-20, 1e-4, -0.01, 0.049, 0.05, -0.051, 0.2, -3.0, 40.0])


def _reference(loss, r):
    """``rho(r^2)`` and ``d rho(r^2) / dr`` in numpy float64, from the formulas."""
    r = np.asarray(r, dtype=np.float64)
    a = np.abs(r)
    if loss == "huber":
        value = np.where(a <= DELTA, r * r, 2 * DELTA * a - DELTA * DELTA)
        grad = np.where(a <= DELTA, 2 * r, 2 * DELTA * np.sign(r))
    else:  # cauchy
        value = DELTA * DELTA * np.log1p(r * r / (DELTA * DELTA))
        grad = 2 * r / (1 + r * r / (DELTA * DELTA))
    return value, grad


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_loss_float32_values_and_finite_gradients(loss):
    r = jnp.asarray(R, dtype=jnp.float32)
    value = robust(loss, r * r, DELTA)
    grad = jax.vmap(jax.grad(lambda x: robust(loss, x * x, DELTA)))(r)
    assert value.dtype == jnp.float32 and grad.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(grad))), np.asarray(grad)
    want_value, want_grad = _reference(loss, np.asarray(r, dtype=np.float64))
    # float32 arithmetic: a few ulps relative; tiny absolute floor for the underflowed squares.
    np.testing.assert_allclose(np.asarray(value, dtype=np.float64), want_value, rtol=1e-6, atol=1e-30)
    np.testing.assert_allclose(np.asarray(grad, dtype=np.float64), want_grad, rtol=1e-6, atol=1e-30)
    # At an exact zero residual the gradient is exactly 0 (not NaN from sqrt's infinite slope).
    assert float(grad[0]) == 0.0 and float(grad[1]) == 0.0


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_cost_gradient_is_finite_with_masked_residuals(loss):
    # What the bfgs solve differentiates: 0.5 * sum rho((sqrt(w) * (x - t))^2) with masked pixels
    # (w = 0) and one pixel on its target (a zero residual with w = 1).
    t = jnp.asarray([0.3, 0.7, 0.5, 0.1], dtype=jnp.float32)
    w = jnp.asarray([1.0, 0.0, 1.0, 0.0], dtype=jnp.float32)

    def cost(x):
        r = jnp.sqrt(w) * (x - t)
        return 0.5 * jnp.sum(robust(loss, r * r, DELTA))

    x = jnp.asarray([0.3, 0.2, 0.9, 0.1], dtype=jnp.float32)  # pixel 0 on target, 2 beyond delta
    g = np.asarray(jax.grad(cost)(x))
    assert g.dtype == np.float32 and np.all(np.isfinite(g)), g
    _, dref = _reference(loss, np.asarray(w, np.float64) ** 0.5 * (np.asarray(x, np.float64) - np.asarray(t, np.float64)))
    np.testing.assert_allclose(g, 0.5 * dref * np.sqrt(np.asarray(w, np.float64)), rtol=1e-6, atol=1e-30)


def test_l2_is_the_squared_residual():
    r2 = jnp.asarray([0.0, 0.25, 4.0], dtype=jnp.float32)
    np.testing.assert_array_equal(np.asarray(robust("l2", r2, DELTA)), np.asarray(r2))
