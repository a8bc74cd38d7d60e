"""The ``diffenv`` command line: a thin layer over the library (no numerics here)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ._cli_types import positive_int, size_arg

__all__ = ["main"]


def _cmd_render(args) -> int:
    import numpy as np

    import diffenv
    from diffenv.images import write_image

    out = Path(args.output)
    if out.exists() and not args.force:
        raise FileExistsError(f"{out}: exists (use --force to overwrite)")
    preset = diffenv.get_preset(args.preset) if args.preset else None
    if args.x64 or (preset is not None and preset.dtype == "float64"):
        import jax

        jax.config.update("jax_enable_x64", True)
    w, h = args.size if args.size else (None, None)
    sf = diffenv.load_scene(args.scene, width=w, height=h, interfaces=args.interfaces)
    if not 0 <= args.camera < len(sf.scenes):
        raise diffenv.InputError(f"camera index {args.camera} out of range (the file has {len(sf.scenes)})", field="--camera")
    import dataclasses

    import equinox as eqx

    scene = sf.scenes[args.camera]
    if preset is not None:
        scene = diffenv.apply_preset(scene, preset)
    # Explicit options win over the preset.
    if args.spp:
        scene = dataclasses.replace(scene, camera=scene.camera.with_spp(args.spp))
    if args.filter:
        scene = dataclasses.replace(scene, filter=args.filter)
    if args.edges:
        scene = dataclasses.replace(scene, edges=args.edges)
    img = eqx.filter_jit(diffenv.render)(scene, sf.params)
    write_image(out, np.asarray(img), force=args.force)
    if not args.quiet:
        print(f"wrote {out} ({img.shape[1]}x{img.shape[0]}, model {sf.model})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="diffenv", description="Differentiable environment-map rendering and material fitting.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render a scene file to an image", description="Render a scene file to PNG (8-bit), EXR/HDR or NPY (float).")
    r.add_argument("scene", help="scene JSON file")
    r.add_argument("-o", "--output", required=True, help="output image (.png, .jpg, .npy, .exr, .hdr)")
    r.add_argument("--spp", type=positive_int, default=None, help="samples per pixel (overrides the scene)")
    r.add_argument("--filter", choices=["nearest", "bilinear", "trilinear"], default=None, help="cube-map filter")
    r.add_argument("--edges", choices=["clamp", "seamless"], default=None, help="cube-map edge mode")
    r.add_argument("--interfaces", type=int, choices=[1, 2], default=None, help="refracting interfaces")
    r.add_argument("--size", type=size_arg, default=None, help="image size WIDTHxHEIGHT (overrides the camera)")
    r.add_argument("--camera", type=int, default=0, help="which camera of a multi-view scene (default 0)")
    r.add_argument("--preset", choices=["fast", "balanced", "accurate"], default=None, help="speed/accuracy preset (explicit --spp/--filter/--edges win)")
    r.add_argument("--x64", action="store_true", help="render in float64")
    r.add_argument("--force", action="store_true", help="overwrite an existing output")
    r.add_argument("-q", "--quiet", action="store_true", help="print nothing on success")
    r.set_defaults(func=_cmd_render)
    _add_more(sub)
    return p


def _add_more(sub) -> None:
    """Subcommands defined in other modules (kept out of this file to keep it thin)."""
    import importlib

    for name in ("_cli_fit", "_cli_glsl", "_cli_bench"):
        try:
            mod = importlib.import_module(f"fitting.{name}")
        except ModuleNotFoundError as e:  # a subcommand module that is not there (yet)
            if e.name != f"fitting.{name}":
                raise
            continue
        mod.register(sub)


def main(argv: list[str] | None = None) -> int:
    """Entry point. Exits non-zero with a one-line message (no traceback) on bad input."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from diffenv import InputError

    try:
        return int(args.func(args) or 0)
    except (InputError, FileExistsError, FileNotFoundError, NotADirectoryError, PermissionError) as e:
        print(f"diffenv {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"diffenv {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
