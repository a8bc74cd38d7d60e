"""``diffenv export-glsl`` and ``diffenv view``: the command-line layer over :mod:`diffenv.glsl`.

Both read RESULT_OR_SCENE with :func:`load_target` (a scene file, or a fit's ``result.json`` on
its scene); ``view --snapshot`` renders the page in headless Chromium (:mod:`diffenv_cli.browser`).
"""

from __future__ import annotations

import os
from pathlib import Path

from .argtypes import size_arg

__all__ = ["load_target", "register"]


# ------------------------------------------------------------------------------------------------
# Reading a scene file or a fit result
# ------------------------------------------------------------------------------------------------
def load_target(path, scene_path=None, *, camera: int = 0, size=None, interfaces=None):
    """Read RESULT_OR_SCENE: ``(scene, params, stderr, source, fitted)``.

    A scene JSON (it has ``camera`` or ``cameras``) gives its own model and parameters. A fit's
    ``result.json`` (``{"model", "params", "stderr", ...}``) gives the fitted ones, on the scene
    of ``scene_path``, else ``scene.json`` beside it or in the folder above (``diffenv fit``
    writes FOLDER/fit/result.json by default).
    """
    import diffenv
    from diffenv import InputError, Scene
    from diffenv.scene import read_json

    path = Path(path)
    obj = read_json(path)
    if not isinstance(obj, dict):
        raise InputError("expected a JSON object (a scene file or a fit's result.json)", path=path)
    over = {"width": size[0] if size else None, "height": size[1] if size else None, "interfaces": interfaces}
    is_scene = "camera" in obj or "cameras" in obj
    if is_scene:
        if scene_path is not None:
            raise InputError("--scene applies to a fit's result.json only; this is a scene file", path=path)
        sf = diffenv.load_scene(path, **over)
        model, params, stderr, fitted = sf.model, sf.params, None, False
    elif "model" in obj and "params" in obj:
        if scene_path is None:
            cands = [path.parent / "scene.json", path.parent.parent / "scene.json"]
            found = [c for c in cands if c.is_file()]
            if not found:
                raise InputError("no scene.json beside the result or in the folder above it; give it with --scene", path=path)
            scene_path = found[0]
        sf = diffenv.load_scene(scene_path, **over)
        model = obj["model"]
        if not isinstance(model, str) or model not in diffenv.MODELS:
            raise InputError(f"expected one of {sorted(diffenv.MODELS)}, got {model!r}", path=path, field="model")
        params = diffenv.make_params(model, obj["params"], source=path)
        stderr = obj.get("stderr") if isinstance(obj.get("stderr"), dict) else None
        fitted = True
    else:
        raise InputError("neither a scene file (no 'camera'/'cameras') nor a fit result (no 'model' and 'params')", path=path)
    if not 0 <= camera < len(sf.scenes):
        raise InputError(f"camera index {camera} out of range (the scene has {len(sf.scenes)})", field="--camera")
    sc = sf.scenes[camera]
    if sc.model != model:
        sc = Scene(sc.camera, sc.geometry, sc.envmap, model, filter=sc.filter, edges=sc.edges, tir=sc.tir, interfaces=sc.interfaces,
                   max_bounces=sc.max_bounces, exit=sc.exit, lod=sc.lod, lights=sc.lights)  # fmt: skip
    return sc, params, stderr, str(path), fitted


# ------------------------------------------------------------------------------------------------
# Commands
# ------------------------------------------------------------------------------------------------
def _x64():
    # Fitted values are float64 in result.json: keep them so (as `diffenv fit` computes).
    import jax

    jax.config.update("jax_enable_x64", True)


def _write(path, data: bytes, force: bool) -> None:
    from diffenv.images import write_bytes_atomic

    write_bytes_atomic(path, data, force=force)
    # write_bytes_atomic's temporary file is created 0600 (mkstemp); give the output the usual mode.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def _cmd_export(args) -> int:
    _x64()
    from diffenv.glsl import export_glsl

    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not args.force:
        raise FileExistsError(f"{out}: exists and is not empty (use --force to overwrite)")
    scene, params, stderr, source, fitted = load_target(args.input, args.scene, camera=args.camera)
    files = export_glsl(scene, params, stderr=stderr, source=source, fitted=fitted, envmap=not args.no_envmap)
    for rel, data in files.items():
        _write(out / rel, data.encode("utf-8") if isinstance(data, str) else data, True)
    if not args.quiet:
        n = sum(1 for k in files if k.endswith((".vert", ".frag")))
        print(f"wrote {out}/ ({n} shader files in glsl300es/ and glsl330/, README.md, params.json; model {scene.model})")
    return 0


def _cmd_view(args) -> int:
    import numpy as np

    _x64()
    from diffenv import InputError
    from diffenv.glsl import viewer_html

    from .browser import ChromiumError, snapshot_images

    if args.output is None and args.snapshot is None:
        raise InputError("give -o PAGE.html, --snapshot OUT.png, or both", field="view")
    for p in (args.output, args.snapshot):
        if p is not None and Path(p).exists() and not args.force:
            raise FileExistsError(f"{p}: exists (use --force to overwrite)")
    scene, params, stderr, source, fitted = load_target(args.input, args.scene, camera=args.camera, interfaces=args.interfaces)
    w, h = args.size if args.size else (None, None)
    if args.output is not None:
        page = viewer_html(scene, params, stderr=stderr, source=source, width=w, height=h)
        _write(args.output, page.encode("utf-8"), args.force)
        if not args.quiet:
            print(f"wrote {args.output} (model {scene.model}; open it in a browser with WebGL2)")
    if args.snapshot is not None:
        if w is not None:
            scene = _resized(scene, w, h)
        page = viewer_html(scene, params, stderr=stderr, source=source, snapshot=[scene.model])
        try:
            img = snapshot_images(page, timeout=args.timeout)[scene.model]
        except ChromiumError as e:
            raise InputError(str(e), field="--snapshot") from None
        if Path(args.snapshot).suffix.lower() != ".png":
            raise InputError("the snapshot is written as PNG: name it *.png", field="--snapshot")
        import imageio.v3 as iio

        _write(args.snapshot, iio.imwrite("<bytes>", np.ascontiguousarray(img, np.uint8), extension=".png"), args.force)
        if not args.quiet:
            print(f"wrote {args.snapshot} ({img.shape[1]}x{img.shape[0]}, headless Chromium WebGL2)")
    return 0


def _resized(scene, w, h):
    import equinox as eqx

    return eqx.tree_at(lambda s: s.camera, scene, scene.camera.with_size(w, h))


def register(sub) -> None:
    """Add the ``export-glsl`` and ``view`` subcommands to ``sub`` (an ``argparse`` subparsers object)."""
    e = sub.add_parser(
        "export-glsl",
        help="write the lecture's GLSL programs with a scene's or fit's values",
        description="Write the lecture's vertex and fragment programs (mirror, glass, fresnel, dispersion, glossy) and the "
        "viewer's ray caster, in GLSL ES 3.00 and GLSL 3.30, with the material values written in, plus README.md.",
    )
    e.add_argument("input", metavar="RESULT_OR_SCENE", help="a scene JSON file or a fit's result.json")
    e.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder")
    e.add_argument("--scene", default=None, help="the scene of a result.json (default: scene.json beside it or one folder up)")
    e.add_argument("--camera", type=int, default=0, help="which camera of a multi-view scene (default 0)")
    e.add_argument("--no-envmap", action="store_true", help="do not write the cube-map faces (envmap/*.png)")
    e.add_argument("--force", action="store_true", help="write into an existing, non-empty folder")
    e.add_argument("-q", "--quiet", action="store_true", help="print nothing on success")
    e.set_defaults(func=_cmd_export)

    v = sub.add_parser(
        "view",
        help="write a WebGL2 viewer page (and optionally a headless snapshot)",
        description="Write one self-contained HTML page (WebGL2) showing the object with its material in the environment: "
        "orbit, zoom, model switch, parameter sliders. --snapshot renders it in headless Chromium at the scene camera.",
    )
    v.add_argument("input", metavar="RESULT_OR_SCENE", help="a scene JSON file or a fit's result.json")
    v.add_argument("-o", "--output", default=None, metavar="PAGE.html", help="the HTML page to write")
    v.add_argument(
        "--snapshot", default=None, metavar="OUT.png", help="render at the scene camera in headless Chromium; write an 8-bit PNG"
    )
    v.add_argument("--size", type=size_arg, default=None, help="snapshot size WIDTHxHEIGHT (default: the camera's)")
    v.add_argument("--scene", default=None, help="the scene of a result.json (default: scene.json beside it or one folder up)")
    v.add_argument("--camera", type=int, default=0, help="which camera of a multi-view scene (default 0)")
    v.add_argument("--interfaces", type=int, choices=[1, 2], default=None, help="refracting interfaces (overrides the scene)")
    v.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for Chromium (default 120)")
    v.add_argument("--force", action="store_true", help="overwrite existing outputs")
    v.add_argument("-q", "--quiet", action="store_true", help="print nothing on success")
    v.set_defaults(func=_cmd_view)
