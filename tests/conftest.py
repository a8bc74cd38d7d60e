"""Test configuration: float64 everywhere (finite-difference checks need it), test data paths."""

import os
import signal
import threading
import warnings
from importlib.metadata import version
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)
# The CLI's persistent compilation cache stays off in tests (in-process and subprocess runs alike),
# so that no test writes to the user's cache folder; tests/test_cli_cache.py turns it on in a tmp dir.
os.environ.setdefault("DIFFENV_NO_CACHE", "1")
# The test programs are compiled with LLVM's cheap pipeline (set before the backend starts, and
# inherited by the CLI subprocesses): most of the run is XLA compilation of small programs.
# Measured on 2026-12-17: 960 -> 886 s in the dev tree; later that day, on a noisier machine,
# clean clones took 556 s without it and 574-694 s with it, so the gain is within the noise there.
# XLA's HLO passes still run; only speed and rounding (e.g. FMA contraction) can differ from a
# user's default build, and every check is stated up to rounding.
# XLA's older CPU fusion emitters (--xla_cpu_use_fusion_emitters=false) compile the many small
# programs of the tests faster: the README test command took 347 s with them against 480 s and
# 495 s without (2026-12-24, dev tree, one run each). XLA aborts the process on a flag it does
# not know, so this one is passed only to the jaxlib versions it was measured with (a newer
# jaxlib compiles with its default emitters; the run's header prints the flags).
# DIFFENV_TEST_FULL_OPT=1 tests the default pipeline instead.
if os.environ.get("DIFFENV_TEST_FULL_OPT") != "1":
    _emitters = " --xla_cpu_use_fusion_emitters=false" if version("jaxlib").startswith("0.10.") else ""
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true" + _emitters
    ).strip()


# A run started as a background job of a non-interactive shell (``pytest ... &`` in a script)
# inherits SIGINT ignored, and Python then leaves it ignored: ``_thread.interrupt_main`` does
# nothing, and the Ctrl-C tests would wait forever. The tests run with Python's own handler.
if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(autouse=True)
def _sigint_handler_kept(request):
    """Every test leaves the SIGINT handler as it found it. A test that changes it breaks the
    Ctrl-C tests that run after it in the same worker (``_thread.interrupt_main`` does nothing
    unless Python handles SIGINT): the handler is put back, with a warning naming that test."""
    before = signal.getsignal(signal.SIGINT)
    yield
    after = signal.getsignal(signal.SIGINT)
    if after is not before:
        signal.signal(signal.SIGINT, before if before is not None else signal.default_int_handler)
        warnings.warn(f"{request.node.nodeid} left the SIGINT handler as {after!r}; restored {before!r}", stacklevel=1)


# Small synthetic data that ships with the tests (made by tests/data/make_test_data.py; see its README).
DATA = Path(__file__).resolve().parent / "data"
# Large real third-party data, outside the repository (a clone does not have it). The environment
# variable DIFFENV_SHARED_DATA names another folder for it; point it at a missing folder to check
# that the "shared" test variants are then not collected.
SHARED = Path(os.environ.get("DIFFENV_SHARED_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data")
SKYBOX = SHARED / "skybox_yokohama"
MESHES = SHARED / "meshes"


SHARED_SKYBOX = SKYBOX / "256"
SHARED_TEAPOT = MESHES / "utah_teapot_solid.stl"
# Which data sets the data-driven tests run on: the shipped ones always; the real ones only where
# present. Absent real data is not collected at all (rather than skipped), so that a clone's
# default run skips only on missing optional tools; the run's header says what was left out.
DATA_SETS = {
    "skybox_dir": {"shipped": DATA / "skybox", "shared": SHARED_SKYBOX},
    "teapot_path": {"shipped": DATA / "teapot_like.ply", "shared": SHARED_TEAPOT},
}
_PRESENT = {"skybox_dir": (SHARED_SKYBOX / "posx.png").is_file(), "teapot_path": SHARED_TEAPOT.is_file()}


def pytest_report_header(config):
    missing = [str(v["shared"]) for k, v in DATA_SETS.items() if not _PRESENT[k]]
    pipeline = os.environ.get("XLA_FLAGS", "") or "XLA's default"
    return [
        f"shared real data: {'absent (' + ', '.join(missing) + '): those variants are not collected' if missing else 'present'}",
        f"XLA flags: {pipeline}",
    ]


def pytest_generate_tests(metafunc):
    """Parametrise ``skybox_dir`` (a folder of six PNG faces posx ... negz) and ``teapot_path`` (a
    closed, watertight, non-convex teapot mesh, +Z up).

    "shipped": the 32 px synthetic skybox and the 800-triangle teapot-like PLY in tests/data
    (always present). "shared": the real Yokohama skybox (256 px faces) and the Utah teapot STL
    (9438 triangles) from the shared data, where present.
    """
    for name, sets in DATA_SETS.items():
        if name in metafunc.fixturenames:
            ids = ["shipped"] + (["shared"] if _PRESENT[name] else [])
            metafunc.parametrize(name, [sets[i] for i in ids], ids=ids)


@pytest.fixture(scope="session")
def chromium():
    """Skip (with the reason) when Chromium or its WebGL2 is missing; other failures are errors.

    Shared by the GLSL parity tests (tests/test_glsl.py, tests/test_glsl_dielectric.py).
    """
    from diffenv.glsl import compile_check_html
    from diffenv_cli import browser

    if browser.find_chromium() is None:
        pytest.skip("chromium not installed (apt-get install chromium): GLSL parity tests skipped")
    try:
        browser.run_page(compile_check_html({}), timeout=60)
    except browser.ChromiumError as e:
        if "WebGL2 is not available" in str(e):
            pytest.skip(f"this Chromium has no WebGL2 ({e})")
        raise
    return True
