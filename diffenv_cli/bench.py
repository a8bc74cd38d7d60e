"""``diffenv bench``: the command-line layer over :mod:`diffenv_cli.harness` (no numerics here)."""

from __future__ import annotations

import json
import sys

from .argtypes import positive_int

__all__ = ["register"]


def _cmd_bench(args) -> int:
    from diffenv import InputError
    from diffenv.images import check_output_path, write_bytes_atomic

    # Refuse before measuring anything: a sweep takes minutes, a refusal should not.
    if args.plot:
        check_output_path(args.plot, force=args.force, suffixes=(".png",), field="--plot")
    if args.json:
        check_output_path(args.json, force=args.force, suffixes=(".json",), field="--json")
    if args.plot and args.what == "physical":
        raise InputError("the plot draws the render and fit sweeps: use --what render, fit or all", field="--plot")
    if args.plot:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise InputError("plotting needs matplotlib: pip install 'diffenv[plot]'", field="--plot") from None
    from . import harness

    def progress(i, n, name):
        if not args.quiet:
            print(f"\r  [{i + 1}/{n}] {name:<28s}", end="", file=sys.stderr, flush=True)

    render_rows = fit_rows = physical = None
    out = []
    if args.what in ("render", "all"):
        setup = harness.RenderSetup.default(quick=args.quick, size=args.size, repeats=args.repeats)
        render_rows = harness.render_sweep(setup, progress=progress)
        out.append(f"## render\n\n{setup.describe()}\n\n{harness.format_table(render_rows)}\n")
    if args.what in ("fit", "all"):
        setup = harness.FitSetup.default(quick=args.quick, size=args.size, repeats=args.repeats)
        fit_rows = harness.fit_sweep(setup, progress=progress)
        out.append(f"## fit\n\n{setup.describe()}\n\n{harness.format_table(fit_rows)}\n")
    if args.what in ("physical", "all"):
        setup = harness.PhysicalSetup.default(quick=args.quick, size=args.size, repeats=args.repeats)
        physical = {"fits": harness.physical_fit_rows(setup, progress=progress), "renders": harness.physical_render_rows(setup)}
        out.append(f"## physical fits\n\n{setup.describe()}\n\n{harness.format_physical(physical['fits'], physical['renders'])}\n")
    if not args.quiet:
        print(file=sys.stderr)
    note = harness.machine_note()  # once: the header, the JSON and the plot title agree
    print(f"# diffenv bench{' --quick' if args.quick else ''}\n\n{note}\n")
    print("\n".join(out))
    if args.json:
        data = {"machine": note, "render": render_rows, "fit": fit_rows, "physical": physical}
        write_bytes_atomic(args.json, (json.dumps(data, indent=1) + "\n").encode(), force=args.force)
        print(f"wrote {args.json}")
    if args.plot:
        write_bytes_atomic(args.plot, harness.plot(render_rows, fit_rows, title=note), force=args.force)
        print(f"wrote {args.plot}")
    return 0


def register(sub) -> None:
    """Add the ``bench`` subcommand to ``sub`` (an ``argparse`` subparsers object)."""
    p = sub.add_parser(
        "bench",
        help="measure speed against accuracy (render and fit sweeps)",
        description=(
            "Vary one rendering or fitting knob at a time from a base configuration, measure compile time, "
            "steady-state time, memory and error against a float64 reference, and print markdown tables with the "
            "Pareto front."
        ),
    )
    p.add_argument("--quick", action="store_true", help="tiny sizes and a subset of knobs (under a minute for render)")
    p.add_argument(
        "--what",
        choices=["render", "fit", "physical", "all"],
        default="render",
        help="which sweep (default render); physical: the two-interface dispersion and dielectric fits of two views, cold and steady",
    )
    p.add_argument(
        "--size",
        type=positive_int,
        default=None,
        help="base image width = height (default 256 render / 64 fit / 96 physical; quick 32 / 24 / 32)",
    )
    p.add_argument("--repeats", type=positive_int, default=None, help="steady-state repeats per configuration")
    p.add_argument("--plot", default=None, metavar="PATH.png", help="write the speed/accuracy plot (needs matplotlib)")
    p.add_argument("--json", default=None, metavar="PATH.json", help="write the raw rows as JSON")
    p.add_argument("--force", action="store_true", help="overwrite existing --plot / --json files")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=_cmd_bench)
