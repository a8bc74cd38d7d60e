"""One-line errors of the command line (usage errors, the exit statuses of ``main``) and the file
writing beneath every command (``diffenv.images``: atomic writes, the up-front output checks,
``read_image(channels=None)``).

Nothing here renders: the parser fails before any command runs, and the writes are of small arrays.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

import diffenv
import diffenv_cli.main
from diffenv.images import check_image_path, check_output_path, read_image, write_bytes_atomic, write_image
from diffenv_cli.main import main


def _run(argv):
    """``main(argv)`` in-process: ``(exit status, stdout, stderr)``; argparse's SystemExit is an exit status."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code
    return rc, out.getvalue(), err.getvalue()


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# -- usage errors: one line, "PROG: error: MESSAGE (see PROG --help)", exit 2 -------------------------
USAGE_CASES = [
    ([], "diffenv", "the following arguments are required: command"),
    (["paint"], "diffenv", "invalid choice: 'paint'"),
    (["render"], "diffenv render", "the following arguments are required: scene, -o/--output"),
    (["render", "s.json", "-o"], "diffenv render", "-o/--output: expected one argument"),
    (["render", "s.json", "-o", "o.png", "--size", "0x5"], "diffenv render", "--size: expected WIDTHxHEIGHT with positive integers"),
    (["render", "s.json", "-o", "o.png", "--size", "wide"], "diffenv render", "got 'wide'"),
    (["render", "s.json", "-o", "o.png", "--spp", "0"], "diffenv render", "--spp: expected a positive integer, got '0'"),
    (["render", "s.json", "-o", "o.png", "--spp", "1.5"], "diffenv render", "--spp: expected a positive integer, got '1.5'"),
    (["render", "s.json", "-o", "o.png", "--camera", "-1"], "diffenv render", "--camera: expected an index 0, 1, 2, ..., got '-1'"),
    (["render", "s.json", "-o", "o.png", "--filter", "cubic"], "diffenv render", "--filter: invalid choice: 'cubic'"),
    (["render", "s.json", "-o", "o.png", "--bogus"], "diffenv render", "unrecognized arguments: --bogus"),
    (["export-glsl", "r.json", "-o", "d", "--camera", "x"], "diffenv export-glsl", "--camera: expected an index"),
    (["view", "r.json", "--timeout", "0"], "diffenv view", "--timeout: expected a positive number, got '0'"),
    (["view", "r.json", "--timeout", "nan"], "diffenv view", "--timeout: expected a positive number"),
    (["view", "r.json", "--size", "3x-4"], "diffenv view", "--size: expected WIDTHxHEIGHT"),
    (["bench", "--size", "0"], "diffenv bench", "--size: expected a positive integer, got '0'"),
    (["bench", "--repeats", "0"], "diffenv bench", "--repeats: expected a positive integer, got '0'"),
    (["bench", "--what", "both"], "diffenv bench", "--what: invalid choice: 'both'"),
    (["fit", "f", "--init", "eta"], "diffenv fit", "--init: expected NAME=VALUE"),
    (["fit", "f", "--init", "eta=a"], "diffenv fit", "--init: expected numbers after 'eta='"),
    (["fit", "f", "--fix", "eta=inf"], "diffenv fit", "--fix: expected finite numbers after 'eta='"),
    (["fit", "f", "--fix", "=0.5"], "diffenv fit", "--fix: expected NAME=VALUE with a name before '='"),
]


@pytest.mark.parametrize("argv,prog,fragment", USAGE_CASES, ids=[" ".join(a) or "(none)" for a, _, _ in USAGE_CASES])
def test_usage_errors_are_one_line(argv, prog, fragment, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, out, err = _run(argv)
    line = _one_line(err)
    assert rc == 2 and out == ""
    assert line.startswith(f"{prog}: error: ") and line.endswith(f"(see {prog} --help)"), line
    assert fragment in line, line
    assert ": argument " not in line  # argparse's "argument -o/--output:" reads as the option alone
    assert list(tmp_path.iterdir()) == []


def test_every_subparser_is_a_one_line_parser():
    p = diffenv_cli.main.build_parser()
    assert isinstance(p, diffenv_cli.main.OneLineParser)
    assert set(p.subcommands) == {"render", "fit", "export-glsl", "view", "bench"}
    assert all(isinstance(s, diffenv_cli.main.OneLineParser) for s in p.subcommands.values())


@pytest.mark.parametrize("argv", [["--help"], ["render", "--help"], ["view", "--help"]])
def test_help_is_still_the_full_argparse_help(argv):
    rc, out, err = _run(argv)
    assert rc == 0 and err == ""
    assert out.startswith(f"usage: diffenv{' ' + argv[0] if len(argv) > 1 else ''}") and "options:" in out
    assert len(out.splitlines()) > 5


def test_console_script_usage_error_is_one_line():
    r = subprocess.run(
        [sys.executable, "-m", "diffenv_cli", "render", "x.json", "-o", "y.png", "--size", "0x5"], capture_output=True, text=True
    )
    assert r.returncode == 2
    assert _one_line(r.stderr) == (
        "diffenv render: error: --size: expected WIDTHxHEIGHT with positive integers (e.g. 64x48), got '0x5' (see diffenv render --help)"
    )


# -- exit statuses of main: 2 bad input, 1 the machine, 130 interrupted, a bug keeps its traceback -----
def _fake_command(exc):
    def run(args):
        raise exc

    return run


@pytest.mark.parametrize(
    "exc,status",
    [
        (diffenv.InputError("expected a number", path="s.json", field="x"), 2),
        (FileExistsError("o.png: exists (use --force to overwrite)"), 2),
        (FileNotFoundError("o.png: folder d does not exist"), 2),
        (NotADirectoryError("o.png: f is a file, not a folder"), 2),
        (IsADirectoryError("d: is a folder"), 2),
        (PermissionError("o.png: cannot write (Permission denied)"), 2),
        (OSError("o.png: cannot write (No space left on device)"), 1),
    ],
    ids=["InputError", "FileExistsError", "FileNotFoundError", "NotADirectoryError", "IsADirectoryError", "PermissionError", "ENOSPC"],
)
def test_main_maps_errors_to_one_line_and_a_status(monkeypatch, tmp_path, exc, status):
    monkeypatch.setattr("diffenv_cli.bench._cmd_bench", _fake_command(exc))
    rc, _, err = _run(["bench"])
    assert rc == status
    assert _one_line(err) == f"diffenv bench: error: {exc}"


def test_main_interrupted_is_one_line_and_130(monkeypatch):
    monkeypatch.setattr("diffenv_cli.bench._cmd_bench", _fake_command(KeyboardInterrupt()))
    rc, _, err = _run(["bench"])
    assert rc == 130 and _one_line(err) == "diffenv bench: interrupted"


@pytest.mark.parametrize("where", ["host", "device"])
def test_out_of_memory_is_one_line_and_1(monkeypatch, where):
    import jax.errors

    exc = MemoryError() if where == "host" else jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 400 GiB")
    monkeypatch.setattr("diffenv_cli.bench._cmd_bench", _fake_command(exc))
    rc, _, err = _run(["bench"])
    assert rc == 1 and _one_line(err) == f"diffenv bench: error: out of memory on the {where}: try a smaller --size, --spp or cube map"


def test_a_bug_is_not_hidden_as_an_error_line(monkeypatch):
    monkeypatch.setattr("diffenv_cli.bench._cmd_bench", _fake_command(ZeroDivisionError("a bug")))
    with pytest.raises(ZeroDivisionError):
        main(["bench"])


# -- read_image(channels=None): the channels as stored -----------------------------------------------
@pytest.mark.parametrize("c", [1, 2, 3, 4])
def test_read_image_channels_none_keeps_the_stored_channels(tmp_path, c):
    a = (np.arange(4 * 5 * c).reshape(4, 5, c) * 7 % 256).astype(np.uint8)
    p = tmp_path / f"c{c}.png"
    iio.imwrite(p, a[..., 0] if c == 1 else a)
    img = read_image(p, channels=None)
    assert img.shape == (4, 5, c) and img.dtype == np.float64
    np.testing.assert_array_equal(img, a / 255.0)
    # linear=True decodes the colour channels only: alpha is coverage and stays as stored.
    lin = read_image(p, channels=None, linear=True)
    n_colour = c - 1 if c in (2, 4) else c
    np.testing.assert_allclose(lin[..., :n_colour], diffenv.images.srgb_to_linear(a[..., :n_colour] / 255.0))
    np.testing.assert_array_equal(lin[..., n_colour:], a[..., n_colour:] / 255.0)


def test_read_image_default_channels_are_unchanged(tmp_path):
    rgba = np.random.default_rng(0).integers(0, 256, (3, 4, 4), dtype=np.uint8)
    iio.imwrite(tmp_path / "rgba.png", rgba)
    iio.imwrite(tmp_path / "grey.png", rgba[..., 0])
    iio.imwrite(tmp_path / "ga.png", rgba[..., :2])
    np.testing.assert_array_equal(read_image(tmp_path / "rgba.png"), rgba[..., :3] / 255.0)
    np.testing.assert_array_equal(read_image(tmp_path / "grey.png"), np.repeat(rgba[..., :1] / 255.0, 3, axis=-1))
    np.testing.assert_allclose(read_image(tmp_path / "rgba.png", channels=1)[..., 0], (rgba[..., :3] / 255.0).mean(-1))
    with pytest.raises(diffenv.InputError, match="ga.png: expected 1, 3 or 4 channels"):
        read_image(tmp_path / "ga.png")  # grey+alpha: only channels=None reads it
    with pytest.raises(ValueError, match="channels must be 1, 3 or None"):
        read_image(tmp_path / "rgba.png", channels=4)
    with pytest.raises(diffenv.InputError, match="is a folder"):
        read_image(tmp_path)


# -- writes: atomic, named by the requested path, nothing left behind --------------------------------
def _listing(d: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


@pytest.mark.parametrize(
    "target,exc",
    [
        ("tempfile.mkstemp", PermissionError(errno.EACCES, "Permission denied")),
        ("os.replace", PermissionError(errno.EACCES, "Permission denied")),
        ("os.replace", OSError(errno.ENOSPC, "No space left on device")),
        ("os.chmod", OSError(errno.EROFS, "Read-only file system")),
    ],
    ids=["mkstemp-EACCES", "replace-EACCES", "replace-ENOSPC", "chmod-EROFS"],
)
def test_a_failed_write_names_the_requested_file_and_leaves_nothing(tmp_path, monkeypatch, target, exc):
    out = tmp_path / "x.png"
    out.write_bytes(b"precious")
    before = _listing(tmp_path)
    monkeypatch.setattr(target, lambda *a, **k: (_ for _ in ()).throw(exc))
    with pytest.raises(type(exc)) as info:
        write_image(out, np.zeros((2, 2, 3)), force=True)
    msg = str(info.value)
    assert msg.startswith(f"{out}: cannot write (") and exc.strerror in msg and ".tmp" not in msg and "\n" not in msg
    assert info.value.errno == exc.errno
    monkeypatch.undo()
    assert _listing(tmp_path) == before  # the old file intact, no temporary file


def test_an_interrupted_write_leaves_nothing(tmp_path, monkeypatch):
    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr("os.replace", interrupt)
    with pytest.raises(KeyboardInterrupt):
        write_bytes_atomic(tmp_path / "rows.json", b"{}")
    monkeypatch.undo()
    assert list(tmp_path.iterdir()) == []


def test_write_errors_for_folders_and_files_in_the_way(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(NotADirectoryError, match="afile is a file, not a folder"):
        write_bytes_atomic(tmp_path / "afile" / "sub" / "x.png", b"")
    with pytest.raises(IsADirectoryError, match="is a folder"):
        write_bytes_atomic(tmp_path, b"", force=True)
    with pytest.raises(FileExistsError, match="afile: exists"):
        write_bytes_atomic(tmp_path / "afile", b"")
    write_bytes_atomic(tmp_path / "new" / "deep" / "x.bin", b"ok")  # the library still makes missing folders
    assert (tmp_path / "new" / "deep" / "x.bin").read_bytes() == b"ok"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "new"]


def test_written_files_get_the_usual_mode(tmp_path):
    umask = os.umask(0o022)
    try:
        write_image(tmp_path / "x.png", np.zeros((2, 2, 3)))
    finally:
        os.umask(umask)
    assert (tmp_path / "x.png").stat().st_mode & 0o777 == 0o644


@pytest.mark.parametrize("suffix", [".png", ".jpg", ".bmp", ".tif", ".tiff", ".npy"])
def test_write_image_formats_round_trip(tmp_path, suffix):
    img = np.linspace(0, 1, 2 * 3 * 3).reshape(2, 3, 3)
    write_image(tmp_path / f"x{suffix}", img)
    back = read_image(tmp_path / f"x{suffix}")
    assert back.shape == (2, 3, 3)
    if suffix != ".jpg":  # lossy
        np.testing.assert_allclose(back, img, atol=1e-7 if suffix == ".npy" else 0.5 / 255)


@pytest.mark.parametrize("suffix, module", [(".exr", "OpenEXR"), (".hdr", "cv2")])
def test_hdr_without_its_library_is_an_input_error_before_any_work(tmp_path, monkeypatch, suffix, module):
    monkeypatch.setitem(sys.modules, module, None)  # import fails as if not installed
    with pytest.raises(diffenv.InputError, match=rf"x\{suffix}: -o: {suffix} files need the .* package: pip install 'diffenv\[hdr\]'"):
        check_image_path(tmp_path / f"x{suffix}", field="-o")
    with pytest.raises(diffenv.InputError, match=rf"{suffix} files need"):
        write_image(tmp_path / f"x{suffix}", np.zeros((2, 2, 3)))
    assert list(tmp_path.iterdir()) == []


def test_check_output_path(tmp_path):
    (tmp_path / "afile").write_text("x")
    (tmp_path / "old.png").write_text("x")
    assert check_output_path(tmp_path / "new.png", suffixes=(".png",)) == tmp_path / "new.png"
    assert check_output_path(tmp_path / "old.png", force=True) == tmp_path / "old.png"
    cases = [
        (
            dict(path=tmp_path / "x.txt", suffixes=(".png", ".npy"), field="-o"),
            diffenv.InputError,
            "x.txt: -o: unsupported output format '.txt'",
        ),
        (dict(path=tmp_path / "x", suffixes=(".png",), field="--plot"), diffenv.InputError, "--plot: expected a .png path, got no suffix"),
        (dict(path=tmp_path, suffixes=(".png",)), IsADirectoryError, "is a folder"),
        (dict(path=tmp_path / "old.png"), FileExistsError, "old.png: exists (use --force"),
        (dict(path=tmp_path / "no" / "x.png"), FileNotFoundError, f"folder {tmp_path / 'no'} does not exist"),
        (dict(path=tmp_path / "afile" / "x.png"), NotADirectoryError, f"{tmp_path / 'afile'} is a file, not a folder"),
        (dict(path=tmp_path / "afile" / "a" / "x.png"), NotADirectoryError, "is a file, not a folder"),
    ]
    for kw, exc, fragment in cases:
        with pytest.raises(exc) as info:
            check_output_path(kw.pop("path"), **kw)
        assert fragment in str(info.value) and "\n" not in str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "old.png"]  # nothing created


def test_check_output_path_refuses_a_folder_without_write_permission(tmp_path, monkeypatch):
    # As root, chmod does not stop writes: os.access is what the check asks, so ask it to say no.
    monkeypatch.setattr(os, "access", lambda p, mode: False)
    with pytest.raises(PermissionError, match="cannot write in folder"):
        check_output_path(tmp_path / "x.png")


# -- an input file that is not one -------------------------------------------------------------------
def test_check_input_file(tmp_path):
    from diffenv_cli.argtypes import check_input_file

    (tmp_path / "empty.json").write_text("")
    (tmp_path / "ok.json").write_text(json.dumps({}))
    assert check_input_file(tmp_path / "ok.json") == tmp_path / "ok.json"
    for p, fragment in [
        (tmp_path, "is a folder, expected a scene file"),
        (tmp_path / "nope.json", "nope.json: not found (expected a scene file)"),
        (tmp_path / "empty.json", "empty.json: empty file, expected a scene file"),
    ]:
        with pytest.raises(diffenv.InputError) as info:
            check_input_file(p, "a scene file")
        assert fragment in str(info.value)
