"""An interrupted fit keeps the best parameter set found so far, whichever stage it was in.

The fit of a Fresnel sphere (the scene and target of tests/test_fitting.py: 32x32, a 32^2-face
procedural cube map, float64, so the compiled solves are shared within one pytest run) runs the
global strategy (:mod:`fitting.scan`): profile scan, Fresnel solve, eta scan, refined eta scan,
joint solve. Interrupts are injected in each stage:

* in a scan (one XLA call, no residual evaluations): the scan function is wrapped so that it
  sends Ctrl-C to the main thread (``_thread.interrupt_main``) and waits for the fit to take it;
* in a solve: the progress callback raises ``KeyboardInterrupt`` at a chosen evaluation (which
  stops the fit as Ctrl-C does).

Each test records the candidates the stages offered (their best parameter sets) and the costs
of the evaluations, re-evaluates the candidates on the whole problem here, and checks that the
result is interrupted and no worse than any of them (and than any evaluation of a full-resolution
solve), with the stage's own parameters where the stage determines them.
"""

from __future__ import annotations

import _thread
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffenv
import fitting
import fitting.scan
import fitting.single
from fitting.progress import Recorder

SIZE = 32
ENV = diffenv.procedural_envmap(32, "studio")
CAM = diffenv.Camera.look_at([0.0, 0.5, 4.0], [0, 0, 0], [0, 1, 0], 38.0, SIZE, SIZE)
TRUTH = {"eta": 0.7137, "bias": 0.05, "scale": 1.2, "power": 3.0}
START = {"eta": 0.90, "bias": 0.02, "scale": 1.8, "power": 0.8}  # FRESNEL_STARTS[1] of test_fitting
# Relative slack on cost comparisons: the fit and this test evaluate the same residuals through
# different compiled programs (normal equations vs residual planes): rounding ~1e-16 per entry.
SLACK = 1e-9


def scene():
    return diffenv.Scene(CAM, diffenv.Sphere([0.0, 0.0, 0.0], 1.0), ENV, "fresnel", filter="bilinear", edges="seamless")


@pytest.fixture(scope="module")
def target():
    return np.asarray(eqx.filter_jit(diffenv.render)(scene(), diffenv.make_params("fresnel", TRUTH)), dtype=np.float64)


@pytest.fixture(scope="module")
def cost_of(target):
    """``cost_of(params_dict) -> 0.5 * sum(residual^2)`` on the whole problem, evaluated here."""
    problem = fitting.Problem.build(scene(), target)

    @eqx.filter_jit
    def cost(pr, m):
        return 0.5 * sum(jnp.sum(r * r) for r in jax.tree.leaves(pr.residuals(m)))

    return lambda p: float(cost(problem, diffenv.make_params("fresnel", {k: jnp.asarray(v) for k, v in p.items()})))


@pytest.fixture
def offered(monkeypatch):
    """Every ``(label, theta)`` a stage offers, in order (all stages solve in the fit's space here)."""
    seen = []
    real = Recorder.offer

    def spy(self, label, theta):
        seen.append((label, {k: float(np.asarray(v)) for k, v in theta.items()}))
        return real(self, label, theta)

    monkeypatch.setattr(Recorder, "offer", spy)
    return seen


def interrupt_in(monkeypatch, module, name, call=1):
    """Wrap ``module.name`` (a scan) so that its ``call``-th call sends Ctrl-C and waits for the
    fit to take it (the main thread polls every 0.05 s); returns the list of its results."""
    real = getattr(module, name)
    results = []

    def wrapped(*args, **kw):
        out = real(*args, **kw)
        results.append(np.asarray(out))
        if len(results) == call:
            _thread.interrupt_main()
            time.sleep(0.5)
        return out

    monkeypatch.setattr(module, name, wrapped)
    return results


def stop_at(n, costs):
    """A progress callback recording every cost that raises KeyboardInterrupt at evaluation ``n``."""

    def progress(i, cost):
        costs.append(cost)
        if i == n:
            raise KeyboardInterrupt

    return progress


def check_no_worse(res, cost_of, offered, also=()):
    assert res.interrupted and res.result == "interrupted" and res.solution is None
    assert any(s.startswith("interrupted: keeping the best parameters so far") for s in res.strategy)
    here = cost_of(res.params_dict)
    assert math.isclose(res.cost, here, rel_tol=1e-6, abs_tol=1e-15)  # the report's cost is the params'
    for label, theta in offered:
        assert here <= cost_of(theta) * (1 + SLACK), f"worse than the {label}: {here} > {cost_of(theta)}"
    for c in also:
        assert here <= c * (1 + SLACK)


def test_interrupt_in_the_profile_scan_keeps_its_eta(target, cost_of, offered, monkeypatch):
    scans = interrupt_in(monkeypatch, fitting.scan, "profile_batch")
    res = fitting.fit(scene(), target, init=START)
    grid = np.linspace(0.4, 0.99, 60)
    g0 = float(grid[int(np.argmin(scans[0]))])
    assert [label for label, _ in offered] == ["profile scan"]
    check_no_worse(res, cost_of, offered, [cost_of(START)])
    # The scan's parameter set: eta at its best grid value, the Fresnel parameters at the start
    # (the bug was the start's eta 0.9 "best so far").
    p = res.params_dict
    assert float(p["eta"]) == pytest.approx(g0, abs=1e-12) and abs(g0 - TRUTH["eta"]) < 0.02
    for k in ("bias", "scale", "power"):
        assert float(p[k]) == pytest.approx(START[k], rel=1e-12), k


def test_interrupt_in_the_fresnel_solve(target, cost_of, offered):
    costs = []
    res = fitting.fit(scene(), target, init=START, progress=stop_at(3, costs))
    assert [label for label, _ in offered] == ["profile scan"]
    # The Fresnel solve runs at full resolution with eta frozen at the scan's value: its
    # evaluations are costs of the whole problem, and the best of them is kept.
    check_no_worse(res, cost_of, offered, costs)
    assert float(res.params_dict["eta"]) == pytest.approx(offered[0][1]["eta"], abs=1e-12)


# The coarse eta scan evaluates the default 60 values in batches of SCAN_BATCH; the refined scan is one batch.
COARSE_BATCHES = -(-60 // fitting.scan.SCAN_BATCH)


def test_interrupt_in_the_eta_scan(target, cost_of, offered, monkeypatch):
    results = interrupt_in(monkeypatch, fitting.scan, "sse_batch")  # the coarse scan's first batch
    res = fitting.fit(scene(), target, init=START)
    assert len(results) == 1, "the scan must stop after the batch it was interrupted in"
    assert [label for label, _ in offered] == ["profile scan", "Fresnel solve", "eta scan"]
    check_no_worse(res, cost_of, offered)


def test_interrupt_in_the_refined_eta_scan(target, cost_of, offered, monkeypatch):
    interrupt_in(monkeypatch, fitting.scan, "sse_batch", call=COARSE_BATCHES + 1)
    res = fitting.fit(scene(), target, init=START)
    assert [label for label, _ in offered] == ["profile scan", "Fresnel solve", "eta scan", "refined eta scan"]
    check_no_worse(res, cost_of, offered)


def test_interrupt_in_the_joint_solve(target, cost_of, offered, monkeypatch):
    joint = []
    real = fitting.single.local_solve

    def mark(*args, **kw):
        joint.append(len(costs))  # evaluations before the joint solve
        return real(*args, **kw)

    monkeypatch.setattr(fitting.single, "local_solve", mark)
    costs = []

    def progress(i, cost):
        costs.append(cost)
        if joint and i == joint[0] + 2:
            raise KeyboardInterrupt

    res = fitting.fit(scene(), target, init=START, progress=progress)
    assert len(costs) == joint[0] + 2
    assert [label for label, _ in offered] == ["profile scan", "Fresnel solve", "eta scan", "refined eta scan"]
    check_no_worse(res, cost_of, offered, costs[joint[0] :])


@pytest.mark.slow
def test_interrupt_in_the_joint_solve_after_coarse_stages(target, cost_of, offered, monkeypatch):
    """Without normal equations the Fresnel solve runs on the downsampled scan views: its costs are
    smaller numbers than the full-resolution ones and must not win over the joint solve's points."""
    joint = []
    real = fitting.single.local_solve

    def mark(*args, **kw):
        joint.append(len(costs))
        return real(*args, **kw)

    monkeypatch.setattr(fitting.single, "local_solve", mark)
    costs = []

    def progress(i, cost):
        costs.append(cost)
        if joint and i == joint[0] + 3:
            raise KeyboardInterrupt

    res = fitting.fit(scene(), target, init=START, progress=progress, accumulate=False, scan_size=16)
    assert any("downsampled 2x" in s for s in res.strategy)
    check_no_worse(res, cost_of, offered, costs[joint[0] :])


def test_progress_keyboard_interrupt_stops_cleanly(target):
    """A KeyboardInterrupt raised by the progress callback ends the fit as Ctrl-C does: a result,
    no exception, and the next fit is unaffected."""
    res = fitting.fit(scene(), target, init=START, strategy="local", progress=stop_at(1, []))
    assert res.interrupted and res.steps == 0
    assert {k: float(v) for k, v in res.params_dict.items()} == pytest.approx(START)  # the one evaluation was the start
    again = fitting.fit(scene(), target, init=START, strategy="local", max_steps=2)
    assert not again.interrupted


# -- the main thread's Ctrl-C flag (fitting.progress._sigint_flag) --------------------------------
def test_sigint_during_the_wait_sets_the_flag_and_the_handler_comes_back():
    """While a fit waits for its worker, SIGINT sets a flag (which no finalizer or C callback
    running in the main thread can swallow, unlike a KeyboardInterrupt) and raises nothing; the
    default handler is back afterwards."""
    import signal

    from fitting.progress import _sigint_flag

    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    with _sigint_flag() as flag:
        assert flag is not None and not flag.is_set()
        signal.raise_signal(signal.SIGINT)  # the handler runs here, in the main thread
        for _ in range(100):  # at the next bytecode boundaries
            if flag.is_set():
                break
            time.sleep(0.001)
        assert flag.is_set()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_programs_own_sigint_handler_is_left_alone():
    """A program that handles SIGINT itself (or ignores it) keeps its handler during a fit."""
    import signal

    from fitting.progress import _sigint_flag

    calls = []

    def mine(signum, frame):
        calls.append(signum)

    old = signal.signal(signal.SIGINT, mine)
    try:
        with _sigint_flag() as flag:
            assert flag is None and signal.getsignal(signal.SIGINT) is mine
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        with _sigint_flag() as flag:
            assert flag is None and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, old)
    assert calls == []


def test_the_wait_takes_the_flag_or_a_keyboard_interrupt():
    """_wait returns True at the flag (cleared, so a second Ctrl-C can be seen) and at a
    KeyboardInterrupt in the main thread (the CLI's SIGTERM handler raises one); False when the
    worker finishes first."""
    import threading

    from fitting.progress import _wait

    done, flag = threading.Event(), threading.Event()
    flag.set()
    assert _wait(done, flag) is True and not flag.is_set()
    threading.Timer(0.1, _thread.interrupt_main).start()
    assert _wait(done, None) is True
    threading.Timer(0.1, done.set).start()
    assert _wait(done, flag) is False
