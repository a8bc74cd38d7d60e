"""The one timing loop of the benchmarks: the first call (compilation) apart from the steady state.

Every benchmark times through :func:`time_calls` (several functions, round-robin) or
:func:`time_call` (one); a series of distinct calls (one fit per random start, say) times each
with :func:`timed` and summarises them with :meth:`Timing.of_series`. All of them synchronise
each call with ``sync`` (default :func:`block`, ``jax.block_until_ready``) before stopping the
clock: JAX dispatches asynchronously, so an unsynchronised clock measures the dispatch only.

Also here: :func:`peak_mib` (XLA's compiled memory analysis), :func:`peak_rss_mib` (the
process's peak resident memory) and :func:`machine_note` (what the timings depend on).
"""

from __future__ import annotations

import dataclasses
import math
import os
import resource
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax

__all__ = ["Timing", "block", "machine_note", "peak_mib", "peak_rss_mib", "time_call", "time_calls", "timed"]


def block(x):
    """``jax.block_until_ready(x)``: wait for every JAX array in the pytree ``x``; returns ``x``.

    Leaves that are not JAX arrays (numpy arrays, Python objects) pass through untouched, so it
    is a safe default for functions that return anything.
    """
    return jax.block_until_ready(x)


def timed(fn: Callable, *args, sync: Callable = block, **kwargs) -> tuple[Any, float]:
    """Call ``fn(*args, **kwargs)`` once, synchronised: ``(its output, wall seconds)``.

    ``sync(output)`` runs inside the measured interval (see the module docstring).
    """
    t = time.perf_counter()
    out = fn(*args, **kwargs)
    sync(out)
    return out, time.perf_counter() - t


@dataclasses.dataclass(frozen=True)
class Timing:
    """The wall times of one function: its first call apart from the steady-state repeats.

    Attributes:
        first_s: the first call, seconds (for a fresh ``jax.jit`` function: trace, compile and one
            run; for anything else, whatever its first call costs).
        times_s: the steady-state calls after it, seconds, in call order (may be empty).
        result: the first call's output (not compared, not shown).

    The statistics (:attr:`median_s`, :attr:`min_s`, :attr:`max_s`, :attr:`q1_s`,
    :attr:`q3_s`, :attr:`spread_s`) are over ``times_s`` and NaN when it is empty; the
    quartiles are the inclusive ones, all three equal to the one time when there is one.
    """

    first_s: float
    times_s: tuple[float, ...] = ()
    result: Any = dataclasses.field(default=None, repr=False, compare=False)

    @classmethod
    def of_series(cls, times: Sequence[float], result: Any = None) -> "Timing":
        """The first of ``times`` (with compilation) apart from the rest (the steady state).

        For a series of calls on distinct inputs, each timed with :func:`timed`. Raises
        ``ValueError`` when ``times`` is empty.
        """
        if not len(times):
            raise ValueError("no times: a series needs at least its first call")
        return cls(float(times[0]), tuple(float(t) for t in times[1:]), result)

    def _quartiles(self) -> list[float]:
        if not self.times_s:
            return [math.nan] * 3
        if len(self.times_s) == 1:
            return [self.times_s[0]] * 3
        return statistics.quantiles(self.times_s, n=4, method="inclusive")

    @property
    def median_s(self) -> float:
        return statistics.median(self.times_s) if self.times_s else math.nan

    @property
    def min_s(self) -> float:
        return min(self.times_s) if self.times_s else math.nan

    @property
    def max_s(self) -> float:
        return max(self.times_s) if self.times_s else math.nan

    @property
    def q1_s(self) -> float:
        return self._quartiles()[0]

    @property
    def q3_s(self) -> float:
        return self._quartiles()[2]

    @property
    def spread_s(self) -> float:
        """``max_s - min_s`` (0 for one repeat, NaN for none)."""
        return self.max_s - self.min_s

    def stats(self) -> dict:
        """The steady state as a JSON-ready dict: ``median_s min_s max_s q1_s q3_s times_s``."""
        return {
            "median_s": self.median_s,
            "min_s": self.min_s,
            "max_s": self.max_s,
            "q1_s": self.q1_s,
            "q3_s": self.q3_s,
            "times_s": list(self.times_s),
        }


def time_calls(fns: Mapping[str, Callable[[], Any]], repeats: int, *, sync: Callable = block, settle: int = 0) -> dict[str, Timing]:
    """Time zero-argument functions: each one's first call, then ``repeats`` round-robin rounds.

    The first calls run one after the other in ``fns``' order (compilation apart from the
    steady state); then every round calls each function once, so that load from other work on the
    machine slows every function alike. Round ``r`` starts at function ``r mod n`` of the ``n``
    (a rotation of ``fns``' order), so that no function always follows the same one: a call
    pays for what the one before left in the caches and thread pools (a Mitsuba render, say). Each call is synchronised with
    ``sync`` (see the module docstring). Returns ``{name: Timing}`` in ``fns``' order, each with
    ``repeats`` steady times and its first call's output as ``result``. With ``settle`` > 0, each
    timed call comes after that many untimed calls of the same function: the steady state of each
    one, not what the one before left behind (Dr.Jit's threads spin for a while after a Mitsuba
    render and slowed whatever ran next by up to half).

    Raises:
        ValueError: ``repeats`` or ``settle`` is negative.
    """
    if repeats < 0:
        raise ValueError(f"repeats must be >= 0, got {repeats}")
    if settle < 0:
        raise ValueError(f"settle must be >= 0, got {settle}")
    first = {k: timed(fn, sync=sync) for k, fn in fns.items()}
    times: dict[str, list[float]] = {k: [] for k in fns}
    items = list(fns.items())
    for r in range(repeats):
        start = r % len(items) if items else 0
        for k, fn in items[start:] + items[:start]:
            for _ in range(settle):
                sync(fn())
            times[k].append(timed(fn, sync=sync)[1])
    return {k: Timing(first[k][1], tuple(times[k]), first[k][0]) for k in fns}


def time_call(fn: Callable, *args, repeats: int, sync: Callable = block, **kwargs) -> Timing:
    """Time ``fn(*args, **kwargs)``: the first call apart from ``repeats`` steady-state calls.

    The single-function case of :func:`time_calls` (keyword arguments other than ``repeats``
    and ``sync`` go to ``fn``).
    """
    return time_calls({"fn": lambda: fn(*args, **kwargs)}, repeats, sync=sync)["fn"]


def peak_mib(fn, *args) -> float | None:
    """Temporary + output buffer bytes of a jitted ``fn``'s compiled executable for ``args``, in MiB.

    ``fn`` is a ``jax.jit`` or ``equinox.filter_jit`` function; call it after its first call, so
    that ``lower().compile()`` hits the compilation cache. ``None`` when unknown (a backend
    without memory analysis, or an API change).
    """
    try:
        c = fn.lower(*args).compile()
        ma = getattr(c, "compiled", c).memory_analysis()
        return (ma.temp_size_in_bytes + ma.output_size_in_bytes) / 2**20
    except Exception:  # no memory analysis here: report unknown rather than fail the benchmark
        return None


def peak_rss_mib() -> float:
    """This process's peak resident memory so far (``ru_maxrss``), in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def machine_note() -> str:
    """One line: JAX version and backend, CPU count and load (timings depend on all of them)."""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs, load average {load:.2f}"
