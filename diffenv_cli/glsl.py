"""``diffenv export-glsl`` and ``diffenv view``: the command-line layer over :mod:`diffenv.glsl`.

Both read RESULT_OR_SCENE with :func:`load_target` (a scene file, or a fit's ``result.json`` on
its scene); ``view --snapshot`` renders the page in headless Chromium (:mod:`diffenv_cli.browser`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from .argtypes import check_input_file, nonnegative_int, positive_float, size_arg

__all__ = ["check_output_folder", "load_target", "register"]


# ------------------------------------------------------------------------------------------------
# Reading a scene file or a fit result
# ------------------------------------------------------------------------------------------------
def load_target(path, scene_path=None, *, camera: int = 0, size=None, interfaces=None):
    """Read RESULT_OR_SCENE: ``(scene, params, stderr, source, fitted)``.

    A scene JSON (it has ``camera`` or ``cameras``) gives its own model and parameters. A fit's
    ``result.json`` (``{"model", "params", "stderr", ...}``) gives the fitted ones, on the scene
    of ``scene_path``, else ``scene.json`` beside it or in the folder above (``diffenv fit``
    writes FOLDER/fit/result.json by default). The result's own fields are checked before its
    scene is loaded.

    Raises:
        diffenv.InputError: a file that is missing, a folder, empty, not JSON or not an object; a
            result of an unknown model, with parameters of the wrong names or shapes, standard
            errors that are not an object, or no scene; a camera index out of range.
    """
    import diffenv
    from diffenv import InputError
    from diffenv.scene import read_json

    path = check_input_file(path, "a scene JSON file or a fit's result.json")
    obj = read_json(path)
    if not isinstance(obj, dict):
        raise InputError(f"expected a JSON object (a scene file or a fit's result.json), got {_json_kind(obj)}", path=path)
    over = {"width": size[0] if size else None, "height": size[1] if size else None, "interfaces": interfaces}
    if "camera" in obj or "cameras" in obj:
        if scene_path is not None:
            raise InputError("--scene applies to a fit's result.json only; this is a scene file", path=path)
        sf = diffenv.load_scene(path, **over)
        model, params, stderr, fitted = sf.model, sf.params, None, False
    elif "model" in obj and "params" in obj:
        model = obj["model"]
        if not isinstance(model, str) or model not in diffenv.MODELS:
            raise InputError(f"expected one of {', '.join(sorted(diffenv.MODELS))}, got {json.dumps(model)}", path=path, field="model")
        params = diffenv.make_params(model, obj["params"], source=path)
        stderr = obj.get("stderr")
        if stderr is not None and not isinstance(stderr, dict):
            raise InputError(
                f"expected an object of standard errors by parameter name, or null, got {_json_kind(stderr)}", path=path, field="stderr"
            )
        if scene_path is None:
            found = [c for c in (path.parent / "scene.json", path.parent.parent / "scene.json") if c.is_file()]
            if not found:
                raise InputError("no scene.json beside the result or in the folder above it; give it with --scene", path=path)
            scene_path = found[0]
        sf = diffenv.load_scene(check_input_file(scene_path, "a scene JSON file"), **over)
        fitted = True
    else:
        raise InputError("neither a scene file (no 'camera'/'cameras') nor a fit result (no 'model' and 'params')", path=path)
    n = len(sf.scenes)
    if not 0 <= camera < n:
        have = f"the scene has {n} camera{'s' if n > 1 else ''}"
        raise InputError(f"expected a camera index from 0 to {n - 1} ({have}), got {camera}", path=sf.path, field="--camera")
    sc = sf.scenes[camera]
    if sc.model != model:
        sc = dataclasses.replace(sc, model=model)  # re-checked by Scene.__check_init__
    return sc, params, stderr, str(path), fitted


def _json_kind(value) -> str:
    """What a JSON value is, in JSON's words (for messages: never a Python repr)."""
    kinds = ((bool, "a boolean"), (dict, "an object"), (list, "an array"), (str, "a string"), ((int, float), "a number"))
    return "null" if value is None else next((w for t, w in kinds if isinstance(value, t)), type(value).__name__)


# ------------------------------------------------------------------------------------------------
# Commands
# ------------------------------------------------------------------------------------------------
def _x64():
    # Fitted values are float64 in result.json: keep them so (as `diffenv fit` computes).
    import jax

    jax.config.update("jax_enable_x64", True)


def check_output_folder(path, *, force: bool) -> Path:
    """Check, before any work, that ``path`` can be the output folder of ``export-glsl``; return it as a ``Path``.

    A new folder (its parent must exist) or an empty one; a non-empty one only with ``force``.

    Raises:
        NotADirectoryError: ``path`` is a file, or a file stands where a folder above it should be.
        FileExistsError: ``path`` is a non-empty folder and ``force`` is false.
        FileNotFoundError: the folder above ``path`` does not exist.
        PermissionError: the folder (or the one above a new one) is not writable.
    """
    out = Path(path)
    if out.is_dir():
        if any(out.iterdir()) and not force:
            raise FileExistsError(f"{out}: exists and is not empty (use --force to write into it)")
        where = out
    elif os.path.lexists(out):
        raise NotADirectoryError(f"{out}: is a file, expected a folder to write the programs into")
    else:
        where = out.parent
        if not where.is_dir():
            if os.path.lexists(where) or any(p.is_file() for p in where.parents):
                raise NotADirectoryError(f"{out}: a file stands where its folder {where} should be")
            raise FileNotFoundError(f"{out}: folder {where} does not exist")
    if not os.access(where, os.W_OK | os.X_OK):
        raise PermissionError(f"{out}: cannot write in folder {where} (permission denied)")
    return out


def _write_folder(out: Path, files: dict) -> None:
    """Write ``{relative path: text or bytes}`` under ``out``: each file atomically, a new folder all at once.

    A new folder is filled under a temporary name beside it and renamed when complete, so an
    error or an interrupt leaves no partial folder; in an existing folder (``--force``) each
    file is replaced atomically.
    """
    import shutil
    import tempfile

    from diffenv.images import write_bytes_atomic

    def fill(folder: Path) -> None:
        for rel, data in files.items():
            write_bytes_atomic(folder / rel, data.encode("utf-8") if isinstance(data, str) else data, force=True)

    if out.is_dir():
        fill(out)
        return
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        fill(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it owner-only (0700); a plain mkdir would not
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _cmd_export(args) -> int:
    from diffenv.glsl import export_glsl

    out = check_output_folder(args.output, force=args.force)
    _x64()
    scene, params, stderr, source, fitted = load_target(args.input, args.scene, camera=args.camera)
    files = export_glsl(scene, params, stderr=stderr, source=source, fitted=fitted, envmap=not args.no_envmap)
    _write_folder(out, files)
    if not args.quiet:
        n = sum(1 for k in files if k.endswith((".vert", ".frag")))
        print(f"wrote {out}/ ({n} shader files in glsl300es/ and glsl330/, README.md, params.json; model {scene.model})")
    return 0


def _cmd_view(args) -> int:
    import numpy as np

    from diffenv import InputError
    from diffenv.glsl import viewer_html
    from diffenv.images import check_output_path, write_bytes_atomic

    from .browser import ChromiumError, require_chromium, snapshot_images

    # Every check that costs nothing comes before the target is loaded and Chromium started.
    if args.output is None and args.snapshot is None:
        raise InputError("nothing to write: give -o PAGE.html, --snapshot OUT.png, or both")
    page_path = snap_path = None
    if args.output is not None:
        page_path = check_output_path(args.output, force=args.force, suffixes=(".html", ".htm"), field="-o/--output")
    if args.snapshot is not None:
        snap_path = check_output_path(args.snapshot, force=args.force, suffixes=(".png",), field="--snapshot")
        try:
            require_chromium()
        except ChromiumError as e:
            raise InputError(str(e), field="--snapshot") from None
    _x64()
    scene, params, stderr, source, fitted = load_target(args.input, args.scene, camera=args.camera, interfaces=args.interfaces)
    w, h = args.size if args.size else (None, None)
    # The camera's size limits apply to the page's canvas too: check them before anything is made.
    shot_scene = _resized(scene, w, h) if args.size else scene
    # Both outputs are made before either is written: a failed snapshot leaves no page behind.
    page = img = None
    if page_path is not None:
        page = viewer_html(scene, params, stderr=stderr, source=source, width=w, height=h)
    if snap_path is not None:
        snap_page = viewer_html(shot_scene, params, stderr=stderr, source=source, snapshot=[scene.model])
        try:
            img = snapshot_images(snap_page, timeout=args.timeout)[scene.model]
        except ChromiumError as e:
            raise InputError(str(e), field="--snapshot") from None
    if page is not None:
        write_bytes_atomic(page_path, page.encode("utf-8"), force=args.force)
        if not args.quiet:
            print(f"wrote {page_path} (model {scene.model}; open it in a browser with WebGL2)")
    if img is not None:
        import imageio.v3 as iio

        write_bytes_atomic(snap_path, iio.imwrite("<bytes>", np.ascontiguousarray(img, np.uint8), extension=".png"), force=args.force)
        if not args.quiet:
            print(f"wrote {snap_path} ({img.shape[1]}x{img.shape[0]}, headless Chromium WebGL2)")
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
    e.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder (new, or empty; its parent must exist)")
    e.add_argument("--scene", default=None, help="the scene of a result.json (default: scene.json beside it or one folder up)")
    e.add_argument("--camera", type=nonnegative_int, default=0, help="which camera of a multi-view scene (default 0)")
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
    v.add_argument("--camera", type=nonnegative_int, default=0, help="which camera of a multi-view scene (default 0)")
    v.add_argument("--interfaces", type=int, choices=[1, 2], default=None, help="refracting interfaces (overrides the scene)")
    v.add_argument("--timeout", type=positive_float, default=120.0, help="seconds to wait for Chromium (default 120)")
    v.add_argument("--force", action="store_true", help="overwrite existing outputs")
    v.add_argument("-q", "--quiet", action="store_true", help="print nothing on success")
    v.set_defaults(func=_cmd_view)
