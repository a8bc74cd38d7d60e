"""The command line's persistent compilation cache (diffenv_cli.cache): on by default, off on request."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from diffenv_cli import cache

ROOT = Path(__file__).resolve().parents[1]


def _render(tmp_path, cache_dir, *extra):
    env = {k: v for k, v in os.environ.items() if k not in ("DIFFENV_NO_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    env["DIFFENV_CACHE_DIR"] = str(cache_dir)
    out = tmp_path / f"x{len(list(tmp_path.glob('x*.png')))}.png"
    cmd = [sys.executable, "-m", "diffenv_cli", "render", str(ROOT / "examples" / "sphere.json"), "-o", str(out), "--size", "12x10", *extra]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert out.is_file()


def test_the_cli_fills_the_cache_folder_and_no_cache_keeps_it_empty(tmp_path):
    on, off = tmp_path / "on", tmp_path / "off"
    _render(tmp_path, on)
    assert any(p.is_file() for p in on.rglob("*")), "no compiled program was cached"
    _render(tmp_path, off, "--no-cache")
    assert not off.exists() or not any(off.rglob("*"))


@pytest.mark.parametrize("value,on", [("1", False), ("yes", False), ("0", True), ("", True)])
def test_the_environment_variable_turns_it_off(monkeypatch, tmp_path, value, on):
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("DIFFENV_NO_CACHE", value)
    monkeypatch.setenv("DIFFENV_CACHE_DIR", str(tmp_path / "c"))
    import jax

    from diffenv import exported

    before, before_exported = jax.config.jax_compilation_cache_dir, exported.folder()
    try:
        got = cache.enable()
        assert (got == tmp_path / "c") is on
        assert (tmp_path / "c").is_dir() is on
        assert exported.folder() == (tmp_path / "c" / cache.EXPORTED if on else None)
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
        exported.enable(before_exported)


def test_the_default_folder_is_under_the_user_cache(monkeypatch, tmp_path):
    monkeypatch.delenv("DIFFENV_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache.cache_dir() == tmp_path / "diffenv" / "jax"


def test_a_jax_cache_folder_the_user_set_is_used_and_no_cache_turns_it_off_too(tmp_path):
    """``JAX_COMPILATION_CACHE_DIR`` set by the user: the CLI's compiled programs go there, and
    ``--no-cache`` keeps it empty (JAX would otherwise read it at import)."""
    env = {k: v for k, v in os.environ.items() if k != "DIFFENV_NO_CACHE"}
    env |= {"DIFFENV_CACHE_DIR": str(tmp_path / "ours"), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
    scene = str(ROOT / "examples" / "sphere.json")
    for extra, user in (("--no-cache", tmp_path / "off"), (None, tmp_path / "on")):
        env["JAX_COMPILATION_CACHE_DIR"] = str(user)
        cmd = [sys.executable, "-m", "diffenv_cli", "render", scene, "-o", str(user.with_suffix(".png")), "--size", "12x10"]
        r = subprocess.run(cmd + ([extra] if extra else []), env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        filled = user.is_dir() and any(p.is_file() for p in user.rglob("*"))
        assert filled is (extra is None), f"{extra or 'cache on'}: {sorted(user.rglob('*')) if user.is_dir() else 'no folder'}"


def test_no_cache_called_from_python_closes_a_cache_jax_already_used(monkeypatch, tmp_path):
    """``main()`` from Python after JAX compiled with a persistent cache: ``--no-cache`` (here
    ``enable(no_cache=True)``) unsets the folder and resets JAX's cache, so a new program is not
    written there."""
    import jax
    import jax.numpy as jnp
    from jax.experimental.compilation_cache import compilation_cache as cc

    before = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    folder = tmp_path / "user"
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(folder))
    try:
        jax.config.update("jax_compilation_cache_dir", str(folder))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        cc.reset_cache()
        jax.jit(lambda x: x * 3.0 + 1.0)(jnp.arange(5.0)).block_until_ready()
        written = sorted(folder.rglob("*"))
        assert written, "the cache was not in use before --no-cache"
        assert cache.enable(no_cache=True) is None
        assert jax.config.jax_compilation_cache_dir is None and "JAX_COMPILATION_CACHE_DIR" not in os.environ
        jax.jit(lambda x: x * 5.0 - 2.0)(jnp.arange(7.0)).block_until_ready()
        assert sorted(folder.rglob("*")) == written
    finally:
        jax.config.update("jax_compilation_cache_dir", before[0])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])
        cc.reset_cache()


def test_the_cache_called_from_python_after_a_compile_takes_effect(monkeypatch, tmp_path):
    """``main()`` from Python after JAX compiled without a cache: ``enable()`` points JAX at the
    folder, and the next new program is written there (JAX opens its cache at the first compile
    with a folder set; closing one, as ``--no-cache`` does, needs the reset of the test above)."""
    import jax
    import jax.numpy as jnp
    from jax.experimental.compilation_cache import compilation_cache as cc

    from diffenv import exported

    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.delenv("DIFFENV_NO_CACHE", raising=False)
    monkeypatch.setenv("DIFFENV_CACHE_DIR", str(tmp_path / "c"))
    before = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs, exported.folder())
    try:
        jax.jit(lambda x: x * 7.0 + 3.0)(jnp.arange(4.0)).block_until_ready()  # JAX has compiled, no cache
        assert cache.enable() == tmp_path / "c"
        jax.jit(lambda x: x * 11.0 - 5.0)(jnp.arange(6.0)).block_until_ready()
        assert [p for p in (tmp_path / "c").iterdir() if p.is_file()], "nothing was cached after enable()"
    finally:
        jax.config.update("jax_compilation_cache_dir", before[0])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])
        exported.enable(before[2])
        cc.reset_cache()
