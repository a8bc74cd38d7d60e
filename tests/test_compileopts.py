"""diffenv.compileopts: the options diffenv's own programs compile with.

The test run sets ``XLA_FLAGS`` with the emitters flag itself (tests/conftest.py), so the
module-level :data:`~diffenv.compileopts.COMPILER_OPTIONS` is empty here; these tests call the
function that computes it under the environments a user may have.
"""

from importlib.metadata import version

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffenv import compileopts

ON_0_10 = version("jaxlib").startswith("0.10.")


def test_older_emitters_on_the_measured_jaxlib(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert compileopts._options() == ({"xla_cpu_use_fusion_emitters": False} if ON_0_10 else {})


@pytest.mark.parametrize("flags", ["--xla_cpu_use_fusion_emitters=true", "--xla_dump_to=/tmp/x --xla_cpu_use_fusion_emitters=false"])
def test_the_users_emitters_flag_is_left_alone(monkeypatch, flags):
    monkeypatch.setenv("XLA_FLAGS", flags)
    assert compileopts._options() == {}


def test_other_xla_flags_keep_the_options(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=0")
    assert compileopts._options() == ({"xla_cpu_use_fusion_emitters": False} if ON_0_10 else {})


def test_the_options_compile_and_agree_with_the_defaults(monkeypatch):
    """This jaxlib accepts the options (XLA refuses an unknown one), and a program compiled with
    them computes what the same program compiled with JAX's defaults does: float64 sums of
    n = 1001 terms may be ordered differently, so they agree to n * eps * sum|terms| (below 1e-12
    for the sum, whose terms are at most 1, and 2e-10 for the running sum, whose partial sums
    are at most 1500)."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    opts = compileopts._options()

    def f(x):
        return jnp.sum(jnp.sin(x) * jnp.exp(-x * x)), jnp.cumsum(x)

    x = jnp.linspace(-3.0, 3.0, 1001)
    a = jax.jit(f, compiler_options=opts)(x)
    b = jax.jit(f)(x)
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(a[1]), np.asarray(b[1]), rtol=0, atol=2e-10)


def test_filter_jit_uses_the_options():
    """filter_jit is equinox.filter_jit with COMPILER_OPTIONS: a bogus option in their place
    reaches XLA, which refuses it (so the options are really passed on)."""
    saved = dict(compileopts.COMPILER_OPTIONS)
    compileopts.COMPILER_OPTIONS["xla_no_such_option_for_this_test"] = True
    try:
        g = compileopts.filter_jit(lambda x: x + 1.0)
        with pytest.raises(Exception, match="xla_no_such_option_for_this_test"):
            g(jnp.ones(3))
    finally:
        compileopts.COMPILER_OPTIONS.clear()
        compileopts.COMPILER_OPTIONS.update(saved)
