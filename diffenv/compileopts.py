"""The XLA options diffenv compiles its own programs with, where it knows they pay.

jaxlib 0.10's CPU backend has two fusion emitters. Its default, the newer one, compiles the fits'
programs more slowly, and where the fused kernel does the per-pixel work (the programs around it
are small) runs them more slowly too; where the pure-JAX reference does the per-pixel work at
scale, the older one can run slower. Measured on the 2-core machine on 2026-12-24:

* the 6-parameter dispersion fit of ``benchmarks/scipy_compare.py`` (2 views of 96², float64,
  kernel path; ``benchmarks/compile_options.py``): first call 2.37 s -> 1.88 s, of which XLA's
  compilation 1.45 s -> 0.94 s, and its steady call 168 ms -> 145 ms with the older emitters;
* the torus's geometry pass at 256² (float32, pure JAX; same script): 1.68 s -> 1.15 s the first
  call, 63.7 ms -> 13.7 ms steady;
* the photo-like fit of ``benchmarks/physical_fits.py --only sphere_photo --fit "pose free"``
  (the dielectric's two interfaces with the pose free, 2 views of 96² at 16 spp), while the
  pure-JAX reference computed every Jacobian: 141-143 s with the default emitters, 186-193 s with
  the older ones (at 4 spp the older ones were 7% faster). Since the kernel computes its pose's
  columns too (:func:`diffenv.kernel.pose_tangents`): 49.1 s with the older ones, 54.0 s without
  (ad-hoc, a slow hour).

So :data:`COMPILER_OPTIONS` (the older emitters) is applied only inside :func:`applied`, and
:func:`fitting.fit` applies it where the fused kernel does the fit's per-pixel work
(:func:`fitting.solve.kernel_fit`: a model and filter the kernel covers, every float array in
the fit's float type, no lights, and a sphere or no geometry, or a torus or plane with one
interface; a pose only with two interfaces through a sphere, as measured); the command line's fitted renders after such a
fit too; everywhere else diffenv's programs compile with JAX's defaults. Only on the jaxlib
versions this was measured on (a newer jaxlib may not know the option: XLA refuses an unknown
one). Where the user's own ``XLA_FLAGS`` set ``--xla_cpu_use_fusion_emitters`` (whatever its
value), the options are empty: that flag chooses the emitters of every program already, and the
same value passed again per program would only keep a second copy of each program apart in
JAX's caches. ``XLA_FLAGS`` is read once, when this module is imported. A function the user jits (``equinox.filter_jit(diffenv.render)``)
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

import contextlib
import contextvars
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

__all__ = ["COMPILER_OPTIONS", "applied", "filter_jit", "in_transformation", "is_applied"]

_EMITTERS = "xla_cpu_use_fusion_emitters"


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
    if re.search(r"--" + _EMITTERS + r"(?:=\S*)?(?:\s|$)", os.environ.get("XLA_FLAGS", "")):
        return {}  # the user's flag chooses the emitters of every program already
    return {_EMITTERS: False}


#: Passed as ``compiler_options`` to the top-level programs diffenv jits itself inside
#: :func:`applied` (see the module docstring).
COMPILER_OPTIONS: dict[str, Any] = _options()

_APPLIED: contextvars.ContextVar[bool] = contextvars.ContextVar("diffenv_compile_options_applied", default=False)


@contextlib.contextmanager
def applied(on: bool = True):
    """Within this block, :func:`filter_jit` functions called at top level compile with
    :data:`COMPILER_OPTIONS` (``on``), or with JAX's defaults (``on=False``, as outside any block).

    A context variable: it holds in this thread, and in a thread that runs in a copy of this
    context (:func:`fitting.progress.interruptible` runs its worker so); blocks nest.
    """
    token = _APPLIED.set(bool(on))
    try:
        yield
    finally:
        _APPLIED.reset(token)


def is_applied() -> bool:
    """Whether a top-level :func:`filter_jit` call now passes :data:`COMPILER_OPTIONS` (non-empty)."""
    return _APPLIED.get() and bool(COMPILER_OPTIONS) and not in_transformation()


def in_transformation() -> bool:
    """Whether a JAX transformation is tracing in this thread now (a ``jax.jit`` called now would
    be staged into it); ``False`` where JAX does not say (no options are passed then)."""
    return _trace_state_clean is not None and not _trace_state_clean()


class _Jit:
    """``equinox.filter_jit(fn)``, with :data:`COMPILER_OPTIONS` where :func:`is_applied` (both
    made once, when wrapped: each keeps its own compiled programs)."""

    def __init__(self, fn: Callable):
        self._nested = eqx.filter_jit(fn)
        self._top = eqx.filter_jit(fn, compiler_options=dict(COMPILER_OPTIONS)) if COMPILER_OPTIONS else self._nested
        functools.update_wrapper(self, fn)

    def __get__(self, instance, owner=None):  # as a method: the instance is the first argument, as in equinox
        return self if instance is None else functools.partial(self, instance)

    def __call__(self, *args, **kwargs):
        return (self._top if is_applied() else self._nested)(*args, **kwargs)


def filter_jit(fn: Callable) -> Callable:
    """``equinox.filter_jit(fn)``, compiled with :data:`COMPILER_OPTIONS` where :func:`is_applied`.

    Same calling convention as ``equinox.filter_jit``; outside :func:`applied`, and inside another
    transformation (``jax.jit``, ``jax.grad``, ...), it is plain ``equinox.filter_jit(fn)``, so it
    may be called anywhere.
    """
    return _Jit(fn)
