"""diffenv.compileopts: the options diffenv's own programs compile with, and where they apply.

The test run's ``XLA_FLAGS`` set ``--xla_cpu_use_fusion_emitters=false`` (tests/conftest.py), so
:data:`~diffenv.compileopts.COMPILER_OPTIONS` is empty here (the flag already applies to every
program); the tests of where the options go put one in it themselves.
"""

import contextlib
import os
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


def test_the_test_runs_options():
    """tests/conftest.py's XLA_FLAGS name the emitters on jaxlib 0.10 (not under
    DIFFENV_TEST_FULL_OPT=1): then no options are added."""
    named = EMITTERS in os.environ.get("XLA_FLAGS", "")
    assert compileopts.COMPILER_OPTIONS == ({EMITTERS: False} if ON_0_10 and not named else {})


def test_this_jaxlib_accepts_the_options(monkeypatch):
    """XLA refuses an unknown option: a program compiled with the options computes k x^3 of exact
    inputs exactly (float64; one rounding at most, rtol 2e-16)."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    opts = compileopts._options()
    assert opts or not ON_0_10
    x = np.array([0.5, -1.25, 2.0, 3.0])
    got = jax.jit(lambda v: 2.0 * v**3, compiler_options=opts)(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(got), 2.0 * x**3, rtol=2e-16, atol=0)


class _Poly:
    """A class whose methods are wrapped (the wrapper binds the instance, as equinox's does)."""

    def __init__(self, k):
        self.k = k

    @compileopts.filter_jit
    def cube(self, x):
        return self.k * x**3

    @exported.filter_jit
    def square(self, x):
        return self.k * x**2


def test_wrapped_methods_bind_their_instance():
    x = jnp.array([0.5, -1.25, 2.0])
    p = _Poly(2.0)
    np.testing.assert_array_equal(np.asarray(p.cube(x)), np.asarray(2.0 * x**3))
    np.testing.assert_array_equal(np.asarray(p.square(x)), np.asarray(2.0 * x**2))
    with compileopts.applied():
        np.testing.assert_array_equal(np.asarray(p.cube(x)), np.asarray(2.0 * x**3))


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
    """fitting.progress.interruptible's worker thread sees the caller's compileopts.applied() and
    the caller's jax_enable_x64 (jax.enable_x64 blocks are thread-local; the test run is in x64)."""
    from fitting.progress import interruptible

    seen = []

    def look():
        seen.append((compileopts._APPLIED.get(), jnp.asarray(1.0).dtype))

    with compileopts.applied():
        interruptible(look, lambda: None, lambda: False)
    with jax.enable_x64(False):
        interruptible(look, lambda: None, lambda: False)
    assert seen == [(True, jnp.dtype("float64")), (False, jnp.dtype("float32"))]


def _scene(geometry, interfaces=1, model="dispersion", filter="bilinear", dtype=None):
    import diffenv
    from diffenv.presets import cast_floats

    cam = diffenv.Camera.look_at((0.0, 0.5, 4.0), (0, 0, 0), (0, 1, 0), 40.0, 8, 8)
    env = diffenv.procedural_envmap(8, "studio")
    scene = diffenv.Scene(cam, geometry, env, model, filter=filter, interfaces=interfaces)
    return scene if dtype is None else cast_floats(scene, dtype)


def test_kernel_fit_where_no_fit_is_run():
    """The rule's cases that are its own choices (a mesh, whose hits the reference finds, counts
    as not) or that need many fits (auto): by hand."""
    import trimesh

    import diffenv
    from diffenv import kernel
    from fitting.solve import kernel_fit

    if not kernel.active():
        pytest.skip("the fused kernel is not active here")
    sphere, torus, plane = diffenv.Sphere(), diffenv.Torus(), diffenv.Plane()
    assert kernel_fit([_scene(sphere)], "auto")
    assert kernel_fit([_scene(plane)], "auto")  # open: auto tries no two-interface candidate
    assert not kernel_fit([_scene(torus)], "auto")  # closed: its two-interface candidates take the reference
    assert not kernel_fit([_scene(sphere, model="glossy")], "glossy")  # Phong: the reference
    assert not kernel_fit([_scene(sphere), _scene(sphere, filter="trilinear")], "dispersion")
    assert not kernel_fit([_scene(torus, interfaces=2, model="glass")], "glass")  # two interfaces need a sphere
    mesh = diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=1))
    assert not kernel_fit([_scene(mesh)], "dispersion")


@pytest.mark.parametrize(
    ("case", "scene_kw", "fit_kw"),
    [
        ("sphere", {}, {}),
        (
            "sphere, two interfaces, exposure free",
            {"interfaces": 2, "model": "dielectric"},
            {"model": "dielectric", "free": ["eta", "exposure"]},
        ),
        ("torus", {"geometry": "torus"}, {}),
        ("pose free", {}, {"free": ["eta", "bias", "scale", "power", "geometry.radius"]}),
        ("pose given", {}, {"init": {"geometry.radius": 1.0}}),
        (
            "sphere, two interfaces, pose free",
            {"interfaces": 2, "model": "dielectric"},
            {"model": "dielectric", "free": ["eta", "exposure", "geometry.center", "geometry.radius"]},
        ),
        ("float32 scene under x64", {"dtype": jnp.float32}, {}),  # fitted in float32 (fitting.fit)
    ],
)
def test_kernel_fit_agrees_with_the_kernels_use(monkeypatch, case, scene_kw, fit_kw):
    """kernel_fit says what the fit does: whether fitting.normal's kernel terms serve its normal
    equations (a spy on _kernel_terms), and whether its worker compiles inside applied() (seen
    from the progress callback, which runs there). With one interface and a pose the kernel
    serves the terms, pose included, but that fit's options were not measured: it keeps JAX's
    defaults."""
    import diffenv
    import fitting
    from diffenv import kernel
    from fitting import normal

    if not kernel.active():
        pytest.skip("the fused kernel is not active here")
    # The test run's own flag leaves COMPILER_OPTIONS empty; the same value put in it changes no
    # program (the wrappers made at import pass none), and is_applied() then says where it would go.
    monkeypatch.setitem(compileopts.COMPILER_OPTIONS, EMITTERS, False)
    kw = dict(scene_kw)
    geometry = diffenv.Torus() if kw.pop("geometry", None) == "torus" else diffenv.Sphere()
    scene = _scene(geometry, **kw)
    model = fit_kw.get("model", "dispersion")
    params = diffenv.make_params(model, {"eta": [0.66, 0.67, 0.68]})
    target = np.asarray(diffenv.render(scene, params), np.float64)
    used, applied = [], set()
    real = normal._kernel_terms

    def spy(*a, **k):
        out = real(*a, **k)
        used.append(out is not None)
        return out

    monkeypatch.setattr(normal, "_kernel_terms", spy)
    fitting.fit(
        [scene],
        [target],
        strategy="local",
        max_steps=1,
        progress=lambda i, c: applied.add(compileopts.is_applied()),
        **{"model": model, **fit_kw},
    )
    names = [*fit_kw.get("free", ()), *fit_kw.get("init", {})]
    # A scene wholly in float32 is fitted in float32 (fitting.fit), where the rule then holds.
    with jax.enable_x64(False) if "dtype" in scene_kw else contextlib.nullcontext():
        want = fitting.solve.kernel_fit([scene], model, names)
    one_interface_pose = case in ("pose free", "pose given")
    assert want == (not one_interface_pose), case
    assert used and set(used) == {True}, case
    assert applied == {want}, case
    assert not compileopts.is_applied()
