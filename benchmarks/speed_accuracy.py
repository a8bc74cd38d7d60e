"""Speed against accuracy of rendering and fitting: tables, the Pareto front, and a plot.

    .venv/bin/python benchmarks/speed_accuracy.py                  # full render + fit sweeps
    .venv/bin/python benchmarks/speed_accuracy.py --what render --size 128
    .venv/bin/python benchmarks/speed_accuracy.py --plot           # also write docs/speed_accuracy.png
    .venv/bin/python benchmarks/speed_accuracy.py --quick          # the smoke test of `diffenv bench --quick`

A thin wrapper over ``diffenv bench`` (diffenv_cli/bench.py, numerics in diffenv_cli/harness/) with
full-size defaults: the render sweep at 256x256 with a 256^2 cube map, one knob at a time
(resolution 64..512, spp 1/4/16, cube 64..512, filter, edges, float32/float64, icospheres of 80 to
5120 triangles, one or two interfaces, cached or per-call geometry pass) and the three presets,
against a float64 16-spp reference with a 1024^2 map; the fitting sweep at 64x64 (solver lm/gn/
dogleg, 32/64/128 views, 4 spp, coarse-to-fine 2,1 and 4,1, float32). The full run takes tens of
minutes on two cores, mostly XLA compilation. Nothing is written unless asked: ``--plot`` writes
``docs/speed_accuracy.png`` (or the path given), ``--json PATH`` the raw rows; existing files need
``--force``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from diffenv_cli.main import main as cli_main  # noqa: E402

DEFAULT_PLOT = Path(__file__).resolve().parents[1] / "docs" / "speed_accuracy.png"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--what", choices=["render", "fit", "all"], default="all", help="which sweep (default all)")
    ap.add_argument("--quick", action="store_true", help="tiny sizes and a subset of knobs")
    ap.add_argument("--size", type=int, default=None, help="base image size (default 256 render, 64 fit)")
    ap.add_argument("--repeats", type=int, default=None, help="steady-state repeats (default 7 render, 2 fit)")
    ap.add_argument(
        "--plot",
        nargs="?",
        const=str(DEFAULT_PLOT),
        default=None,
        metavar="PATH.png",
        help="write the plot (default path docs/speed_accuracy.png)",
    )
    ap.add_argument("--json", default=None, metavar="PATH", help="write the raw rows as JSON")
    ap.add_argument("--force", action="store_true", help="overwrite existing outputs")
    a = ap.parse_args(argv)
    args = ["bench", "--what", a.what]
    for flag, value in (("--size", a.size), ("--repeats", a.repeats), ("--plot", a.plot), ("--json", a.json)):
        if value is not None:
            args += [flag, str(value)]
    args += [f for f, on in (("--quick", a.quick), ("--force", a.force)) if on]
    return cli_main(args)


if __name__ == "__main__":
    sys.exit(main())
