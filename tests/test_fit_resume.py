"""``diffenv fit FOLDER --resume``: continue a fit from its result.json.

The folders are those of tests/test_fit_cli.py (a 32x32 dispersion sphere, noise-free float32
targets; the same shapes, so the compiled solves are shared within one pytest run). A fit is
interrupted by a progress callback that raises ``KeyboardInterrupt`` after a few evaluations
(wrapped around the command's own), then resumed, and compared with an uninterrupted fit.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_fit_cli import TRUTH, assert_near_truth, make_folder, one_line_error

import diffenv
import fitting
from diffenv_cli.main import main

# Both fits converge to the same least-squares optimum (noise-free data, a zero-residual basin),
# each stopping when a step is below the solver's rtol 1e-8 relative (atol 1e-10) in float64:
# quadratic convergence then puts both well inside that (measured: 3e-11 apart).
SAME_OPTIMUM_ATOL = 1e-8


def interrupting(monkeypatch, at: int):
    """Make the command's fit stop at evaluation ``at`` (its progress callback raises there)."""
    real = fitting.fit

    def fit(*args, progress=None, **kw):
        def stop(i, cost):
            if progress is not None:
                progress(i, cost)
            if i == at:
                raise KeyboardInterrupt

        return real(*args, progress=stop, **kw)

    monkeypatch.setattr(fitting, "fit", fit)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    f = make_folder(tmp_path_factory.mktemp("reference") / "data")
    assert main(["fit", str(f), "-q"]) == 0
    return json.loads((f / "fit" / "result.json").read_text())


@pytest.mark.slow  # two full CLI fits; --resume stays in the default run via test_resume_keeps_the_previous_fixed_parameters
def test_resume_reaches_the_uninterrupted_fit(tmp_path, monkeypatch, reference, capsys):
    f = make_folder(tmp_path / "data")
    with monkeypatch.context() as m:
        interrupting(m, at=4)  # in the Fresnel solve of the global strategy
        assert main(["fit", str(f), "-q"]) == 130
    first = json.loads((f / "fit" / "result.json").read_text())
    assert first["interrupted"] is True and first["steps"] == 0
    assert first["cost"] > 10 * reference["cost"] + 1e-12  # far from done

    calls = []
    real = fitting.fit

    def spy(*args, **kw):
        calls.append(kw)
        return real(*args, **kw)

    monkeypatch.setattr(fitting, "fit", spy)
    assert main(["fit", str(f), "-q", "--resume"]) == 0
    assert calls[0]["strategy"] == "local" and calls[0]["init"] == first["params"]
    data = json.loads((f / "fit" / "result.json").read_text())
    assert data["interrupted"] is False and data["result"] == "successful"
    assert data["resumed_from"] == {k: first[k] for k in ("steps", "cost", "rmse", "interrupted", "seconds")}
    assert_near_truth(data["params"])
    for k in TRUTH:
        np.testing.assert_allclose(data["params"][k], reference["params"][k], rtol=0, atol=SAME_OPTIMUM_ATOL, err_msg=k)
    assert not [p for p in (f / "fit").iterdir() if p.name.startswith(".")]


def test_an_interrupted_resume_without_progress_keeps_the_previous_result(tmp_path, monkeypatch, capsys):
    f = make_folder(tmp_path / "data")
    with monkeypatch.context() as m:
        interrupting(m, at=3)
        assert main(["fit", str(f), "-q"]) == 130
    before = (f / "fit" / "result.json").read_bytes()
    capsys.readouterr()
    interrupting(monkeypatch, at=1)  # the first evaluation is the previous result's parameters
    assert main(["fit", str(f), "-q", "--resume"]) == 130
    assert "left as it was" in capsys.readouterr().out
    assert (f / "fit" / "result.json").read_bytes() == before


def test_resume_keeps_the_previous_fixed_parameters(tmp_path, monkeypatch):
    f = make_folder(tmp_path / "data")
    (f / "fit").mkdir()
    prev = {"model": "dispersion", "params": {**TRUTH, "power": 2.0}, "fixed": {"power": 2.0}, "steps": 5, "cost": 1e-3}
    (f / "fit" / "result.json").write_text(json.dumps(prev))
    calls = []

    class Stop(Exception):
        pass

    def spy(*args, **kw):
        calls.append(kw)
        raise Stop

    monkeypatch.setattr(fitting, "fit", spy)
    with pytest.raises(Stop):
        main(["fit", str(f), "-q", "--resume", "--fix", "bias=0.1"])
    kw = calls[0]
    assert kw["fixed"] == {"power": 2.0, "bias": 0.1} and kw["strategy"] == "local"
    assert kw["init"] == {"eta": TRUTH["eta"], "scale": TRUTH["scale"]}


def _result(f, text):
    (f / "fit").mkdir(exist_ok=True)
    (f / "fit" / "result.json").write_text(text)


@pytest.mark.parametrize(
    "setup,argv,fragments",
    [
        (None, [], ["result.json", "--resume", "no previous result"]),
        ('{"model": "fresnel", "params": {"eta": 0.7}}', [], ["result.json: model:", "'fresnel'", "--model fresnel"]),
        ('{"model": "dispersion", "params": {"eta": "glass"}}', [], ["result.json: params.eta:"]),
        ('{"model": "dispersion", "params": {"eta": [0.6, 0.7]}}', [], ["result.json: params.eta:", "expected 1 or 3 values"]),
        ('{"model": "dispersion", "params": {"eta": 0.7, "w": 1}}', [], ["result.json: params.w:"]),
        ('{"model": "dispersion", "params": {"bias": 3}}', [], ["result.json: params.bias:", "(-1, 1)"]),
        ('{"model": "dispersion", "params": {}, "fixed": {"power": -2}}', [], ["result.json: fixed.power:"]),
        ('{"model": "dispersion", "params": [1]}', [], ["result.json: params:"]),
        ('{"model": "dispersion"}', [], ["result.json", "params"]),
        ("[1, 2]", [], ["result.json", "object"]),
        ("{", [], ["result.json", "JSON"]),
        ('{"model": "dispersion", "params": {}}', ["--init", "eta=0.7"], ["--init", "--resume"]),
    ],
)
def test_resume_errors(tmp_path, capsys, monkeypatch, setup, argv, fragments):
    f = make_folder(tmp_path / "data")
    if setup is not None:
        _result(f, setup)
    monkeypatch.setattr(fitting, "fit", lambda *a, **k: pytest.fail("fitting.fit was called"))
    before = {p: p.read_bytes() for p in f.rglob("*") if p.is_file()}
    assert main(["fit", str(f), "-q", "--resume", *argv]) == 2
    line = one_line_error(capsys.readouterr().err)
    for frag in fragments:
        assert frag in line, (frag, line)
    assert {p: p.read_bytes() for p in f.rglob("*") if p.is_file()} == before


def test_spp_sets_every_camera_and_wins_over_the_preset(tmp_path, monkeypatch, capsys):
    f = make_folder(tmp_path / "data", views=([0.0, 0.5, 4.0], [0.5, 0.5, 4.0]))
    calls = []

    class Stop(Exception):
        pass

    def spy(scenes, targets, **kw):
        calls.append((scenes, kw))
        raise Stop

    monkeypatch.setattr(fitting, "fit", spy)
    for argv in ([], ["--preset", "fast"]):
        with pytest.raises(Stop):
            main(["fit", str(f), "-q", "--spp", "3", *argv])
    (plain, kw_plain), (preset_scenes, kw_preset) = calls
    assert [s.camera.spp for s in plain + preset_scenes] == [3] * 4
    assert kw_plain["preset"] is None
    # The preset keeps its other settings; its spp gives way, also where fitting.fit applies it.
    p, fast = diffenv.get_preset(kw_preset["preset"]), diffenv.get_preset("fast")
    assert p.spp == 3 and (p.filter, p.edges, p.dtype, p.schedule) == (fast.filter, fast.edges, fast.dtype, fast.schedule)
    assert diffenv.apply_preset(preset_scenes[0], kw_preset["preset"]).camera.spp == 3
    monkeypatch.setattr(fitting, "fit", lambda *a, **k: pytest.fail("fitting.fit was called"))
    with pytest.raises(SystemExit) as exit_:  # argparse's own exit, after its one line
        main(["fit", str(f), "-q", "--spp", "0"])
    assert exit_.value.code == 2
    line = one_line_error(capsys.readouterr().err)
    assert "--spp" in line and "positive integer" in line, line
