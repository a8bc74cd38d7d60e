"""Progress and interruption of a running fit: the cost recorder, Ctrl-C handling, and the quiet stop.

Jitted solves report every residual evaluation through ``jax.debug.callback(record, cost, z)``.
:func:`record` is one fixed module-level function (so a compiled solve is reused across fits) that
forwards to the :class:`Recorder` of the fit in progress, set by :func:`recording`.

Ctrl-C: :func:`interruptible` runs the solve in a worker thread so that the main thread can take
the Ctrl-C while XLA computes (a SIGINT handler that sets a flag while the main thread waits, and
``KeyboardInterrupt`` as well); it then marks the recorder stopped, and the next
residual evaluation raises :class:`Stopped` inside the callback, which aborts the XLA computation
and ends the worker. jax logs a failed callback with a traceback; while a fit runs,
:func:`recording` installs a logging filter that drops that log record when the failure is our
own stop request (and only then). A progress callback that raises ``KeyboardInterrupt`` stops
the fit the same way (the recorder turns it into :class:`Stopped`).

What an interrupted fit keeps: every stage offers its best parameter set to the recorder (a
scan's best grid point, :meth:`Recorder.offer`; a local solve's best evaluated point, kept when
the next solve begins), and :func:`fitting.single.fit_one` re-evaluates them on the whole problem
and keeps the lowest (the stages' own costs are not comparable: the scans run downsampled).
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
import math
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

import jax
import numpy as np

from .params import ParamSpace, ordered_eta_theta, theta_at

__all__ = ["Recorder", "Stopped", "interruptible", "record", "recording"]

# The logger jax reports a failed jax.debug.callback on (a name, not an import of jax's internals).
_JAX_CALLBACK_LOGGER = "jax._src.debugging"


class Stopped(Exception):
    """Raised inside the residual callback after an interrupt, to end the worker's computation."""


class Recorder:
    """Collects the cost of every residual evaluation (through :func:`record`), and the best
    parameter set each stage of the fit has reached (for an interrupted fit to keep).

    Attributes:
        space: the parameter space of the fit (the final, joint solve).
        progress: ``callable(evaluation, cost)`` called after each evaluation, or ``None``. A
            ``KeyboardInterrupt`` raised by it stops the fit as Ctrl-C does.
        history: the cost of every evaluation, in order.
        best: ``(cost, z)``: the lowest finite cost of the local solve now running and its
            unconstrained point (``(inf, None)`` before its first finite evaluation).
        stage: the space the solve now running works in (stages of the global strategy solve
            over different spaces); ``label`` names it.
        candidates: ``(label, theta)`` per finished stage: its best parameter set as natural
            parameters of ``space`` (a scan's best grid point, a solve's best evaluated point).
        stopped: set on interrupt; the next evaluation then raises :class:`Stopped`.
    """

    def __init__(self, space: ParamSpace, progress: Callable[[int, float], Any] | None):
        self.space = space
        self.progress = progress
        self.history: list[float] = []
        self.best: tuple[float, Any] = (math.inf, None)
        # Stages solve over different spaces (the Fresnel sub-solve at a fixed eta): each best
        # point is kept with its space, so an interrupt in any stage can return it.
        self.stage = space
        self.label = "local solve"
        self.candidates: list[tuple[str, dict]] = []
        # Set on interrupt; the next evaluation then raises inside the callback, which aborts the
        # XLA computation so the worker thread ends (a worker left running in XLA aborted the
        # process at exit, and kept recording into later fits).
        self.stopped = False
        self.lock = threading.Lock()

    def __call__(self, cost, z) -> None:
        if self.stopped:
            raise Stopped("fit interrupted")
        cost = float(cost)
        with self.lock:
            self.history.append(cost)
            if math.isfinite(cost) and cost < self.best[0]:
                self.best = (cost, jax.tree_util.tree_map(np.asarray, z))
        if self.progress is not None:
            try:
                self.progress(len(self.history), cost)
            except KeyboardInterrupt:
                # A progress callback may stop the fit (a GUI's stop button, a test): as Ctrl-C.
                self.stopped = True
                raise Stopped("fit interrupted") from None

    def check(self) -> None:
        """Raise :class:`Stopped` if the fit was interrupted (called between stages)."""
        if self.stopped:
            raise Stopped("fit interrupted")

    def begin(self, stage: ParamSpace, label: str) -> None:
        """A local solve over ``stage`` starts: the previous solve's best point becomes a candidate."""
        with self.lock:
            self._close()
            self.stage, self.label, self.best = stage, label, (math.inf, None)

    def offer(self, label: str, theta: dict) -> None:
        """Record a stage's best parameter set ``theta`` (natural parameters of ``space``)."""
        with self.lock:
            self.candidates.append((label, {k: np.array(v) for k, v in theta.items()}))

    def so_far(self) -> list[tuple[str, dict]]:
        """Every stage's best parameter set so far, the running solve's best point last."""
        with self.lock:
            self._close()
            self.best = (math.inf, None)
            return list(self.candidates)

    def _close(self) -> None:
        cost, z = self.best
        if z is not None:
            theta = self.best_theta(self.space, z, self.stage)
            if theta is not None:
                self.candidates.append((self.label, theta))

    @staticmethod
    def best_theta(space: ParamSpace, z: dict, stage: ParamSpace) -> dict | None:
        """The point ``z`` of a solve over ``stage`` as natural parameters of ``space``.

        ``None`` when ``stage`` lacks a parameter of ``space`` (a stage that never moved it).
        """
        if stage is space:
            return theta_at(space, z)
        m = {k: np.asarray(v) for k, v in stage.material_dict(theta_at(stage, z)).items()}
        th = {}
        for n in space.free:
            if n in ("eta_base", "eta_spread"):
                continue
            if n not in m:
                return None
            th[n] = np.array(np.broadcast_to(m[n], space.shapes[n]))
        if space.ordered:
            if "eta" not in m:
                return None
            th.update(ordered_eta_theta(m["eta"]))
        return th


class _QuietStop(logging.Filter):
    """Drop jax's "jax.debug.callback failed" traceback when the failure is our own stop request."""

    def filter(self, record):
        return not (record.exc_info and isinstance(record.exc_info[1], Stopped))


# The recorder of the fit in progress (a list: one mutable slot shared with the worker thread).
_CURRENT: list = [None]


def record(cost, z) -> None:
    """The ``jax.debug.callback`` target of every jitted solve: forwards to the current recorder.

    Does nothing outside :func:`recording` (a solve run on its own, e.g. in a test).
    """
    rec = _CURRENT[0]
    if rec is not None:
        rec(cost, z)


@contextlib.contextmanager
def recording(recorder: Recorder) -> Iterator[Recorder]:
    """Make ``recorder`` the target of :func:`record`, and silence its stop tracebacks, for the block.

    On exit the slot is cleared only if it still holds ``recorder`` (a later fit may have taken it
    over while an abandoned worker was finishing), and the logging filter is removed.
    """
    quiet = _QuietStop()
    logger = logging.getLogger(_JAX_CALLBACK_LOGGER)
    logger.addFilter(quiet)
    _CURRENT[0] = recorder
    try:
        yield recorder
    finally:
        if _CURRENT[0] is recorder:
            _CURRENT[0] = None
        logger.removeFilter(quiet)


@contextlib.contextmanager
def _sigint_flag() -> Iterator[threading.Event | None]:
    """While the block runs, Ctrl-C (SIGINT) sets the yielded event instead of raising.

    Python raises ``KeyboardInterrupt`` wherever the main thread happens to be when the handler
    runs, and one raised inside a finalizer or a callback that the garbage collector or a C
    extension runs there is reported as "ignored" and lost: the fit then missed the Ctrl-C. A
    flag cannot be lost that way. Installed only in the main thread and only over Python's
    default handler (a program's own SIGINT handler, or SIGINT ignored, is left alone; then
    ``None`` is yielded and ``KeyboardInterrupt`` is the only signal).
    """
    flag = threading.Event()
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield None
        return

    def handler(signum, frame):
        flag.set()

    old = signal.signal(signal.SIGINT, handler)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, old)


def _wait(done: threading.Event, flag: threading.Event | None) -> bool:
    """Wait for ``done``; ``True`` when Ctrl-C came first (the flag, or ``KeyboardInterrupt``,
    which the CLI's SIGTERM handler also raises)."""
    try:
        while not done.wait(0.05):
            if flag is not None and flag.is_set():
                flag.clear()
                return True
    except KeyboardInterrupt:
        return True
    return False


def interruptible(fn: Callable[[], Any], on_interrupt: Callable[[], None], stopped: Callable[[], bool]) -> tuple[Any, bool]:
    """Run ``fn`` in a worker thread so Ctrl-C reaches Python while XLA computes.

    Returns ``(value, interrupted)``; ``value`` is ``None`` when interrupted. On interrupt
    (Ctrl-C, or a ``KeyboardInterrupt`` raised in the main thread, e.g. by a SIGTERM handler)
    ``on_interrupt()`` is called (it makes the worker's computation stop at its next residual
    evaluation) and the worker is waited for; a second Ctrl-C stops waiting and leaves it to
    finish in the background. An exception raised by ``fn`` is re-raised in the caller's thread,
    unless ``stopped()`` is true by then: the worker stopped itself on request (a progress
    callback raised ``KeyboardInterrupt``), which counts as an interrupt.
    """
    box = {}
    # The worker runs in a copy of the caller's context (context variables such as
    # diffenv.compileopts.applied hold there too; a new thread would start without them) and
    # with the caller's jax_enable_x64 (jax.enable_x64 blocks are thread-local: a worker would
    # otherwise trace the fit in the global float type while its problem was built in another).
    ctx = contextvars.copy_context()
    x64 = bool(jax.config.jax_enable_x64)
    # Fix (fitting tests): wait on an Event, not Thread.join: on Python 3.11 a KeyboardInterrupt
    # inside Thread.join can leave the thread marked as stopped while it still runs, so a join
    # loop after the interrupt returned at once.
    done = threading.Event()

    def work():
        try:
            with jax.enable_x64(x64):
                box["value"] = ctx.run(fn)
        except BaseException as e:  # re-raised in the caller's thread
            box["error"] = e
        finally:
            done.set()

    with _sigint_flag() as flag:
        t = threading.Thread(target=work, daemon=True)
        t.start()
        if _wait(done, flag):
            # Fix (fitting tests): stop the worker and wait for it instead of abandoning it inside
            # XLA (a daemon thread still in XLA at interpreter exit aborted the process: "FATAL:
            # exception not rethrown", exit status -6). A second Ctrl-C stops the wait.
            on_interrupt()
            _wait(done, flag)
            return None, True
    if "error" in box:
        if stopped():
            return None, True
        raise box["error"]
    return box["value"], False
