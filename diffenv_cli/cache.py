"""The command line's persistent compilation cache: JAX's, kept in the user's cache folder.

The first ``diffenv fit`` or ``diffenv render`` of a scene spends most of its time compiling
XLA programs; with the cache, a later run of the same shapes loads them instead. The folder is
``$DIFFENV_CACHE_DIR``, else ``$XDG_CACHE_HOME/diffenv/jax``, else ``~/.cache/diffenv/jax``.
``--no-cache`` on any subcommand, or ``DIFFENV_NO_CACHE=1``, turns it off, a
``JAX_COMPILATION_CACHE_DIR`` the user set included (for the rest of the process, when ``main()``
is called from Python); when the cache is on, a ``JAX_COMPILATION_CACHE_DIR`` the user set already
is used as it is, with JAX's own thresholds (``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS``). The
library never turns the cache on by itself: this is the command line's choice.

Beside it, in ``FOLDER/exported``, the command line keeps the exported programs of
:mod:`diffenv.exported` (the fit's large programs, stored before tracing, so that a warm run
neither traces nor lowers them); the same switches turn both off.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["ENV_DIR", "ENV_OFF", "EXPORTED", "cache_dir", "enable"]

ENV_OFF = "DIFFENV_NO_CACHE"
ENV_DIR = "DIFFENV_CACHE_DIR"
EXPORTED = "exported"  # the subfolder of diffenv.exported's programs
# Programs that compile faster than this get no file. JAX's default, 1 s, leaves out most of a
# small fit's programs (0.1-3 s each); 0 keeps the thirty-odd small ones too (10-70 ms each to
# compile, a few ms to load): the warm README fit took 2.7-2.9 s with 0 against 3.5-3.8 s with
# 0.1 (diffenv.exported on, 2026-12-17), for about 30 more files of a few kB.
MIN_COMPILE_SECONDS = 0.0


def cache_dir() -> Path:
    """The cache folder (not created here)."""
    if os.environ.get(ENV_DIR):
        return Path(os.environ[ENV_DIR])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "diffenv" / "jax"


def _off() -> bool:
    return os.environ.get(ENV_OFF, "").strip().lower() not in ("", "0", "false", "no")


def enable(no_cache: bool = False) -> Path | None:
    """Point JAX's persistent compilation cache at :func:`cache_dir`; returns the folder, or ``None`` when off.

    Call it before JAX compiles anything. A folder that cannot be created leaves the cache off
    (the command still runs, only without the cache).
    """
    if no_cache or _off():
        _jax_cache_off()
        _exported(None)
        return None
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        _exported(cache_dir() / EXPORTED)
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    folder = cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        _exported(None)
        return None
    settings = {
        "jax_compilation_cache_dir": str(folder),
        "jax_persistent_cache_min_compile_time_secs": MIN_COMPILE_SECONDS,
        "jax_persistent_cache_min_entry_size_bytes": 0,
    }
    if "jax" in sys.modules:  # imported already (e.g. main() called from Python): set it directly
        import jax

        for k, v in settings.items():
            jax.config.update(k, v)
    else:  # read by JAX when the command imports it (below)
        for k, v in settings.items():
            os.environ[k.upper()] = str(v)
    _exported(folder / EXPORTED)
    return folder


def _jax_cache_off() -> None:
    """No persistent cache for the rest of this process, not even one that
    ``JAX_COMPILATION_CACHE_DIR`` names: JAX reads it at import, so it is dropped from the
    environment; when JAX is imported already, its folder is unset and JAX's cache state reset
    (a cache JAX opened at an earlier compile would otherwise stay in use)."""
    os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
    if "jax" in sys.modules:
        import jax
        from jax.experimental.compilation_cache import compilation_cache

        if jax.config.jax_compilation_cache_dir is not None:
            jax.config.update("jax_compilation_cache_dir", None)
            compilation_cache.reset_cache()


def _exported(path: Path | None) -> None:
    """Point (or not) :mod:`diffenv.exported` at ``path``; imports JAX, so call it after the settings above.

    Turning it off does not import it (``--no-cache`` costs no import): never enabled, it is off.
    """
    if path is None and "diffenv.exported" not in sys.modules:
        return
    from diffenv import exported

    exported.enable(path)
