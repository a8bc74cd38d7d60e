"""Tests of the benchmark harness (``diffenv_cli.harness``: timing, tables, sweeps) and ``diffenv bench``.

No timing is asserted anywhere (the CI machine is shared); the tests check the Pareto front on
hand-made points, the table's columns, that a small render sweep measures finite errors in the
right order, and the CLI's outputs and refusals.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from diffenv_cli import harness
from diffenv_cli.main import main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# -- the timing loop ---------------------------------------------------------------------------
def test_time_calls_runs_the_first_calls_then_rotated_rounds():
    calls = []
    fns = {"a": lambda: calls.append("a") or 1, "b": lambda: calls.append("b") or 2, "c": lambda: calls.append("c") or 3}
    synced = []
    t = harness.time_calls(fns, 4, sync=synced.append)
    # first calls in order, then rounds that each start one function later
    assert calls == ["a", "b", "c"] + ["a", "b", "c"] + ["b", "c", "a"] + ["c", "a", "b"] + ["a", "b", "c"]
    assert synced == [{"a": 1, "b": 2, "c": 3}[k] for k in calls]  # every call synchronised with its own output
    assert list(t) == ["a", "b", "c"]
    assert (t["a"].result, t["b"].result, t["c"].result) == (1, 2, 3)
    for v in t.values():
        assert v.first_s >= 0 and len(v.times_s) == 4
        assert v.min_s <= v.q1_s <= v.median_s <= v.q3_s <= v.max_s
    assert harness.time_calls({}, 2) == {}
    with pytest.raises(ValueError):
        harness.time_calls(fns, -1)
    with pytest.raises(ValueError):
        harness.time_calls(fns, 1, settle=-1)


def test_time_calls_settles_each_function_before_timing_it():
    calls = []
    fns = {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}
    t = harness.time_calls(fns, 2, sync=lambda _: None, settle=2)
    # first calls, then per round and function two untimed calls before the timed one
    assert calls == ["a", "b"] + ["a"] * 3 + ["b"] * 3 + ["b"] * 3 + ["a"] * 3
    assert all(len(v.times_s) == 2 for v in t.values())


def test_time_call_passes_arguments_and_keeps_the_first_result():
    seen = []
    t = harness.time_call(lambda x, y=0: seen.append((x, y)) or x + y, 2, y=3, repeats=2)
    assert seen == [(2, 3)] * 3 and t.result == 5 and len(t.times_s) == 2


def test_timing_statistics_series_and_empty():
    t = harness.Timing(9.0, (3.0, 1.0, 2.0, 4.0))
    assert (t.median_s, t.min_s, t.max_s, t.spread_s) == (2.5, 1.0, 4.0, 3.0)
    assert (t.q1_s, t.q3_s) == (1.75, 3.25)  # inclusive quartiles
    assert t.stats() == {"median_s": 2.5, "min_s": 1.0, "max_s": 4.0, "q1_s": 1.75, "q3_s": 3.25, "times_s": [3.0, 1.0, 2.0, 4.0]}
    one = harness.Timing(1.0, (0.5,))
    assert (one.q1_s, one.median_s, one.q3_s, one.spread_s) == (0.5, 0.5, 0.5, 0.0)
    assert all(math.isnan(v) for k, v in harness.Timing(1.0).stats().items() if k != "times_s")
    s = harness.Timing.of_series([5.0, 1.0, 2.0], result="r")
    assert (s.first_s, s.times_s, s.result) == (5.0, (1.0, 2.0), "r")
    with pytest.raises(ValueError):
        harness.Timing.of_series([])


def test_markdown_table():
    assert harness.markdown_table(["a", "b"], [[1, "x"], [2.5, ""]]) == "| a | b |\n|---|---|\n| 1 | x |\n| 2.5 |  |"
    assert harness.markdown_table(["a"], []) == "| a |\n|---|"


def test_the_harness_exports_are_not_shadowed_by_its_modules():
    import importlib
    import types

    for mod in ("timing", "tables", "sweep", "renders", "fits", "figure"):
        importlib.import_module(f"diffenv_cli.harness.{mod}")  # binds the module on the package
    assert [n for n in harness.__all__ if isinstance(getattr(harness, n), types.ModuleType)] == []


def test_the_render_half_of_the_harness_does_not_import_fitting():
    code = "import sys, diffenv_cli.harness.renders, diffenv_cli.harness.figure; assert 'fitting' not in sys.modules, 'fitting'"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr


# -- Pareto front ------------------------------------------------------------------------------
def test_pareto_front_excludes_a_dominated_point():
    # (3, 4) is dominated by (2, 3): slower and worse.
    times = [1.0, 2.0, 3.0, 4.0]
    errors = [5.0, 3.0, 4.0, 1.0]
    assert harness.pareto_front(times, errors) == [0, 1, 3]


def test_pareto_front_ties_keep_the_first_and_drop_weakly_dominated():
    times = [2.0, 1.0, 2.0, 1.0, 3.0]
    errors = [3.0, 5.0, 3.0, 4.0, 3.0]
    # index 2 duplicates index 0 (first kept); index 1 ties index 3 in time with a larger error;
    # index 4 ties index 0 in error and is slower.
    assert harness.pareto_front(times, errors) == [3, 0]
    # The same set in another order gives the same points (by time), deterministically.
    order = [4, 2, 1, 0, 3]
    front = harness.pareto_front([times[i] for i in order], [errors[i] for i in order])
    assert sorted((times[order[i]], errors[order[i]]) for i in front) == [(1.0, 4.0), (2.0, 3.0)]
    assert front == [4, 1]  # (1, 4) is order[4]; of the two (2, 3) the first, order[1]


def test_pareto_front_single_empty_and_non_finite():
    assert harness.pareto_front([7.0], [0.5]) == [0]
    assert harness.pareto_front([], []) == []
    assert harness.pareto_front([1.0, 2.0, 3.0], [math.nan, None, 1.0]) == [2]
    with pytest.raises(ValueError):
        harness.pareto_front([1.0], [1.0, 2.0])


# -- table and plot on hand-made rows ------------------------------------------------------------
def _fake_render_rows():
    rows = []
    for i, (name, knob) in enumerate([("base", "base"), ("filter nearest", "filter"), ("preset fast", "preset")]):
        rows.append(
            {
                "name": name,
                "knob": knob,
                "compile_s": 1.0 + i,
                "median_s": 1e-3 * (3 - i),
                "min_s": 1e-3 * (2.5 - i),
                "max_s": 1e-3 * (3.5 - i),
                "ratio": (3 - i) / 3,
                "peak_mib": None if i == 2 else 1.5,
                "rmse": 0.01 * (i + 1),
                "max_err": 0.1 * (i + 1),
                "front": True,
            }
        )
    return rows


def test_format_table_has_the_columns_and_one_line_per_row():
    text = harness.format_table(_fake_render_rows())
    lines = text.splitlines()
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    assert head == ["config", "knob", "compile s", "median ms", "spread ms", "ratio to base", "peak MiB", "RMSE", "max err", "front"]
    assert lines[1].startswith("|---")
    assert len(lines) == 2 + 3
    assert "| base | base | 1.00 | 3.00 | 2.50..3.50 | 1.00 | 1.5 | 1.00e-02 | 1.00e-01 | * |" in lines
    assert "| - |" in lines[4]  # unknown peak memory is a dash, not "None"


def test_format_table_of_fit_rows():
    rows = [
        {
            "name": "base",
            "knob": "base",
            "first_s": 9.0,
            "median_s": 0.25,
            "min_s": 0.2,
            "max_s": 0.3,
            "ratio": 1.0,
            "error": 1e-3,
            "rmse": 2e-2,
            "steps": 12,
            "front": False,
        }
    ]
    lines = harness.format_table(rows).splitlines()
    assert "param err" in lines[0] and "first s (compile)" in lines[0] and "steady s" in lines[0]
    assert lines[2] == "| base | base | 9.00 | 0.250 | 0.200..0.300 | 1.00 | 1.00e-03 | 2.00e-02 | 12 |  |"


def test_format_physical_tables():
    """``diffenv bench --what physical``: the fits' table (first, steady, spread, eta error) and the
    renders' table (ms and the ratio to one interface), each row as given."""
    fits = [
        {"name": "dielectric 2-interface fit", "first_s": 73.5, "median_s": 6.25, "min_s": 6.0, "max_s": 6.5, "eta_error": 2.2e-16}
        | {"rmse": 2.5e-14, "steps": 5, "evaluations": 5}
    ]
    renders = [{"name": "dispersion interfaces=2", "compile_s": 2.67, "median_s": 0.037, "min_s": 0.0299, "max_s": 0.0383, "ratio": 4.7}]
    text = harness.format_physical(fits, renders).splitlines()
    assert "steady s" in text[0] and "max eta error" in text[0]
    assert text[2] == "| dielectric 2-interface fit | 73.5 | 6.25 | 6.00..6.50 | 2.2e-16 | 2.5e-14 | 5 | 5 |"
    assert text[-1] == "| dispersion interfaces=2 | 2.67 | 37.0 | 29.9..38.3 | 4.70 |"
    assert harness.format_physical(None, None) == ""


def test_plot_returns_a_png_and_needs_matplotlib(monkeypatch):
    pytest.importorskip("matplotlib")
    assert harness.plot(_fake_render_rows()).startswith(PNG_MAGIC)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now raises ImportError
    with pytest.raises(ValueError, match="needs matplotlib"):
        harness.plot(_fake_render_rows())


# -- a small render sweep ----------------------------------------------------------------------
@pytest.mark.slow  # a render sweep; the bench tables themselves are benchmarks/ scripts
def test_small_render_sweep_errors_are_finite_and_ordered():
    """Three configurations of the quick setup (32x32): base, nearest filtering, reference-like.

    Margin: the reference-like point (float64, 16 spp, a 64^2 map box-filtered from the 256^2
    reference map) differs from the reference only by sampling noise (16 vs 64 samples) and the
    map's resolution; it measured RMSE 0.023. Nearest filtering at 1 spp on the 32^2 map carries
    the 1-spp aliasing of the silhouette and refracted checker edges (0.029 on its own, measured
    with the reference's map) plus the coarser map; it measured 0.049, about twice as much. A
    factor 0.75 keeps a real gap while leaving room for small renderer changes.
    """
    setup = harness.RenderSetup.default(quick=True, repeats=1)
    by_name = {c.name: c for c in harness.render_configs(setup)}
    configs = [by_name["base"], by_name["filter nearest"], by_name["reference-like"]]
    rows = harness.render_sweep(setup, configs)
    assert [r["name"] for r in rows] == ["base", "filter nearest", "reference-like"]
    for r in rows:
        for k in ("compile_s", "median_s", "min_s", "max_s", "rmse", "max_err", "ratio"):
            assert math.isfinite(r[k]) and r[k] >= 0, (r["name"], k, r[k])
        assert r["min_s"] <= r["median_s"] <= r["max_s"]
        assert r["rmse"] <= r["max_err"]
        assert r["peak_mib"] is None or r["peak_mib"] > 0
    assert rows[0]["ratio"] == 1.0
    assert (rows[0]["dtype"], rows[1]["filter"]) == ("float32", "nearest")  # read back from the scene rendered
    assert (rows[2]["dtype"], rows[2]["spp"], rows[2]["cube"]) == ("float64", 16, 64)
    ref_like, nearest = rows[2]["rmse"], rows[1]["rmse"]
    assert ref_like < 0.75 * nearest, f"reference-like RMSE {ref_like:.3g} vs nearest {nearest:.3g}: ratio {ref_like / nearest:.2f} > 0.75"
    assert rows[2]["front"]  # the most accurate point is on the front by definition


def test_render_configs_vary_one_knob_from_the_base():
    setup = harness.RenderSetup.default()
    configs = harness.render_configs(setup)
    base = configs[0]
    assert base.knob == "base" and (base.size, base.spp, base.cube, base.dtype) == (256, 1, 256, "float32")
    fields = ("size", "spp", "cube", "filter", "edges", "dtype", "geometry", "interfaces", "cached")
    for c in configs[1:]:
        if c.knob in ("preset", "reference-like"):
            continue
        changed = [f for f in fields if getattr(c, f) != getattr(base, f)]
        assert len(changed) == 1, (c.name, changed)
    assert {c.preset for c in configs if c.knob == "preset"} == {"fast", "balanced", "accurate"}
    assert {c.knob for c in configs} >= {"resolution", "spp", "cube", "filter", "edges", "dtype", "geometry", "interfaces", "geometry pass"}


# -- the CLI -----------------------------------------------------------------------------------
def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as e:  # a usage error (argparse)
            rc = e.code
    return rc, out.getvalue(), err.getvalue()


@pytest.mark.slow
def test_cli_quick_prints_a_table_and_writes_png_and_json(tmp_path):
    png, js = tmp_path / "p.png", tmp_path / "rows.json"
    rc, out, _ = _run(["bench", "--quick", "-q", "--plot", str(png), "--json", str(js)])
    assert rc == 0
    assert "| config | knob | compile s | median ms | spread ms | ratio to base | peak MiB | RMSE | max err | front |" in out
    assert "| base | base |" in out and "| preset accurate | preset |" in out
    assert png.read_bytes().startswith(PNG_MAGIC)
    rows = json.loads(js.read_text())["render"]
    assert all(np.isfinite(r["rmse"]) for r in rows)
    assert not list(tmp_path.glob(".*.tmp"))  # the atomic writes left no temporary files


@pytest.mark.parametrize("flag", ["--plot", "--json"])
def test_cli_refuses_to_overwrite_without_force(tmp_path, flag):
    path = tmp_path / ("p.png" if flag == "--plot" else "rows.json")
    path.write_bytes(b"keep me")
    rc, out, err = _run(["bench", "--quick", flag, str(path)])
    assert rc != 0
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("diffenv bench: error:") and "--force" in lines[0], err
    assert "Traceback" not in err and out == ""
    assert path.read_bytes() == b"keep me"


def test_cli_rejects_a_plot_path_that_is_not_png(tmp_path):
    rc, _, err = _run(["bench", "--quick", "--plot", str(tmp_path / "p.jpg")])
    assert rc != 0 and "expected a .png path" in err
    assert not (tmp_path / "p.jpg").exists()


# -- the fitting sweep -------------------------------------------------------------------------
@pytest.mark.slow
def test_quick_fit_sweep_recovers_eta_and_reports_both_dtypes():
    """Base (float64) and float32 fits of the quick setup (one 24x24 view, local solves).

    The target is a 4-spp area average and the fits render 1 spp, so the Fresnel parameters are
    biased by the silhouette pixels (about 30% at this size, measured); eta is set by the
    refracted image and lands within 1e-2 of the truth (measured 4e-3 at worst).
    """
    setup = harness.FitSetup.default(quick=True)
    configs = [c for c in harness.fit_configs(setup) if c.knob in ("base", "dtype")]
    rows = harness.fit_sweep(setup, configs)
    assert [r["dtype"] for r in rows] == ["float64", "float32"]
    for r in rows:
        assert math.isfinite(r["error"]) and math.isfinite(r["first_s"]) and r["median_s"] > 0
        assert np.max(np.abs(np.asarray(r["params"]["eta"]) - harness.TRUTH["eta"])) < 1e-2, r["params"]
    import jax

    assert jax.config.jax_enable_x64  # restored after the float32 fit


# -- the CLI's bad input: refused before measuring, one line, nothing written ------------------------
def _no_sweep(*args, **kwargs):
    raise AssertionError("the sweep ran before the bad input was refused")


@pytest.mark.parametrize(
    "argv,fragments",
    [
        (["--size", "0"], ["diffenv bench: error: --size: expected a positive integer, got '0' (see diffenv bench --help)"]),
        (["--repeats", "0"], ["--repeats: expected a positive integer, got '0'"]),
        (["--plot", "{t}/x.txt"], ["x.txt: --plot: expected a .png path, got '.txt'"]),
        (["--json", "{t}/rows.txt"], ["rows.txt: --json: expected a .json path, got '.txt'"]),
        (["--json", "{t}/afile/rows.json"], ["afile/rows.json", "afile is a file, not a folder"]),
        (["--json", "{t}/nodir/rows.json"], ["nodir/rows.json: folder", "does not exist"]),
        (["--plot", "{t}"], ["is a folder"]),
        (["--what", "physical", "--plot", "{t}/p.png"], ["--plot: the plot draws the render and fit sweeps: use --what render"]),
    ],
    ids=[
        "size-0",
        "repeats-0",
        "plot-suffix",
        "json-suffix",
        "json-parent-is-a-file",
        "json-no-parent",
        "plot-is-a-folder",
        "plot-physical",
    ],
)
def test_cli_bad_input_is_refused_before_measuring(tmp_path, monkeypatch, argv, fragments):
    monkeypatch.setattr(harness, "render_sweep", _no_sweep)
    (tmp_path / "afile").write_text("x")
    rc, out, err = _run(["bench", "--quick", *[a.format(t=tmp_path) for a in argv]])
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err and out == "", err
    assert all(f in lines[0] for f in fragments), lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_cli_unwritable_json_names_the_file_and_keeps_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(harness, "render_sweep", lambda setup, progress=None: [])
    monkeypatch.setattr("os.replace", lambda *a, **k: (_ for _ in ()).throw(PermissionError(13, "Permission denied")))
    js = tmp_path / "rows.json"
    rc, _, err = _run(["bench", "--quick", "-q", "--json", str(js)])
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines == [f"diffenv bench: error: {js}: cannot write (Permission denied)"]
    assert list(tmp_path.iterdir()) == []


def test_cli_interrupted_sweep_is_one_line_and_writes_nothing(tmp_path, monkeypatch):
    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(harness, "render_sweep", interrupted)
    rc, _, err = _run(["bench", "--quick", "-q", "--json", str(tmp_path / "rows.json")])
    assert rc == 130 and err.strip() == "diffenv bench: interrupted"
    assert list(tmp_path.iterdir()) == []
