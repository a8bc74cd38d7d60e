"""diffenv.compileopts: the options diffenv's own programs compile with, and where they apply.

The test run's ``XLA_FLAGS`` set ``--xla_cpu_use_fusion_emitters=false`` (tests/conftest.py), so
:data:`~diffenv.compileopts.COMPILER_OPTIONS` is that option here, as for a user without flags:
every library program the tests run is compiled with it at top level.
"""

from importlib.metadata import version

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffenv import compileopts, exported, exportkey

ON_0_10 = version("jaxlib").startswith("0.10.")
EMITTERS = "xla_cpu_use_fusion_emitters"


@pytest.mark.parametrize(
    ("flags", "want"),
    [
        (None, False),  # no flags: the older emitters
        ("--xla_backend_optimization_level=0", False),  # other flags keep the options
        ("--xla_cpu_use_fusion_emitters_other=1", False),  # a longer name is another flag
        ("--xla_cpu_use_fusion_emitters=true", True),  # the user's value is the option's
        ("--xla_cpu_use_fusion_emitters", True),  # a bare boolean flag is true
        ("--a=1 --xla_cpu_use_fusion_emitters=1 --xla_cpu_use_fusion_emitters=FALSE --b", False),  # the last one counts
        ("--xla_cpu_use_fusion_emitters=yes", None),  # not a value diffenv reads: no options (XLA says the rest)
    ],
)
def test_the_options_follow_the_users_flags(monkeypatch, flags, want):
    if flags is None:
        monkeypatch.delenv("XLA_FLAGS", raising=False)
    else:
        monkeypatch.setenv("XLA_FLAGS", flags)
    expected = {} if want is None or not ON_0_10 else {EMITTERS: want}
    assert compileopts._options() == expected


def test_the_test_run_has_the_options():
    assert compileopts.COMPILER_OPTIONS == ({EMITTERS: False} if ON_0_10 else {})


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


def _cube(x, k):
    return k * x**3


def test_filter_jit_passes_the_options_at_top_level(monkeypatch):
    """A bogus option in COMPILER_OPTIONS reaches XLA, which refuses it: the options are passed."""
    monkeypatch.setitem(compileopts.COMPILER_OPTIONS, "xla_no_such_option_for_this_test", True)
    g = compileopts.filter_jit(_cube)
    with pytest.raises(Exception, match="xla_no_such_option_for_this_test"):
        g(jnp.ones(3), 2.0)


@pytest.mark.parametrize("where", ["jit", "jit of constants", "grad", "vmap", "jvp", "eval_shape", "jacfwd"])
def test_filter_jit_runs_inside_every_transformation(monkeypatch, where):
    """JAX refuses compiler_options on a jit staged into jax.jit or jax.grad: inside a
    transformation filter_jit is plain equinox.filter_jit. A bogus option shows which path ran
    (XLA would refuse it). Values against k x^3 and its derivative 3 k x^2 by hand (float64,
    exact inputs: equal up to one rounding)."""
    monkeypatch.setitem(compileopts.COMPILER_OPTIONS, "xla_no_such_option_for_this_test", True)
    g = compileopts.filter_jit(_cube)
    x = jnp.array([0.5, -1.25, 2.0])
    cube = np.asarray(2.0 * x**3)
    slope = np.asarray(6.0 * x**2)
    if where == "jit":
        got = jax.jit(lambda v: g(v, 2.0))(x)
        want = cube
    elif where == "jit of constants":  # x closed over: no tracer among the arguments, still staged
        got = jax.jit(lambda: g(x, 2.0))()
        want = cube
    elif where == "grad":
        got = jax.grad(lambda v: jnp.sum(g(v, 2.0)))(x)
        want = slope
    elif where == "vmap":
        got = jax.vmap(lambda v: g(v, 2.0))(x)
        want = cube
    elif where == "jvp":
        got = jax.jvp(lambda v: g(v, 2.0), (x,), (jnp.ones(3),))[1]
        want = slope
    elif where == "eval_shape":
        out = jax.eval_shape(lambda v: g(v, 2.0), x)
        assert (out.shape, out.dtype) == (x.shape, x.dtype)
        return
    else:
        got = jnp.diagonal(jax.jacfwd(lambda v: g(v, 2.0))(x))
        want = slope
    np.testing.assert_allclose(np.asarray(got), want, rtol=2e-16, atol=0)


def test_an_exported_function_called_inside_jit_with_constants(tmp_path, monkeypatch):
    """diffenv.exported with a folder: called inside jax.jit with no tracer among its arguments,
    it runs as plain equinox.filter_jit (a loaded program, compiled with the options, could not
    be staged) and writes nothing."""
    monkeypatch.setattr(exportkey, "PACKAGES", (*exportkey.PACKAGES, __name__.partition(".")[0]))
    prev = exported.folder()
    exported.enable(tmp_path / "exp")
    try:
        f = exported.filter_jit(_cube)
        x = jnp.array([0.5, -1.25, 2.0])
        np.testing.assert_array_equal(np.asarray(f(x, 2.0)), np.asarray(2.0 * x**3))  # top level: exported
        written = sorted(p.name for p in (tmp_path / "exp").iterdir())
        assert written
        # The same wrapper and key: its program has run once, so a failure to stage it would be raised.
        got = jax.jit(lambda: f(x, 2.0))()  # x closed over: a concrete array, no tracer
        np.testing.assert_array_equal(np.asarray(got), np.asarray(2.0 * x**3))
        assert sorted(p.name for p in (tmp_path / "exp").iterdir()) == written
    finally:
        exported.enable(prev)
