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
one). Where the user's own ``XLA_FLAGS`` set ``--xla_cpu_use_fusion_emitters``, their value is
the option's (a value other than true/false/1/0 leaves the options empty, and XLA's own flag
parsing has the last word). A function the user jits (``equinox.filter_jit(diffenv.render)``)
compiles as JAX's defaults or the user's flags say. The option names the CPU backend's emitters
(no GPU was lent to test another backend with it).

JAX accepts ``compiler_options`` only on a top-level ``jax.jit``: staged into another
``jax.jit`` or ``jax.grad`` it raises. A :func:`filter_jit` function called inside another
transformation (where JAX's trace state is not clean) therefore runs through a plain
``equinox.filter_jit`` of the same function, which the outer program compiles with its own
options. Telling the two apart reads ``jax._src.core.trace_state_clean``, which is not public:
if a later JAX drops it, :data:`COMPILER_OPTIONS` is empty (JAX's defaults, never an error).
"""

from __future__ import annotations

import functools
import os
import re
from importlib.metadata import version
from typing import Any, Callable

import equinox as eqx

try:  # not public (see the module docstring); without it, no options
    from jax._src.core import trace_state_clean as _trace_state_clean
except ImportError:  # pragma: no cover - a JAX without it
    _trace_state_clean = None

__all__ = ["COMPILER_OPTIONS", "filter_jit", "in_transformation"]

_EMITTERS = "xla_cpu_use_fusion_emitters"
_BOOLS = {"true": True, "1": True, "false": False, "0": False}


def _options() -> dict[str, Any]:
    """:data:`COMPILER_OPTIONS` for this process's ``XLA_FLAGS`` and jaxlib (the module docstring)."""
    if _trace_state_clean is None:
        return {}
    try:
        jaxlib = version("jaxlib")
    except Exception:  # not installed as a distribution: JAX's defaults
        return {}
    if not jaxlib.startswith("0.10."):
        return {}
    given = re.findall(r"--" + _EMITTERS + r"(?:=(\S*))?(?:\s|$)", os.environ.get("XLA_FLAGS", ""))
    if not given:
        return {_EMITTERS: False}
    value = _BOOLS.get((given[-1] or "true").lower())  # the last one counts; a bare flag is true
    return {} if value is None else {_EMITTERS: value}


#: Passed as ``compiler_options`` to every top-level program diffenv jits itself (see the module docstring).
COMPILER_OPTIONS: dict[str, Any] = _options()


def in_transformation() -> bool:
    """Whether a JAX transformation is tracing in this thread now (a ``jax.jit`` called now would
    be staged into it); ``False`` where JAX does not say (no options are passed then)."""
    return _trace_state_clean is not None and not _trace_state_clean()


class _Jit:
    """``equinox.filter_jit(fn)`` with :data:`COMPILER_OPTIONS` at top level, without them inside
    another transformation (both made once, when wrapped)."""

    def __init__(self, fn: Callable):
        self._nested = eqx.filter_jit(fn)
        self._top = eqx.filter_jit(fn, compiler_options=dict(COMPILER_OPTIONS)) if COMPILER_OPTIONS else self._nested
        functools.update_wrapper(self, fn)

    def __call__(self, *args, **kwargs):
        return (self._nested if in_transformation() else self._top)(*args, **kwargs)

    def lower(self, *args, **kwargs):
        """``equinox.filter_jit``'s ``lower`` of the program a call now would run."""
        return (self._nested if in_transformation() else self._top).lower(*args, **kwargs)


def filter_jit(fn: Callable) -> Callable:
    """``equinox.filter_jit(fn)``, compiled with :data:`COMPILER_OPTIONS` where called at top level.

    Same calling convention as ``equinox.filter_jit``; inside another transformation (``jax.jit``,
    ``jax.grad``, ...) it is plain ``equinox.filter_jit(fn)``, so it may be called anywhere.
    """
    return _Jit(fn)
