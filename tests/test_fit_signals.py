"""``diffenv fit`` killed at random moments: the output folder never holds a broken result.

A ``diffenv fit`` subprocess on a small glass folder (one 16x16 view) gets SIGINT, SIGTERM or
SIGKILL after a seeded random delay spread over a whole run (start-up and imports, loading,
compiling, the eta scan, the solve, the write). After each run the output folder must hold no
result.json (none yet), the previous one byte for byte, or a new valid one; SIGINT and SIGTERM
must leave no temporary folder; after SIGKILL (which leaves one if it struck during the write)
the next run on the folder removes it.

The runs share JAX's persistent compilation cache (``JAX_COMPILATION_CACHE_DIR`` in a temporary
folder, every compilation cached) so that a run's compiling is mostly loading; a first complete
run fills it and measures the duration the delays are spread over.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import equinox as eqx
import numpy as np
import pytest

import diffenv

EXE = Path(sys.executable).parent / "diffenv"
SCENE = {
    "model": "glass",
    "geometry": {"type": "sphere", "center": [0, 0, 0], "radius": 1.0},
    "envmap": {"procedural": "studio", "size": 16},
    "render": {"filter": "bilinear", "edges": "seamless"},
    "cameras": [{"eye": [0, 0.5, 4], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 38, "width": 16, "height": 16, "image": "view0.npy"}],
}
REQUIRED = ("model", "params", "stderr", "flags", "rmse", "cost", "steps", "interrupted")


def make_folder(path: Path) -> Path:
    path.mkdir(parents=True)
    (path / "scene.json").write_text(json.dumps(SCENE))
    sf = diffenv.load_scene(path / "scene.json")
    np.save(path / "view0.npy", np.asarray(eqx.filter_jit(diffenv.render)(sf.scenes[0], {"eta": 0.7137}), np.float32))
    return path


def tmp_folders(folder: Path) -> list[str]:
    out = folder / "fit"
    return sorted(p.name for p in out.iterdir() if p.name.startswith(".")) if out.is_dir() else []


class Campaign:
    """Runs of ``diffenv fit FOLDER -q --force`` sharing one compilation cache."""

    def __init__(self, tmp_path: Path):
        self.env = dict(
            os.environ,
            JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jax-cache"),
            JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
            JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
        )
        self.folder = make_folder(tmp_path / "data")
        # Fill the cache and time a whole run on a copy (the folder itself starts without a result).
        warm = tmp_path / "warm"
        shutil.copytree(self.folder, warm)
        t0 = time.monotonic()
        r = self.run(warm, None, 0.0)
        self.duration = time.monotonic() - t0
        assert r == 0, "the uninterrupted run failed"
        self.previous: bytes | None = None

    def run(self, folder: Path, signum, delay: float) -> int:
        p = subprocess.Popen(
            [str(EXE), "fit", str(folder), "-q", "--force"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=self.env
        )
        try:
            try:
                p.wait(timeout=delay if signum is not None else 600)
            except subprocess.TimeoutExpired:
                p.send_signal(signum)
            _, self.err = p.communicate(timeout=600)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
        return p.returncode

    def check(self, what: str) -> None:
        """No result, the previous bytes, or a new valid result.json."""
        path = self.folder / "fit" / "result.json"
        if not path.exists():
            assert self.previous is None, f"{what}: result.json disappeared"
            return
        data = path.read_bytes()
        if data != self.previous:
            res = json.loads(data)  # a new one must be whole
            for k in REQUIRED:
                assert k in res, f"{what}: result.json lacks {k}"
            assert all(math.isfinite(float(v)) for v in np.ravel(list(res["params"].values()))), what
        self.previous = data

    def signals(self, signum, delays) -> None:
        for i, delay in enumerate(delays):
            what = f"{signal.Signals(signum).name} after {delay:.2f} s (run {i})"
            rc = self.run(self.folder, signum, delay)
            self.check(what)
            if signum != signal.SIGKILL:
                # (The exit status is not checked: a signal during the interpreter's start-up or
                # JAX's import ends the process in Python's own way, before diffenv can act.)
                assert tmp_folders(self.folder) == [], f"{what} (exit {rc}): left {tmp_folders(self.folder)}"
            else:
                # Whatever a killed run left is named by its pid (removed by the next run).
                assert all(n.startswith(".fit-tmp-") for n in tmp_folders(self.folder)), tmp_folders(self.folder)

    def finish(self) -> None:
        """One more complete run: it removes the temporary folders killed runs left."""
        assert self.run(self.folder, None, 0.0) == 0
        self.check("the complete run after the signals")
        assert tmp_folders(self.folder) == []


def spread(rng, n: int, total: float) -> list[float]:
    """``n`` delays covering ``[0, total]``: one uniform draw in each of ``n`` equal slices."""
    return [float((k + rng.uniform()) * total / n) for k in range(n)]


@pytest.mark.slow
def test_random_signals_never_leave_a_broken_result(tmp_path):
    c = Campaign(tmp_path)
    rng = np.random.default_rng(1414)
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        c.signals(signum, spread(rng, 20, 1.1 * c.duration))
    c.finish()


@pytest.mark.slow
def test_one_of_each_signal(tmp_path):
    """The short version: each signal once, at a seeded moment of the second half of a run
    (loading is done: the fit or the write is running), then a complete run.

    Slow too: five fresh processes (the timing run, three signalled, the last) cost about 30 s
    on 2 idle cores, 60 s on busy ones, mostly importing JAX and tracing (the cache saves only
    the compiling); the default run covers the write's signals in-process (test_fit_faults.py).
    """
    c = Campaign(tmp_path)
    rng = np.random.default_rng(14)
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        c.signals(signum, [float(rng.uniform(0.5, 1.0)) * c.duration])
    c.finish()
