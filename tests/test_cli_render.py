"""The ``diffenv`` command line: its parser (fast start, every subcommand present) and ``diffenv render``
(outputs, --force, --size, --spp, and one-line errors)."""

import json
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import imageio.v3 as iio
import numpy as np
import pytest

import diffenv
import diffenv_cli.main
from diffenv_cli.main import main

SCENE = {
    "model": "fresnel",
    "params": {"eta": 0.7, "bias": 0.1, "scale": 0.9, "power": 2.0},
    "camera": {"eye": [0, 0.5, 4], "target": [0, 0, 0], "fov_y": 40, "width": 32, "height": 24},
    "geometry": {"type": "sphere", "radius": 1},
    "envmap": {"procedural": "studio", "size": 8},
    "render": {"edges": "seamless"},
}
DIFFENV = Path(sys.executable).parent / "diffenv"


@pytest.fixture(scope="module")
def scene_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("scene") / "scene.json"
    p.write_text(json.dumps(SCENE))
    return p


_render = eqx.filter_jit(diffenv.render)


def _library_render(path, **overrides):
    sf = diffenv.load_scene(path, **overrides)
    return np.asarray(_render(sf.scene, sf.params))


@pytest.fixture(scope="module")
def npy_render(scene_path):
    """One CLI render to .npy, shared by the tests below (each CLI call compiles afresh)."""
    out = scene_path.parent / "ref.npy"
    assert main(["render", str(scene_path), "-o", str(out), "-q"]) == 0
    return np.load(out)


def _one_line_error(err):
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_render_npy_output_matches_the_library(scene_path, npy_render):
    assert npy_render.shape == (24, 32, 3) and npy_render.dtype == np.float32
    # The .npy file holds float32: agreement to float32 rounding of values in [0, 1].
    np.testing.assert_allclose(npy_render, _library_render(scene_path), atol=1e-6)


def test_render_writes_png_of_the_camera_size(scene_path, npy_render, tmp_path, capsys):
    out = tmp_path / "out.png"
    assert main(["render", str(scene_path), "-o", str(out)]) == 0
    img = iio.imread(out)
    assert img.shape == (24, 32, 3) and img.dtype == np.uint8
    assert img.std() > 0  # not a blank image
    assert "wrote" in capsys.readouterr().out
    # The PNG is the 8-bit quantisation of the float render.
    np.testing.assert_array_equal(img, np.round(np.clip(npy_render.astype(np.float64), 0, 1) * 255).astype(np.uint8))


def test_render_refuses_to_overwrite_without_force(scene_path, tmp_path, capsys):
    out = tmp_path / "out.png"
    out.write_bytes(b"precious")
    assert main(["render", str(scene_path), "-o", str(out)]) == 2
    assert out.read_bytes() == b"precious"
    line = _one_line_error(capsys.readouterr().err)
    assert "exists" in line and "--force" in line and str(out) in line
    assert main(["render", str(scene_path), "-o", str(out), "--force", "-q"]) == 0
    assert iio.imread(out).shape == (24, 32, 3)


def test_size_option_overrides_the_camera(scene_path, tmp_path):
    out = tmp_path / "small.png"
    assert main(["render", str(scene_path), "-o", str(out), "--size", "16x12", "-q"]) == 0
    assert iio.imread(out).shape == (12, 16, 3)


def test_spp_option_supersamples(scene_path, npy_render, tmp_path):
    b = tmp_path / "spp4.npy"
    assert main(["render", str(scene_path), "-o", str(b), "--spp", "4", "-q"]) == 0
    img4 = np.load(b)
    np.testing.assert_allclose(img4, _library_render(scene_path, spp=4), atol=1e-6)
    # Supersampling changes the silhouette pixels.
    assert np.abs(img4 - npy_render).max() > 0.01


def test_bad_scene_exits_2_with_one_line_naming_file_and_field(tmp_path, capsys):
    bad = dict(SCENE, camera={**SCENE["camera"], "up": [0, 0, 0]})
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(bad))
    out = tmp_path / "out.png"
    assert main(["render", str(p), "-o", str(out)]) == 2
    line = _one_line_error(capsys.readouterr().err)
    assert line.startswith("diffenv render: error:") and "bad.json" in line and "camera.up" in line
    assert not out.exists()


@pytest.mark.parametrize(
    "args,what",
    [
        (["render", "{missing}", "-o", "{out}"], "not found"),
        (["render", "{scene}", "-o", "{out}", "--camera", "3"], "--camera"),
        (["render", "{scene}", "-o", "{tmp}/out.xyz"], "unsupported output format"),
    ],
    ids=["missing-scene", "camera-index", "output-format"],
)
def test_bad_input_exits_2_without_traceback(scene_path, tmp_path, capsys, args, what):
    fill = dict(missing=str(tmp_path / "nope.json"), out=str(tmp_path / "o.png"), scene=str(scene_path), tmp=str(tmp_path))
    assert main([a.format(**fill) for a in args]) == 2
    assert what in _one_line_error(capsys.readouterr().err)


@pytest.mark.parametrize("opt", [["--size", "0x5"], ["--size", "wide"], ["--spp", "0"], ["--filter", "cubic"]])
def test_bad_option_values_exit_2_with_a_usage_error(scene_path, tmp_path, capsys, opt):
    with pytest.raises(SystemExit) as e:
        main(["render", str(scene_path), "-o", str(tmp_path / "o.png"), *opt])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "error:" in err.strip().splitlines()[-1]
    assert not (tmp_path / "o.png").exists()


def test_console_script_renders_and_reports_errors(scene_path, tmp_path):
    if not DIFFENV.exists():
        pytest.skip("diffenv console script not installed in this environment")
    out = tmp_path / "cli.png"
    ok = subprocess.run([str(DIFFENV), "render", str(scene_path), "-o", str(out)], capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert iio.imread(out).shape == (24, 32, 3)
    bad = subprocess.run(
        [str(DIFFENV), "render", str(tmp_path / "nope.json"), "-o", str(tmp_path / "other.png")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2
    line = _one_line_error(bad.stderr)
    assert "nope.json" in line
    # The existing output was not touched by the failed run.
    assert iio.imread(out).shape == (24, 32, 3)


# -- the parser ----------------------------------------------------------------------------------
HELP_WITHOUT_LIBRARIES = """
import contextlib, io, sys
import diffenv_cli.main as m
for argv in (["--help"], ["render", "--help"], ["fit", "--help"], ["bench", "--help"]):
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            m.main(argv)
    except SystemExit as e:
        assert e.code == 0, (argv, e.code)
heavy = sorted(k for k in sys.modules if k.split(".")[0] in ("jax", "jaxlib", "numpy", "equinox", "diffenv", "fitting"))
assert not heavy, heavy
"""


def test_help_imports_neither_jax_nor_the_libraries():
    r = subprocess.run([sys.executable, "-c", HELP_WITHOUT_LIBRARIES], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_python_dash_m_runs_the_cli():
    r = subprocess.run([sys.executable, "-m", "diffenv_cli", "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("usage: diffenv") and all(c in r.stdout for c in ("render", "fit", "export-glsl", "view", "bench"))


def test_parser_has_every_subcommand():
    assert "{render,fit,export-glsl,view,bench}" in diffenv_cli.main.build_parser().format_usage()


def test_a_missing_subcommand_module_is_an_error_not_a_skip(monkeypatch):
    monkeypatch.setattr(diffenv_cli.main, "SUBCOMMANDS", diffenv_cli.main.SUBCOMMANDS + ("diffenv_cli.no_such_command",))
    with pytest.raises(ModuleNotFoundError, match="no_such_command"):
        diffenv_cli.main.build_parser()


# -- bad input: checked before the work, one line, nothing left behind -------------------------------
def _listing(d):
    return {str(p.relative_to(d)): (p.read_bytes() if p.is_file() else None) for p in sorted(d.rglob("*"))}


def _raises(exc):
    def f(*args, **kwargs):
        raise exc

    return f


@pytest.fixture
def fake_render(monkeypatch):
    """``diffenv.render`` as a black image of the camera's size: the CLI's error paths without a compile."""
    import jax.numpy as jnp

    monkeypatch.setattr(diffenv, "render", lambda scene, params: jnp.zeros((scene.camera.height, scene.camera.width, 3)))


@pytest.mark.parametrize(
    "output,fragments",
    [
        ("o.txt", ["o.txt", "-o/--output", "unsupported output format '.txt'"]),
        ("folder", ["folder: is a folder"]),
        ("nodir/o.png", ["nodir/o.png", "folder", "does not exist"]),
        ("afile/o.png", ["afile/o.png", "afile is a file, not a folder"]),
        ("old.png", ["old.png: exists", "--force"]),
    ],
    ids=["suffix", "folder", "no-parent", "parent-is-a-file", "exists"],
)
def test_render_checks_the_output_before_loading_the_scene(scene_path, tmp_path, monkeypatch, capsys, output, fragments):
    (tmp_path / "folder").mkdir()
    (tmp_path / "afile").write_text("x")
    (tmp_path / "old.png").write_bytes(b"precious")
    before = _listing(tmp_path)
    monkeypatch.setattr(diffenv, "load_scene", _raises(AssertionError("the scene was loaded before the output was checked")))
    assert main(["render", str(scene_path), "-o", str(tmp_path / output)]) == 2
    line = _one_line_error(capsys.readouterr().err)
    assert line.startswith("diffenv render: error: ")
    assert all(f in line for f in fragments), line
    assert _listing(tmp_path) == before


@pytest.mark.parametrize(
    "make,fragments",
    [
        (lambda p: None, ["scene.json: not found"]),
        (lambda p: p.mkdir(), ["scene.json: is a folder, expected a scene JSON file"]),
        (lambda p: p.write_text(""), ["scene.json: empty file"]),
        (lambda p: p.write_text("{not json"), ["scene.json: invalid JSON at line 1 column 2"]),
        (lambda p: p.write_text("[1, 2]"), ["scene.json", "expected an object"]),
    ],
    ids=["missing", "folder", "empty", "not-json", "not-an-object"],
)
def test_render_bad_scene_files(tmp_path, capsys, make, fragments):
    scene = tmp_path / "scene.json"
    make(scene)
    assert main(["render", str(scene), "-o", str(tmp_path / "o.png")]) == 2
    line = _one_line_error(capsys.readouterr().err)
    assert all(f in line for f in fragments), line
    assert not (tmp_path / "o.png").exists()


def test_render_camera_index_names_the_range(scene_path, tmp_path, capsys, fake_render):
    assert main(["render", str(scene_path), "-o", str(tmp_path / "o.png"), "--camera", "3"]) == 2
    line = _one_line_error(capsys.readouterr().err)
    assert line == f"diffenv render: error: {scene_path}: --camera: expected a camera index from 0 to 0 (the file has 1 camera), got 3"
    assert list(tmp_path.iterdir()) == []


def test_render_absurd_size_is_one_line(scene_path, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(diffenv, "render", _raises(AssertionError("rendered a 100000x100000 image")))
    assert main(["render", str(scene_path), "-o", str(tmp_path / "o.png"), "--size", "100000x100000"]) == 2
    line = _one_line_error(capsys.readouterr().err)
    assert line.startswith("diffenv render: error: ") and "100000" in line, line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "exc,status",
    [(PermissionError(13, "Permission denied"), 2), (OSError(28, "No space left on device"), 1)],
    ids=["EACCES", "ENOSPC"],
)
def test_render_unwritable_output_names_the_file_not_the_temporary(scene_path, tmp_path, capsys, monkeypatch, fake_render, exc, status):
    out = tmp_path / "out.png"
    monkeypatch.setattr("os.replace", _raises(exc))
    assert main(["render", str(scene_path), "-o", str(out)]) == status
    line = _one_line_error(capsys.readouterr().err)
    assert line == f"diffenv render: error: {out}: cannot write ({exc.strerror})"
    assert list(tmp_path.iterdir()) == []  # neither the output nor the temporary file


@pytest.mark.parametrize("where", ["render", "write"])
def test_render_interrupted_is_one_line_and_leaves_nothing(scene_path, tmp_path, capsys, monkeypatch, fake_render, where):
    out = tmp_path / "out.png"
    if where == "render":
        monkeypatch.setattr(diffenv, "render", _raises(KeyboardInterrupt()))
    else:
        monkeypatch.setattr("os.replace", _raises(KeyboardInterrupt()))
    assert main(["render", str(scene_path), "-o", str(out)]) == 130
    assert _one_line_error(capsys.readouterr().err) == "diffenv render: interrupted"
    assert list(tmp_path.iterdir()) == []
