"""The XLA options diffenv compiles its own programs with (the fits', the command line's).

jaxlib 0.10's CPU backend has two fusion emitters. Its default, the newer one, compiles diffenv's
programs more slowly and, for the pure-JAX geometry, runs them more slowly too. Measured on the
2-core machine on 2026-12-24 (``benchmarks/compile_options.py`` prints the table):

* the 6-parameter dispersion fit of ``benchmarks/scipy_compare.py`` (2 views of 96², float64,
  a procedural map): its first call 2.37 s -> 1.88 s, of which XLA's compilation 1.45 s ->
  0.94 s, and its steady call 168 ms -> 145 ms;
* the torus' geometry pass at 256² (float32): 1.68 s -> 1.15 s the first call, 63.7 ms ->
  13.7 ms steady; the sphere's 0.35 s -> 0.21 s, 0.9 ms -> 0.8 ms.

So :data:`COMPILER_OPTIONS` turns the older emitters on for the programs diffenv jits itself
(:func:`filter_jit`, and through it :func:`diffenv.exported.filter_jit`), only on the jaxlib
versions this was measured on (a newer jaxlib may not know the option: XLA refuses an unknown
one) and only where the user's own ``XLA_FLAGS`` do not choose the emitters already. A
function the user jits (``equinox.filter_jit(diffenv.render)``) compiles as JAX's defaults or
the user's flags say. The option names the CPU backend's emitters (no GPU was lent to test
another backend with it).
"""

from __future__ import annotations

import os
from importlib.metadata import version
from typing import Any, Callable

import equinox as eqx

__all__ = ["COMPILER_OPTIONS", "filter_jit"]

_EMITTERS = "xla_cpu_use_fusion_emitters"


def _options() -> dict[str, Any]:
    if _EMITTERS in os.environ.get("XLA_FLAGS", ""):  # the user's choice
        return {}
    try:
        jaxlib = version("jaxlib")
    except Exception:  # not installed as a distribution: JAX's defaults
        return {}
    return {_EMITTERS: False} if jaxlib.startswith("0.10.") else {}


#: Passed as ``compiler_options`` to every program diffenv jits itself (see the module docstring).
COMPILER_OPTIONS: dict[str, Any] = _options()


def filter_jit(fn: Callable) -> Callable:
    """``equinox.filter_jit(fn)`` compiled with :data:`COMPILER_OPTIONS`."""
    return eqx.filter_jit(fn, compiler_options=COMPILER_OPTIONS)
