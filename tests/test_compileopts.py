"""diffenv.compileopts: the options diffenv's own programs compile with, and where they apply.

The test run's ``XLA_FLAGS`` set ``--xla_cpu_use_fusion_emitters=false`` (tests/conftest.py), so
:data:`~diffenv.compileopts.COMPILER_OPTIONS` is empty here (the flag already applies to every
program); the tests of where the options go put one in it themselves.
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
        (None, True),  # no flags: the older emitters
        ("--xla_backend_optimization_level=0", True),  # other flags keep the options
        ("--xla_cpu_use_fusion_emitters_other=1", True),  # a longer name is another flag
        ("--xla_cpu_use_fusion_emitters=true", False),  # the user's flag chooses for every program
        ("--xla_cpu_use_fusion_emitters", False),
        ("--a=1 --xla_cpu_use_fusion_emitters=false --b", False),  # the same value: nothing to add
    ],
)
def test_the_options_follow_the_users_flags(monkeypatch, flags, want):
    if flags is None:
        monkeypatch.delenv("XLA_FLAGS", raising=False)
    else:
        monkeypatch.setenv("XLA_FLAGS", flags)
    assert compileopts._options() == ({EMITTERS: False} if want and ON_0_10 else {})


def test_the_test_run_sets_the_emitters_itself():
    """tests/conftest.py's XLA_FLAGS name the emitters (on jaxlib 0.10): no options are added."""
    assert compileopts.COMPILER_OPTIONS == {}


def test_the_options_compile_and_agree_with_the_defaults(monkeypatch):
    """This jaxlib accepts the options (XLA refuses an unknown one), and a program compiled with
    them computes what the same program compiled with JAX's defaults does: float64 sums of
    n = 1001 terms may be ordered differently, so they agree to n * eps * sum|terms| (below 1e-12
    for the sum, whose terms are at most 1, and 2e-10 for the running sum, whose partial sums
    are at most 1500)."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    opts = compileopts._options()
    assert opts or not ON_0_10

    def f(x):
        return jnp.sum(jnp.sin(x) * jnp.exp(-x * x)), jnp.cumsum(x)

    x = jnp.linspace(-3.0, 3.0, 1001)
    a = jax.jit(f, compiler_options=opts)(x)
    b = jax.jit(f)(x)
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(a[1]), np.asarray(b[1]), rtol=0, atol=2e-10)


def _cube(x, k):
    return k * x**3


def test_filter_jit_passes_the_options_only_where_applied(monkeypatch):
    """A bogus option in COMPILER_OPTIONS reaches XLA, which refuses it: inside applied() the
    options are passed; outside it, and inside applied(False), they are not."""
    monkeypatch.setitem(compileopts.COMPILER_OPTIONS, "xla_no_such_option_for_this_test", True)
    g = compileopts.filter_jit(_cube)
    x = jnp.array([0.5, -1.25, 2.0])
    np.testing.assert_array_equal(np.asarray(g(x, 2.0)), np.asarray(2.0 * x**3))
    with compileopts.applied():
        assert compileopts.is_applied()
        with pytest.raises(Exception, match="xla_no_such_option_for_this_test"):
            g(x, 2.0)
        with compileopts.applied(False):  # blocks nest
            assert not compileopts.is_applied()
            np.testing.assert_array_equal(np.asarray(g(x, 2.0)), np.asarray(2.0 * x**3))
    assert not compileopts.is_applied()


@pytest.fixture
def applied():
    """The test runs inside compileopts.applied()."""
    with compileopts.applied():
        yield


@pytest.mark.parametrize("where", ["jit", "jit of constants", "grad", "vmap", "jvp", "eval_shape", "jacfwd"])
def test_filter_jit_runs_inside_every_transformation(monkeypatch, applied, where):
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


def test_an_exported_function_called_inside_jit_with_constants(tmp_path, monkeypatch, applied):
    """diffenv.exported with a folder and the options applied: called inside jax.jit with no
    tracer among its arguments (its program has run at top level, with the options), it runs
    (a program compiled with the options could not be staged into the jit) and writes nothing."""
    monkeypatch.setattr(exportkey, "PACKAGES", (*exportkey.PACKAGES, __name__.partition(".")[0]))
    monkeypatch.setitem(compileopts.COMPILER_OPTIONS, EMITTERS, False)  # the test run's own value: a real option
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


def test_interruptible_runs_the_worker_in_the_callers_context():
    """fitting.progress.interruptible's worker thread sees the caller's compileopts.applied()."""
    from fitting.progress import interruptible

    seen = []
    with compileopts.applied():
        interruptible(lambda: seen.append(compileopts._APPLIED.get()), lambda: None, lambda: False)
    interruptible(lambda: seen.append(compileopts._APPLIED.get()), lambda: None, lambda: False)
    assert seen == [True, False]


def _scene(geometry, interfaces=1, model="dispersion", filter="bilinear", lights=()):
    import diffenv

    cam = diffenv.Camera.look_at((0.0, 0.5, 4.0), (0, 0, 0), (0, 1, 0), 40.0, 8, 8)
    env = diffenv.procedural_envmap(8, "studio")
    return diffenv.Scene(cam, geometry, env, model, filter=filter, interfaces=interfaces, lights=lights)


def test_kernel_fit_says_where_the_kernel_does_the_work():
    import diffenv
    from diffenv import kernel
    from fitting.solve import kernel_fit

    if not kernel.active():
        pytest.skip("the fused kernel is not active here")
    sphere, torus = diffenv.Sphere(), diffenv.Torus()
    assert kernel_fit([_scene(sphere)], "dispersion", None)
    assert kernel_fit([_scene(sphere, interfaces=2, model="dielectric")], "dielectric", ["eta", "exposure"])
    assert kernel_fit([_scene(torus)], "dispersion", None)  # one interface: the hits by the reference, once per view
    assert kernel_fit([_scene(sphere)], "auto", None)
    assert not kernel_fit([_scene(sphere)], "dispersion", ["eta", "geometry.radius"])  # a pose: the reference's Jacobians
    assert not kernel_fit([_scene(sphere), _scene(sphere, filter="trilinear")], "dispersion", None)
    assert not kernel_fit([_scene(torus, interfaces=2, model="glass")], "glass", None)  # two interfaces need a sphere
    assert not kernel_fit([_scene(torus)], "auto", None)  # auto tries two interfaces
    assert not kernel_fit([_scene(sphere, model="glossy")], "glossy", None)  # Phong: the reference
    import trimesh

    mesh = diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=1))
    assert not kernel_fit([_scene(mesh)], "dispersion", None)  # the reference's hit search, not measured


@pytest.mark.parametrize(("free", "want"), [(None, True), (["eta", "bias", "scale", "power", "geometry.radius"], False)])
def test_a_fit_compiles_with_the_options_where_the_kernel_does_the_work(monkeypatch, free, want):
    """fitting.fit applies the options (seen from its worker thread, by the progress callback)
    exactly where kernel_fit holds; after the fit, nothing is applied."""
    import diffenv
    import fitting
    from diffenv import kernel

    if not kernel.active():
        pytest.skip("the fused kernel is not active here")
    # The test run's own flag leaves COMPILER_OPTIONS empty; the same value put in it changes no
    # program (the wrappers made at import pass none), and is_applied() then says where it would go.
    monkeypatch.setitem(compileopts.COMPILER_OPTIONS, EMITTERS, False)
    scene = _scene(diffenv.Sphere())
    target = np.asarray(diffenv.render(scene, diffenv.Dispersion()))
    seen = set()
    fitting.fit(
        [scene],
        [target],
        model="dispersion",
        free=free,
        strategy="local",
        max_steps=1,
        progress=lambda i, c: seen.add(compileopts.is_applied()),
    )
    assert seen == {want}
    assert not compileopts.is_applied()
