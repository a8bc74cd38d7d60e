"""Tests of ``diffenv fit FOLDER`` (diffenv_cli/fit.py through diffenv_cli.main.main).

The folders are built in ``tmp_path``: a 32x32 view of a dispersion sphere in a 32^2-face
procedural cube map, rendered in float64 with diffenv and stored as float32 ``.npy`` (the same
scene shape as tests/test_fitting.py, so the jitted solves are shared within one pytest run).
"""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import equinox as eqx
import imageio.v3 as iio
import numpy as np
import pytest

import diffenv
from diffenv_cli.main import main

REPO = Path(__file__).resolve().parents[1]
DIFFENV_EXE = Path(sys.executable).parent / "diffenv"
TRUTH = {"eta": [0.6613, 0.6718, 0.6839], "bias": 0.1, "scale": 0.9, "power": 2.0}
REQUIRED_KEYS = ("model", "params", "stderr", "flags", "rmse", "steps", "seconds")
_render = eqx.filter_jit(diffenv.render)


def _camera(eye, size):
    return {"eye": eye, "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 38, "width": size, "height": size}


def make_folder(path: Path, size: int = 32, views=([0.0, 0.5, 4.0],), env_size: int = 32, truth=TRUTH) -> Path:
    """scene.json (no params) + view{i}.npy targets + truth.json, like data/synthetic/*."""
    path.mkdir(parents=True, exist_ok=True)
    cams = [dict(_camera(list(map(float, e)), size), image=f"view{i}.npy") for i, e in enumerate(views)]
    scene = {
        "model": "dispersion",
        "geometry": {"type": "sphere", "center": [0, 0, 0], "radius": 1.0},
        "envmap": {"procedural": "studio", "size": env_size},
        "render": {"filter": "bilinear", "edges": "seamless"},
        "cameras": cams,
    }
    (path / "scene.json").write_text(json.dumps(scene, indent=2))
    sf = diffenv.load_scene(path / "scene.json")
    params = diffenv.make_params("dispersion", truth)
    for i, sc in enumerate(sf.scenes):
        np.save(path / f"view{i}.npy", np.asarray(_render(sc, params), dtype=np.float32))
    (path / "truth.json").write_text(json.dumps({"model": "dispersion", "params": truth}))
    return path


@pytest.fixture
def folder(tmp_path):
    return make_folder(tmp_path / "data")


def snapshot(path: Path) -> dict:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def one_line_error(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got {lines}"
    assert "Traceback" not in err
    assert lines[0].startswith("diffenv fit: error:"), lines[0]
    return lines[0]


def assert_near_truth(params, truth=TRUTH, atol=1e-4):
    # float32 targets: rounding ~3e-8 relative per pixel moves the least-squares optimum by
    # ~1e-7 or less at these well-conditioned parameters (condition number ~5); 1e-4 is the
    # recovery tolerance of tests/test_fitting.py.
    for k, v in truth.items():
        err = np.max(np.abs(np.asarray(params[k], dtype=float) - np.asarray(v, dtype=float)))
        assert err <= atol, f"{k}: got {params[k]}, truth {v}"


def test_fit_writes_result_and_images(folder, capsys):
    assert main(["fit", str(folder), "-q"]) == 0
    assert capsys.readouterr().err == ""  # -q: no progress output
    out = folder / "fit"
    data = json.loads((out / "result.json").read_text())
    for k in REQUIRED_KEYS:
        assert k in data, k
    assert data["model"] == "dispersion" and data["interrupted"] is False
    assert_near_truth(data["params"])
    assert data["flags"] == {} and data["truth"]["params"] == TRUTH
    for name in ("fit_view0.png", "residual_view0.png", "cost.png"):
        assert (out / name).is_file(), name
    img = iio.imread(out / "fit_view0.png")
    assert img.shape[:2] == (32, 32)
    res = iio.imread(out / "residual_view0.png")
    # A perfect fit: the residual image is mid-grey (0.5 + residual, 8-bit) everywhere.
    assert np.all(np.abs(res[..., :3].astype(int) - 128) <= 1)
    assert not [p for p in out.iterdir() if p.name.startswith(".fit-")]  # the staging folder is gone

    # A second run without --force refuses and leaves the result untouched.
    before = (out / "result.json").read_bytes()
    mtime = (out / "result.json").stat().st_mtime_ns
    assert main(["fit", str(folder), "-q"]) != 0
    line = one_line_error(capsys.readouterr().err)
    assert "exists" in line and "--force" in line
    assert (out / "result.json").read_bytes() == before
    assert (out / "result.json").stat().st_mtime_ns == mtime

    # --force overwrites.
    assert main(["fit", str(folder), "-q", "--force", "--strategy", "local", "--init", "eta=0.65,0.68,0.69"]) == 0
    assert (out / "result.json").stat().st_mtime_ns != mtime
    assert_near_truth(json.loads((out / "result.json").read_text())["params"])


def test_non_finite_target_pixels_under_a_zero_mask_are_left_out(folder, capsys):
    """An HDR capture's dead pixels (NaN, Inf, or a NaN alpha) in the background, masked out: the
    fit runs and recovers the truth, and their residual is NaN in the .npy (it has none) and
    mid-grey in the picture; every other residual is finite."""
    t = np.load(folder / "view0.npy")
    t[0:3, 0:4] = np.nan
    t[31, 31] = [np.inf, -np.inf, np.nan]
    # RGBA, opaque but for a NaN alpha at the dead pixels (their colour then counts as NaN).
    alpha = np.ones((32, 32, 1), t.dtype)
    alpha[0:3, 0:4] = np.nan
    alpha[31, 31] = np.nan
    t[0, 0] = 0.5  # a finite colour under a NaN alpha is dead too
    np.save(folder / "view0.npy", np.concatenate([t, alpha], axis=-1))
    mask = np.full((32, 32), 255, np.uint8)
    mask[0:3, 0:4] = mask[31, 31] = 0
    iio.imwrite(folder / "mask0.png", mask)
    _set_camera(folder, mask="mask0.png")
    assert main(["fit", str(folder), "-q", "--strategy", "local", "--init", "eta=0.65,0.68,0.69"]) == 0, capsys.readouterr().err
    out = folder / "fit"
    assert_near_truth(json.loads((out / "result.json").read_text())["params"])
    r = np.load(out / "residual_view0.npy")
    np.testing.assert_array_equal(np.isnan(r).all(axis=-1), mask == 0)
    assert np.all(np.isfinite(r[mask > 0]))
    png = iio.imread(out / "residual_view0.png")[..., :3].astype(int)
    assert np.all(np.abs(png[mask == 0] - 128) <= 1)


@pytest.mark.slow  # --fix, --out in the default run via test_fit_resume, test_fit_faults, test_bad_input; solvers via test_fitting
def test_out_fix_init_solver(folder, tmp_path):
    out = tmp_path / "elsewhere"
    argv = ["fit", str(folder), "-q", "--out", str(out), "--fix", "power=2.0", "--init", "eta=0.65,0.68,0.69", "--init", "bias=0.15"]
    assert main(argv + ["--solver", "dogleg", "--strategy", "local"]) == 0
    assert not (folder / "fit").exists()  # --out replaces FOLDER/fit
    data = json.loads((out / "result.json").read_text())
    assert data["params"]["power"] == 2.0 and data["stderr"]["power"] == 0.0
    assert data["fixed"] == {"power": 2.0}
    assert "power" not in data["labels"]
    assert_near_truth(data["params"])
    assert any("dogleg" in s for s in data["strategy"])


@pytest.mark.slow
def test_model_option(folder, tmp_path):
    out = tmp_path / "fresnel_fit"
    assert main(["fit", str(folder), "-q", "--out", str(out), "--model", "fresnel", "--solver", "gn"]) == 0
    data = json.loads((out / "result.json").read_text())
    assert data["model"] == "fresnel"
    assert np.ndim(data["params"]["eta"]) == 0  # one scalar eta for the fresnel model
    assert 0.66 < data["params"]["eta"] < 0.685
    assert data["rmse"] > 1e-4  # a scalar eta cannot reproduce dispersive data


def _write_garbage_png(folder):
    (folder / "view0.png").write_bytes(b"\x89PNG\r\n\x1a\n" + os.urandom(200))
    _set_camera(folder, image="view0.png")


def _set_camera(folder, **fields):
    s = json.loads((folder / "scene.json").read_text())
    s["cameras"][0].update(fields)
    (folder / "scene.json").write_text(json.dumps(s))


def _nan_target(folder):
    t = np.load(folder / "view0.npy")
    t[3, 4, 1] = np.nan
    np.save(folder / "view0.npy", t)


def _nan_under_mask(folder):
    _nan_target(folder)
    iio.imwrite(folder / "mask0.png", np.full((32, 32), 255, np.uint8))
    _set_camera(folder, mask="mask0.png")


def _nan_alpha(folder):
    t = np.load(folder / "view0.npy")
    alpha = np.ones((32, 32, 1), t.dtype)
    alpha[5, 6] = np.nan
    np.save(folder / "view0.npy", np.concatenate([t, alpha], axis=-1))


def _small_target(folder):
    np.save(folder / "view0.npy", np.zeros((16, 16, 3), np.float32))


def _bad_mask(folder):
    iio.imwrite(folder / "mask0.png", np.full((16, 16), 255, np.uint8))
    _set_camera(folder, mask="mask0.png")


BAD_INPUTS = {
    "missing_scene": (lambda f: (f / "scene.json").unlink(), [], "scene"),
    "size_mismatch": (_small_target, [], "16x16"),
    "garbage_png": (_write_garbage_png, [], "view0.png"),
    "nan_target": (_nan_target, [], "NaN"),
    "nan_alpha_unmasked": (_nan_alpha, [], "view0.npy: target holds 3 NaN/Inf value(s) (no mask"),
    "nan_target_under_weight": (_nan_under_mask, [], "view0.npy: target holds 1 NaN/Inf value(s) (where the mask gives weight)"),
    "mask_size": (_bad_mask, [], "mask"),
    "unknown_fix": (lambda f: None, ["--fix", "w=0.5"], "'w'"),
    "init_out_of_bounds": (lambda f: None, ["--init", "bias=1.5"], "--init bias"),
    "no_folder": (lambda f: shutil.rmtree(f), [], "not found"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_one_line_error_nothing_written(folder, capsys, case):
    breaker, extra, needle = BAD_INPUTS[case]
    breaker(folder)
    before = snapshot(folder) if folder.exists() else None
    rc = main(["fit", str(folder), "-q", *extra])
    assert rc != 0
    line = one_line_error(capsys.readouterr().err)
    assert needle in line, line
    if before is not None:
        assert snapshot(folder) == before  # nothing written (no fit/ folder either)
    assert not (folder / "fit").exists()


@pytest.mark.slow
def test_subprocess_exit_code_and_no_traceback(folder):
    # A local solve from a near start keeps the fresh process's compile short; the global
    # strategy is exercised in-process above.
    argv = [str(DIFFENV_EXE), "fit", str(folder), "-q", "--strategy", "local", "--init", "eta=0.65,0.68,0.69"]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=600, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert_near_truth(json.loads((folder / "fit" / "result.json").read_text())["params"])
    # A bad input through the real entry point: exit 2, one line, no traceback.
    r = subprocess.run([str(DIFFENV_EXE), "fit", str(folder / "nope")], capture_output=True, text=True, timeout=600, cwd=REPO)
    assert r.returncode == 2
    one_line_error(r.stderr)


@pytest.mark.slow
def test_sigterm_writes_interrupted_result(tmp_path):
    # Larger than the other folders (two 64x64 views, 64^2 faces) so the fit is still running
    # when the signal arrives.
    f = make_folder(tmp_path / "big", size=64, views=([0.0, 0.5, 4.0], [2.8, 0.8, 2.8]), env_size=64)
    p = subprocess.Popen([str(DIFFENV_EXE), "fit", str(f)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO)
    try:
        buf = b""
        deadline = time.monotonic() + 300
        # Progress lines end in "\r", not "\n": read raw bytes until the first one shows.
        while b"evaluation" not in buf:
            assert time.monotonic() < deadline, "no progress line within 300 s"
            ready, _, _ = select.select([p.stderr], [], [], 1.0)
            if ready:
                chunk = os.read(p.stderr.fileno(), 4096)
                assert chunk, f"the fit ended before any progress line: {buf!r}"
                buf += chunk
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    err = buf + err
    assert b"Traceback" not in err, err.decode(errors="replace")
    assert p.returncode == 130, (p.returncode, err.decode(errors="replace")[-2000:])
    data = json.loads((f / "fit" / "result.json").read_text())
    assert data["interrupted"] is True and data["result"] == "interrupted"
    for k in REQUIRED_KEYS:
        assert k in data, k
    assert all(np.all(np.isfinite(np.asarray(v, dtype=float))) for v in data["params"].values())


def test_a_line_says_the_fit_is_compiling_before_the_first_evaluation(folder, tmp_path, capsys, monkeypatch):
    """On a terminal the first seconds of a fit (XLA compilation) are not silent; -q keeps them quiet."""
    import sys

    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    out = tmp_path / "compiling"
    assert main(["fit", str(folder), "--out", str(out), "--strategy", "local", "--init", "eta=0.66,0.67,0.68", "--max-steps", "3"]) == 0
    err = capsys.readouterr().err
    assert err.index("compiling the fit for") < err.index("evaluation")
    assert main(["fit", str(folder), "-q", "--out", str(tmp_path / "quiet"), "--strategy", "local", "--max-steps", "3"]) == 0
    assert "compiling" not in capsys.readouterr().err
    # Not a terminal (a log file): a line per evaluation, nothing rewritten in place.
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False)
    args = ["fit", str(folder), "--out", str(tmp_path / "log"), "--strategy", "local", "--init", "eta=0.66,0.67,0.68", "--max-steps", "3"]
    assert main(args) == 0
    err = capsys.readouterr().err
    lines = [ln for ln in err.split("\n") if "evaluation" in ln]
    assert len(lines) >= 2 and "\r" not in err and "compiling" not in err
    assert all(ln.strip().startswith("evaluation") for ln in lines)


def test_sigma_tol_reaches_the_fit(folder, tmp_path, monkeypatch):
    """``--sigma-tol K`` is the fit's ``sigma_tol`` (default 0.01, the library's)."""
    import fitting

    seen, real = [], fitting.fit
    monkeypatch.setattr(fitting, "fit", lambda *a, **kw: seen.append(kw["sigma_tol"]) or real(*a, **kw))
    base = ["fit", str(folder), "-q", "--strategy", "local", "--init", "eta=0.66,0.67,0.68", "--max-steps", "3"]
    assert main([*base, "--out", str(tmp_path / "a")]) == 0
    assert main([*base, "--out", str(tmp_path / "b"), "--sigma-tol", "0"]) == 0
    assert seen == [0.01, 0.0]
