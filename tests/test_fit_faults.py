"""Bad input and faults of ``diffenv fit`` and :func:`fitting.fit` (issue 14): one-line errors
before any fitting, nothing silently wrong, nothing a user had overwritten or left behind.

The command-line cases run in-process on a copy of one small fit folder (a 16x16 view of a glass
sphere in a 16^2-face procedural cube map, the target a float64 render at eta 0.7137 stored as
float32 ``.npy``); most of them fail before anything is compiled. The few that fit use the glass
model (one parameter), whose compiled solves the cases share.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
from pathlib import Path

import equinox as eqx
import imageio.v3 as iio
import numpy as np
import pytest

import diffenv
import diffenv_cli.fit as cli_fit
import diffenv_cli.fit_output as fit_output
import fitting
from diffenv import InputError
from diffenv_cli.main import main
from fitting.options import FitOptions

SIZE = 16
ETA = 0.7137
SCENE = {
    "model": "glass",
    "geometry": {"type": "sphere", "center": [0, 0, 0], "radius": 1.0},
    "envmap": {"procedural": "studio", "size": 16},
    "render": {"filter": "bilinear", "edges": "seamless"},
    "cameras": [
        {"eye": [0, 0.5, 4], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 38, "width": SIZE, "height": SIZE, "image": "view0.npy"}
    ],
}


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    d = tmp_path_factory.mktemp("glass")
    (d / "scene.json").write_text(json.dumps(SCENE))
    sf = diffenv.load_scene(d / "scene.json")
    np.save(d / "view0.npy", np.asarray(eqx.filter_jit(diffenv.render)(sf.scenes[0], {"eta": ETA}), dtype=np.float32))
    return d


@pytest.fixture
def folder(base, tmp_path):
    d = tmp_path / "case"
    shutil.copytree(base, d)
    return d


def snapshot(d: Path) -> dict:
    return {str(p.relative_to(d)): (p.read_bytes() if p.is_file() else None) for p in sorted(d.rglob("*"))}


def edit_scene(d: Path, **camera):
    s = json.loads((d / "scene.json").read_text())
    s["cameras"][0].update(camera)
    (d / "scene.json").write_text(json.dumps(s))


def run_error(capsys, argv, *fragments) -> str:
    """Run ``diffenv fit ARGV``: exit 2, one line on stderr naming every fragment."""
    code = main(["fit", *argv])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("diffenv fit: error:"), lines[0]
    for f in fragments:
        assert f in lines[0], f"{f!r} not in {lines[0]!r}"
    return lines[0]


@pytest.fixture
def no_fit(monkeypatch):
    """Fail the test if a fit starts (the errors must come before it)."""

    def refuse(*a, **k):
        raise AssertionError("fitting.fit was called")

    monkeypatch.setattr(fitting, "fit", refuse)


def _api_scene(model="glass", target=(0, 0, 0)):
    cam = diffenv.Camera.look_at([0, 0.5, 4], target, [0, 1, 0], 38.0, SIZE, SIZE)
    return diffenv.Scene(cam, diffenv.Sphere([0, 0, 0], 1.0), diffenv.procedural_envmap(16), model, filter="bilinear", edges="seamless")


ZEROS = np.zeros((SIZE, SIZE, 3))


# -- 1: value counts of --init / --fix and init= / fixed= ------------------------------------------
@pytest.mark.parametrize(
    "argv,fragments",
    [
        (["--init", "eta=1,2"], ["--init eta", "expected 1 value, got 2"]),
        (["--model", "dispersion", "--init", "eta=0.7,0.7"], ["--init eta", "expected 1 or 3 values, got 2"]),
        (["--model", "dispersion", "--fix", "eta=0.6,0.7"], ["--fix eta", "expected 1 or 3 values, got 2"]),
        (["--fix", "eta=0.6,0.7"], ["--fix eta", "expected 1 or 3 values, got 2"]),
        (["--init", "bias=0.5"], ["--init", "'bias'"]),
    ],
)
def test_cli_value_counts_name_the_option(folder, capsys, no_fit, argv, fragments):
    before = snapshot(folder)
    line = run_error(capsys, [str(folder), "-q", *argv], *fragments)
    assert "params." not in line  # the option, not the renderer's field
    assert snapshot(folder) == before


@pytest.mark.parametrize(
    "kw,field,text",
    [
        ({"init": {"eta": [0.7, 0.7]}}, "init.eta", "expected 1 or 3 values, got 2"),
        ({"fixed": {"eta": [0.7, 0.7]}}, "fixed.eta", "expected 1 or 3 values, got 2"),
        ({"init": {"eta": "0.7"}}, "init.eta", "expected a number or a list of numbers"),
        ({"init": {"bias": [[0.1]]}}, "init.bias", "flat list"),
        ({"fixed": {"power": None}}, "fixed.power", "expected a number"),
    ],
)
def test_api_value_counts(kw, field, text):
    with pytest.raises(InputError) as e:
        fitting.fit(_api_scene("dispersion"), ZEROS, **kw)
    assert e.value.field == field and text in str(e.value) and "\n" not in str(e.value)


# -- 2: truth.json ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "truth,field",
    [
        ({"params": [1, 2]}, "params"),
        ({"params": {"eta": "glass"}}, "params.eta"),
        ({"params": {"eta": [0.7, None]}}, "params.eta"),
        ([1, 2], None),
    ],
)
def test_truth_json_is_checked_before_fitting(folder, capsys, no_fit, truth, field):
    (folder / "truth.json").write_text(json.dumps(truth))
    line = run_error(capsys, [str(folder), "-q"], "truth.json")
    if field:
        assert f"truth.json: {field}:" in line
    assert not (folder / "fit").exists()


# -- 3: masks that select nothing, views without the object ----------------------------------------
def test_all_zero_mask_file(folder, capsys, no_fit):
    iio.imwrite(folder / "mask0.png", np.zeros((SIZE, SIZE), np.uint8))
    edit_scene(folder, mask="mask0.png")
    run_error(capsys, [str(folder), "-q"], "mask0.png: cameras[0].mask: mask selects no pixel")


def test_view_without_the_object(folder, capsys):
    edit_scene(folder, target=[0, 0.5, 8])  # looking away from the sphere
    run_error(capsys, [str(folder), "-q"], "scene.json: cameras[0]: the object covers no pixel of this view")
    assert not (folder / "fit").exists()


def test_mask_selecting_only_background(folder, capsys):
    m = np.zeros((SIZE, SIZE), np.uint8)
    m[0, 0] = 255  # a corner: the sphere does not reach it
    iio.imwrite(folder / "mask0.png", m)
    edit_scene(folder, mask="mask0.png")
    run_error(capsys, [str(folder), "-q"], "cameras[0]", "where the mask selects")


def test_api_masks_and_views():
    with pytest.raises(InputError, match="mask selects no pixel") as e:
        fitting.fit(_api_scene(), ZEROS, masks=[np.zeros((SIZE, SIZE))])
    assert e.value.field == "masks[0]"
    # Every view masked out: the first view says so.
    with pytest.raises(InputError) as e:
        fitting.fit([_api_scene()] * 2, [ZEROS, ZEROS], masks=[np.zeros((SIZE, SIZE, 3))] * 2)
    assert e.value.field == "masks[0]"
    # The second view looks away from the object: its index is named.
    with pytest.raises(InputError, match="the object covers no pixel of this view") as e:
        fitting.fit([_api_scene(), _api_scene(target=(0, 0.5, 8))], [ZEROS, ZEROS])
    assert e.value.field == "scenes[1]"


# -- 4: targets that are not RGB -------------------------------------------------------------------
@pytest.mark.parametrize(
    "image,text",
    [
        (np.full((SIZE, SIZE), 128, np.uint8), "target has 1 channel (grey); expected RGB"),
        (np.full((SIZE, SIZE, 2), 128, np.uint8), "target has 2 channels (grey and alpha); expected RGB"),
        (np.dstack([np.full((SIZE, SIZE, 3), 128, np.uint8), np.full((SIZE, SIZE), 200, np.uint8)]), "mask"),
    ],
    ids=["grey", "grey+alpha", "translucent RGBA"],
)
def test_target_must_be_rgb(folder, capsys, no_fit, image, text):
    iio.imwrite(folder / "view0.png", image)
    edit_scene(folder, image="view0.png")
    run_error(capsys, [str(folder), "-q"], "view0.png", text)


def test_opaque_rgba_target_is_its_rgb(folder):
    rgb = np.random.default_rng(0).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    iio.imwrite(folder / "view0.png", np.dstack([rgb, np.full((SIZE, SIZE), 255, np.uint8)]))
    edit_scene(folder, image="view0.png")
    ff = cli_fit.load_folder(folder)
    np.testing.assert_array_equal(ff.targets[0], rgb / 255.0)
    assert ff.images == [folder / "view0.png"]


# -- 5: a start the scan would ignore, a start outside the bounds ----------------------------------
def test_init_outside_the_scan_range(folder, capsys, no_fit):
    line = run_error(capsys, [str(folder), "-q", "--init", "eta=5"], "--init eta", "[0.4, 0.99]", "--strategy local")
    assert "strategy='local'" not in line
    run_error(capsys, [str(folder), "-q", "--init", "eta=-0.5"], "--init eta", "range (0, inf)")
    run_error(capsys, [str(folder), "-q", "--model", "fresnel", "--init", "bias=1.5"], "--init bias", "(-1, 1)")
    run_error(capsys, [str(folder), "-q", "--model", "dispersion", "--init", "eta=5,5,5"], "--init eta", "--strategy local")


def test_api_init_outside_the_scan_range():
    with pytest.raises(InputError, match=r"\[0.4, 0.99\].*strategy='local'") as e:
        fitting.fit(_api_scene(), ZEROS, init={"eta": 1.2})
    assert e.value.field == "init.eta"
    with pytest.raises(InputError, match=r"\[0.5, 0.9\]"):
        fitting.fit(_api_scene(), ZEROS, init={"eta": 0.95}, eta_range=(0.5, 0.9))
    # The local strategy starts from it; so does a fit whose eta is fixed (no scan).
    fitting.check_start(FitOptions(model="glass", init={"eta": 1.2}, strategy="local"))
    fitting.check_start(FitOptions(model="fresnel", init={"eta": 1.2}, fixed={"eta": 0.7}))
    with pytest.raises(InputError) as e:
        fitting.check_start(FitOptions(model="auto", init={"eta": [1.2, 1.2, 1.2]}))
    assert e.value.field == "init.eta"
    with pytest.raises(InputError, match="roughness"):
        fitting.check_start(FitOptions(model="auto", init={"roughness": 0.2}))


# -- 7: the temporary output folder --------------------------------------------------------------
def _dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def test_stale_temporary_folders_are_removed(tmp_path):
    out = tmp_path / "fit"
    out.mkdir()
    stale = out / f"{fit_output.TMP_PREFIX}{_dead_pid()}-abcd"
    live = out / f"{fit_output.TMP_PREFIX}{os.getppid()}-efgh"  # a live process: left alone
    other = out / ".fit-notes"
    for d in (stale, live, other):
        d.mkdir()
        (d / "result.json").write_text("{")
    assert fit_output.remove_stale_tmp(out) == [stale]
    assert not stale.exists() and live.is_dir() and other.is_dir()


def _fit_ok(folder, *extra):
    return main(["fit", str(folder), "-q", "--strategy", "local", "--max-steps", "3", *extra])


def test_run_removes_stale_folders_and_names_its_own_with_its_pid(folder, monkeypatch, capsys):
    out = folder / "fit"
    out.mkdir()
    stale = out / f"{fit_output.TMP_PREFIX}{_dead_pid()}-abcd"
    stale.mkdir()
    seen = []
    real = cli_fit._plot_cost

    def spy(history, path):
        seen.append(Path(path).parent.name)
        return real(history, path)

    monkeypatch.setattr(cli_fit, "_plot_cost", spy)
    assert _fit_ok(folder) == 0
    assert seen and seen[0].startswith(f"{fit_output.TMP_PREFIX}{os.getpid()}-")
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []
    json.loads((out / "result.json").read_text())


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_the_write_waits_for_it(folder, monkeypatch, capsys, signum):
    real = cli_fit._plot_cost

    def signal_then_plot(history, path):
        os.kill(os.getpid(), signum)  # handled at once (main thread): deferred by the write
        return real(history, path)

    monkeypatch.setattr(cli_fit, "_plot_cost", signal_then_plot)
    assert _fit_ok(folder) == 130
    out = folder / "fit"
    data = json.loads((out / "result.json").read_text())
    assert data["interrupted"] is False and abs(data["params"]["eta"] - ETA) < 0.05
    assert (out / "cost.png").is_file()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    assert "writing the result first" in capsys.readouterr().err


def test_a_second_signal_abandons_the_write_and_keeps_the_previous_result(folder, monkeypatch, capsys):
    out = folder / "fit"
    out.mkdir()
    (out / "result.json").write_text('{"model": "glass", "params": {"eta": 0.7}}\n')
    before = snapshot(out)
    real = cli_fit._plot_cost

    def two_signals(history, path):
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGINT)
        return real(history, path)

    monkeypatch.setattr(cli_fit, "_plot_cost", two_signals)
    assert _fit_ok(folder, "--force") == 130
    assert "interrupted" in capsys.readouterr().err
    assert snapshot(out) == before  # no temporary folder, the previous result untouched


# -- 8, 9: -q, and the scene's params ------------------------------------------------------------
def test_quiet_hides_only_the_progress(folder, capsys):
    assert _fit_ok(folder) == 0
    out, err = capsys.readouterr()
    assert "evaluation" not in err and err == ""
    assert out.startswith("model glass:") and f"wrote {folder / 'fit'}/result.json" in out


def test_scene_params_are_not_the_start(folder, capsys, monkeypatch):
    s = json.loads((folder / "scene.json").read_text())
    s["params"] = {"eta": ETA}  # the truth the target was rendered with
    (folder / "scene.json").write_text(json.dumps(s))
    calls = []
    real = fitting.fit

    def spy(*args, **kw):
        calls.append(kw)
        return real(*args, **kw)

    monkeypatch.setattr(fitting, "fit", spy)
    assert _fit_ok(folder) == 0
    err = capsys.readouterr().err
    assert err.strip() == "note: scene.json params are render parameters; the fit does not start from them (use --init)"
    assert calls[0]["init"] is None  # the library's defaults, not the scene's (the truth here)
    # --init is the way to start from given values.
    assert _fit_ok(folder, "--force", "--init", "eta=0.7") == 0
    assert calls[1]["init"] == {"eta": 0.7}


# -- 10: the output folder, checked before anything is loaded ------------------------------------
def test_out_is_a_file_or_under_a_file(folder, capsys, no_fit):
    (folder / "view0.npy").write_bytes(b"not an image")  # never read: --out fails first
    (folder / "result.txt").write_text("keep me")
    before = snapshot(folder)
    run_error(capsys, [str(folder), "--out", str(folder / "result.txt")], "result.txt: --out: is a file")
    run_error(capsys, [str(folder), "--out", str(folder / "result.txt" / "fit")], "--out", "result.txt is a file")
    assert snapshot(folder) == before


def test_out_probe_leaves_no_folder_behind(folder, capsys, no_fit):
    before = snapshot(folder)
    run_error(capsys, [str(folder), "--out", str(folder / "a" / "b" / "c"), "--init", "eta=9"], "--init eta")
    assert snapshot(folder) == before  # a/b/c were created for the probe and removed again


def test_out_not_writable(folder, capsys, no_fit, tmp_path):
    # As root, chmod does not stop a write (and os.access says yes), so the read-only case is a
    # folder where even root may not create files: sysfs refuses mkdir with EPERM. Not root: a
    # folder without write permission too.
    cases = []
    if Path("/sys/kernel").is_dir():
        cases.append(Path("/sys/kernel/diffenv-fit-test"))
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        cases.append(ro)
    if not cases:
        pytest.skip("no folder here refuses writes to this user")
    for out in cases:
        line = run_error(capsys, [str(folder), "--out", str(out)], str(out), "--out")
        assert "permission denied" in line or "not permitted" in line.lower()
        assert not out.exists() or out == tmp_path / "ro"


# -- 11: repr --------------------------------------------------------------------------------------
def test_fit_result_repr_is_short():
    class Huge:
        def __repr__(self):
            return "state " * 10000

    res = fitting.FitResult(
        model="fresnel",
        params=diffenv.make_params("fresnel", {"eta": 0.7, "bias": 0.1, "scale": 1.0, "power": 2.0}),
        stderr={},
        correlation=np.eye(4),
        labels=["eta", "bias", "scale", "power"],
        cost=1e-6,
        rmse=1.5e-4,
        steps=12,
        seconds=1.0,
        result="successful",
        solution=Huge(),
        flags={"power": "poorly determined"},
        condition_number=3.0,
        rank=4,
        history=[1.0] * 1000,
        strategy=[],
    )
    r = repr(res)
    want = "FitResult(model='fresnel', params={eta: 0.7, bias: 0.1, scale: 1, power: 2}, rmse=0.00015, steps=12, "
    assert r == want + "interrupted=False, flags=1)"
    assert str(res) == r
