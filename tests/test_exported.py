"""diffenv.exported: programs kept across processes, keyed safely, and the same results as equinox.filter_jit.

A "later process" is simulated by a fresh wrapper of the same function (its in-process memo
empty), which must load the files the first one wrote; the command-line test at the end runs two
real processes.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffenv import exported, exportkey

ROOT = Path(__file__).resolve().parents[1]
TRACES = {"n": 0}


class Box(eqx.Module):
    """An output with a static field (equinox keeps its ``Missing`` marker in the tree's data)."""

    value: jax.Array
    label: str = eqx.field(static=True)


def _poly(x, coeffs, power, label):
    """Counts its traces; ``power`` (an int) and ``label`` (a str) are static."""
    TRACES["n"] += 1
    y = sum(c * x**k for k, c in enumerate(coeffs)) ** power
    return Box(y, label), {"sum": jnp.sum(y), "note": label.upper(), "k": power}


@pytest.fixture
def folder(tmp_path, monkeypatch):
    """An enabled folder; this test module counts as one of the hashed packages (its functions are cached)."""
    monkeypatch.setattr(exportkey, "PACKAGES", (*exportkey.PACKAGES, __name__.partition(".")[0]))
    prev = exported.folder()
    assert exported.enable(tmp_path / "exp") == tmp_path / "exp"
    yield tmp_path / "exp"
    exported.enable(prev)


def _args(n=5):
    x = jnp.linspace(-1.0, 1.0, n)
    return x, list(jnp.array([0.5, -2.0, 1.5]))  # strongly typed (a weakly typed output is not cached)


def _same(a, b):
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb
    for u, v in zip(la, lb, strict=True):
        if eqx.is_array(u):
            np.testing.assert_array_equal(np.asarray(u), np.asarray(v))  # the same program: bit for bit
        else:
            assert u == v


def test_a_later_process_loads_the_program_without_tracing_and_gets_the_same_result(folder):
    x, c = _args()
    ref = eqx.filter_jit(_poly)(x, c, 3, "abc")
    TRACES["n"] = 0
    first = exported.filter_jit(_poly)(x, c, 3, "abc")
    assert TRACES["n"] == 1
    assert sorted(p.suffix for p in folder.iterdir()) == [".jaxexport", ".out"]
    later = exported.filter_jit(_poly)
    got = later(x, c, 3, "abc")
    got2 = later(x + 1.0, c, 3, "abc")  # new values, same structure: the same program
    assert TRACES["n"] == 1, "the later wrapper traced the function"
    _same(first, ref)
    _same(got, ref)
    _same(got2, eqx.filter_jit(_poly)(x + 1.0, c, 3, "abc"))
    assert isinstance(got[0], Box) and got[0].label == "abc" and got[1]["note"] == "ABC"


def test_the_key_separates_static_values_shapes_and_dtypes(folder):
    x, c = _args()
    f = exported.filter_jit(_poly)
    calls = [(x, c, 3, "abc"), (x, c, 2, "abc"), (x, c, 3, "abd"), (jnp.linspace(0, 1, 7), c, 3, "abc"), (x, c[:2], 3, "abc")]
    calls.append((x.astype(jnp.int32), c, 3, "abc"))
    for args in calls:
        _same(f(*args), eqx.filter_jit(_poly)(*args))
    assert len(list(folder.glob("*.jaxexport"))) == len(calls)


def _apply(x, f):
    return f(x)


def test_a_value_without_an_exact_text_form_runs_uncached(folder):
    x, c = _args()
    scale = 2.0
    fn = exported.filter_jit(_apply)
    got = fn(x, lambda v: scale * v)  # a closure: no exact text form
    np.testing.assert_array_equal(np.asarray(got), 2.0 * np.asarray(x))
    assert not list(folder.iterdir())


def test_only_module_level_functions_of_the_hashed_packages_are_cached(folder, monkeypatch):
    factor = 3.0
    for fn in (lambda x: 2 * x, lambda x: factor * x, functools.partial(_poly, power=1, label="p")):
        assert not isinstance(exported.filter_jit(fn), exported._ExportedJit)
    assert isinstance(exported.filter_jit(_poly), exported._ExportedJit)
    monkeypatch.setattr(exportkey, "PACKAGES", ("diffenv",))  # a user's module: its source is not hashed
    assert not isinstance(exported.filter_jit(_poly), exported._ExportedJit)
    # Two lambdas used to share a key (same module and name): now each is plain filter_jit.
    np.testing.assert_array_equal(np.asarray(exported.filter_jit(lambda x: 3 * x)(jnp.arange(3.0))), [0.0, 3.0, 6.0])


def test_the_key_holds_jax_options_and_equinox_switches(folder, monkeypatch):
    x, c = _args()
    leaves, td = jax.tree.flatten(((x, c, 3, "abc"), {}))
    base = exportkey.key("k", td, leaves)
    monkeypatch.setenv("EQX_ON_ERROR", "nan")
    assert exportkey.key("k", td, leaves) != base
    monkeypatch.delenv("EQX_ON_ERROR")
    with jax.numpy_rank_promotion("warn"):
        assert exportkey.key("k", td, leaves) != base
    assert exportkey.key("k", td, leaves) == base


@dataclasses.dataclass
class _Unhashable:
    k: int


def _scaled(x, cfg):
    return x * cfg.k


def test_an_unhashable_static_argument_fails_as_with_equinox(folder):
    with pytest.raises(Exception) as plain:
        eqx.filter_jit(_scaled)(jnp.ones(2), _Unhashable(2))
    with pytest.raises(type(plain.value)):
        exported.filter_jit(_scaled)(jnp.ones(2), _Unhashable(2))


def _inner(x):
    return x + 1.0


def _outer(x):
    return exported.filter_jit(_inner)(np.ones(2)) * x  # an exported call while this one is exported


def test_an_exported_function_may_call_another(folder):
    np.testing.assert_array_equal(np.asarray(exported.filter_jit(_outer)(jnp.full(2, 3.0))), [6.0, 6.0])


def _weak(x):
    return x * 2, jnp.asarray(1.5)  # the second output is weakly typed


def test_a_weakly_typed_output_is_not_cached(folder):
    ref = eqx.filter_jit(_weak)(jnp.ones(2))
    got = exported.filter_jit(_weak)(jnp.ones(2))
    assert ref[1].weak_type and got[1].weak_type
    assert [p.suffix for p in folder.iterdir()] == [".none"]


def _keyed(key, x):
    return jax.random.normal(key, x.shape) + x


def test_a_prng_key_argument_runs(folder):
    key = jax.random.key(0)
    np.testing.assert_array_equal(np.asarray(exported.filter_jit(_keyed)(key, jnp.zeros(3))), np.asarray(_keyed(key, jnp.zeros(3))))


def test_a_damaged_program_file_is_a_miss(folder):
    x, c = _args()
    exported.filter_jit(_poly)(x, c, 3, "abc")
    (blob,) = folder.glob("*.jaxexport")
    data = bytearray(blob.read_bytes())
    data[-1] ^= 1
    blob.write_bytes(bytes(data))
    TRACES["n"] = 0
    got = exported.filter_jit(_poly)(x, c, 3, "abc")
    assert TRACES["n"] == 1  # its recorded SHA-256 no longer matched: exported again
    _same(got, eqx.filter_jit(_poly)(x, c, 3, "abc"))


def test_an_unreadable_file_is_a_miss(folder):
    x, c = _args()
    exported.filter_jit(_poly)(x, c, 3, "abc")
    for p in folder.iterdir():
        p.write_bytes(b"not a program")
    TRACES["n"] = 0
    got = exported.filter_jit(_poly)(x, c, 3, "abc")
    assert TRACES["n"] == 1  # exported again ...
    _same(got, eqx.filter_jit(_poly)(x, c, 3, "abc"))
    TRACES["n"] = 0
    exported.filter_jit(_poly)(x, c, 3, "abc")
    assert TRACES["n"] == 0  # ... and rewritten


def test_off_by_default_and_inside_transformations_it_is_filter_jit(folder):
    x, c = _args()
    exported.enable(None)
    _same(exported.filter_jit(_poly)(x, c, 3, "abc"), eqx.filter_jit(_poly)(x, c, 3, "abc"))
    exported.enable(folder)

    def loss(v):
        return exported.filter_jit(_poly)(v, c, 2, "g")[1]["sum"]

    g = jax.grad(loss)(x)
    np.testing.assert_allclose(np.asarray(g), np.asarray(jax.grad(lambda v: eqx.filter_jit(_poly)(v, c, 2, "g")[1]["sum"])(x)))
    assert not list(folder.iterdir())  # under grad the arguments are tracers: not exported


def _with_callback(x):
    TRACES["n"] += 1
    jax.debug.callback(lambda v: None, x)
    return x * 2


def test_a_program_that_cannot_be_exported_runs_and_is_recorded(folder):
    TRACES["n"] = 0
    got = exported.filter_jit(_with_callback)(jnp.arange(3.0))
    np.testing.assert_array_equal(np.asarray(got), [0.0, 2.0, 4.0])
    assert [p.suffix for p in folder.iterdir()] == [".none"]
    assert TRACES["n"] == 2  # the failed export's trace, then equinox's
    TRACES["n"] = 0
    exported.filter_jit(_with_callback)(jnp.arange(3.0))
    assert TRACES["n"] <= 1  # the record is read: no export's trace (equinox's own in-process cache may serve the rest)


@dataclasses.dataclass(frozen=True)
class _Config:
    name: str
    sizes: dict


def test_canonical_forms_are_exact(monkeypatch):
    canon = exportkey.canon
    with pytest.raises(exportkey.Uncacheable):  # a dataclass of a package whose source is not hashed
        canon(_Config("a", {}))
    monkeypatch.setattr(exportkey, "PACKAGES", (*exportkey.PACKAGES, __name__.partition(".")[0]))
    assert canon(frozenset({"a"})) == ("frozenset", (("str", "'a'"),))
    assert canon({"x": 1, "y": 2}) != canon({"y": 2, "x": 1})  # insertion order kept: a traced loop may follow it
    distinct = [1, 1.0, True, "1", (1,), [1], np.int64(1), np.float32(1), np.array([1]), np.array([1.0]), None, "None"]
    forms = [canon(v) for v in distinct]
    assert len(set(map(repr, forms))) == len(distinct)
    assert canon(0.1 + 0.2) != canon(0.3)  # floats by their exact repr
    assert canon(_Config("a", {"k": (1, 2)})) != canon(_Config("a", {"k": (1, 3)}))
    assert canon(np.add) == ("name", "numpy:add")

    class Sub(int):
        pass

    # a lambda, a default repr, a large array, a set whose order follows the hash seed, a subclass
    for bad in (lambda: 0, object(), np.zeros(1 << 18), frozenset({"a", "b"}), Sub(1), np.ma.masked_array([1.0])):
        with pytest.raises(exportkey.Uncacheable):
            canon(bad)


def _render(tmp_path, cache_dir, name):
    env = {k: v for k, v in os.environ.items() if k not in ("DIFFENV_NO_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    env.update(DIFFENV_CACHE_DIR=str(cache_dir), JAX_LOG_COMPILES="1")
    out = tmp_path / name
    cmd = [sys.executable, "-m", "diffenv_cli", "render", str(ROOT / "examples" / "sphere.json"), "-o", str(out), "--size", "12x10"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return np.load(out), r.stderr


def test_the_command_line_keeps_its_render_program_for_the_next_process(tmp_path):
    first, log1 = _render(tmp_path, tmp_path / "cache", "a.npy")
    assert list((tmp_path / "cache" / "exported").glob("*.jaxexport"))
    second, log2 = _render(tmp_path, tmp_path / "cache", "b.npy")
    np.testing.assert_array_equal(first, second)
    assert "tracing render for jit" in log1
    assert "tracing render for jit" not in log2


def test_a_program_whose_first_call_fails_runs_uncached_from_then_on(folder, monkeypatch):
    x, c = _args()
    exported.filter_jit(_poly)(x, c, 3, "abc")
    later = exported.filter_jit(_poly)

    def broken(self, exp):
        def call(*dyn):
            raise ValueError("refused")

        return call

    monkeypatch.setattr(exported._ExportedJit, "_jit_call", broken)
    _same(later(x, c, 3, "abc"), eqx.filter_jit(_poly)(x, c, 3, "abc"))
    assert list(later._programs.values()) == [None]


def test_with_several_devices_it_is_filter_jit(tmp_path):
    code = (
        "import jax, jax.numpy as jnp, sys\n"
        "import diffenv\n"
        "from diffenv import exported\n"
        "exported.enable(sys.argv[1])\n"
        "print(jax.device_count(), float(exported.filter_jit(diffenv.safe_sqrt)(jnp.full(3, 4.0)).sum()))\n"
    )
    flags = os.environ.get("XLA_FLAGS", "")
    for devices, files in ((2, False), (1, True)):  # the one-device run shows the function is cacheable
        env = {**os.environ, "XLA_FLAGS": flags + f" --xla_force_host_platform_device_count={devices}"}
        out = tmp_path / f"exp{devices}"
        r = subprocess.run([sys.executable, "-c", code, str(out)], env=env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert r.stdout.split() == [str(devices), "6.0"]
        assert bool(list(out.iterdir())) is files
