"""``diffenv render SCENE -o IMAGE``: the command-line layer over :func:`diffenv.render` (no numerics here)."""

from __future__ import annotations

import dataclasses

from .argtypes import check_input_file, nonnegative_int, positive_int, size_arg

__all__ = ["register"]


def _cmd_render(args) -> int:
    import numpy as np

    import diffenv
    from diffenv import exported
    from diffenv.images import check_image_path, write_image

    # Every check that costs nothing comes before the scene is loaded and rendered.
    out = check_image_path(args.output, force=args.force, field="-o/--output")
    scene_path = check_input_file(args.scene, "a scene JSON file")
    preset = diffenv.get_preset(args.preset) if args.preset else None
    if args.x64 or (preset is not None and preset.dtype == "float64"):
        import jax

        jax.config.update("jax_enable_x64", True)
    w, h = args.size if args.size else (None, None)
    sf = diffenv.load_scene(scene_path, width=w, height=h, interfaces=args.interfaces)
    n = len(sf.scenes)
    if not 0 <= args.camera < n:
        have = f"the file has {n} camera{'s' if n > 1 else ''}"
        raise diffenv.InputError(
            f"expected a camera index from 0 to {n - 1} ({have}), got {args.camera}", path=scene_path, field="--camera"
        )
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
    img = exported.filter_jit(diffenv.render)(scene, sf.params)
    write_image(out, np.asarray(img), force=args.force)
    if not args.quiet:
        print(f"wrote {out} ({img.shape[1]}x{img.shape[0]}, model {sf.model})")
    return 0


def register(sub) -> None:
    """Add the ``render`` subcommand to ``sub`` (an ``argparse`` subparsers object)."""
    r = sub.add_parser(
        "render", help="render a scene file to an image", description="Render a scene file to PNG (8-bit), EXR/HDR or NPY (float)."
    )
    r.add_argument("scene", help="scene JSON file")
    r.add_argument("-o", "--output", required=True, help="output image (.png, .jpg, .bmp, .tif, .npy; .exr/.hdr with an imageio plugin)")
    r.add_argument("--spp", type=positive_int, default=None, help="samples per pixel (overrides the scene)")
    r.add_argument("--filter", choices=["nearest", "bilinear", "trilinear"], default=None, help="cube-map filter")
    r.add_argument("--edges", choices=["clamp", "seamless"], default=None, help="cube-map edge mode")
    r.add_argument("--interfaces", type=int, choices=[1, 2], default=None, help="refracting interfaces")
    r.add_argument("--size", type=size_arg, default=None, help="image size WIDTHxHEIGHT (overrides the camera)")
    r.add_argument("--camera", type=nonnegative_int, default=0, help="which camera of a multi-view scene (default 0)")
    r.add_argument(
        "--preset",
        choices=["fast", "balanced", "accurate"],
        default=None,
        help="speed/accuracy preset (explicit --spp/--filter/--edges win)",
    )
    r.add_argument("--x64", action="store_true", help="render in float64")
    r.add_argument("--force", action="store_true", help="overwrite an existing output")
    r.add_argument("-q", "--quiet", action="store_true", help="print nothing on success")
    r.set_defaults(func=_cmd_render)
