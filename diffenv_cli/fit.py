"""``diffenv fit FOLDER``: the command-line layer over :func:`fitting.fit` (no numerics here).

Order of work, so that bad input fails before the costly part and nothing a user had is lost:
the output folder is checked first (writable, by a probe file; :mod:`diffenv_cli.fit_output`),
then the fit folder is read and checked (scene, targets, masks, ``truth.json``; with ``--resume``
the previous ``result.json``), then the parameters (``fitting.check_start``), and only then does
the fit run. The result is written through a temporary folder, ``result.json`` last and atomically
(:func:`diffenv_cli.fit_output.write_staged`), with SIGINT and SIGTERM deferred until it is done.
The library's errors are reworded for the command line: ``init.eta`` becomes ``--init eta``,
``scenes[1]`` becomes ``scene.json: cameras[1]``, and so on.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
from pathlib import Path

from .argtypes import name_list, name_value, nonnegative_float, positive_float, positive_int
from .fit_folder import TARGET_NAMES, FitFolder, load_folder
from .fit_output import check_out_folder, remove_stale_tmp, signals_deferred, sigterm_interrupts, write_staged

__all__ = ["TARGET_NAMES", "FitFolder", "load_folder", "register"]


def _for_cli(e, scene_path: Path, images, masks, init_from: Path | None = None):
    """The library's InputError ``e`` reworded for the command line: its option, file and field.

    ``init.NAME`` -> ``--init NAME``, ``fixed.NAME`` -> ``--fix NAME`` (or ``params.NAME`` and
    ``fixed.NAME`` of ``init_from``, a resumed result.json), ``scenes[i]`` -> ``cameras[i]`` of
    scene.json, ``masks[i]`` and ``targets[i]`` -> the image file.
    """
    import re

    from diffenv import InputError

    f, msg = e.field or "", e.message
    if f.startswith("init."):
        if init_from is not None:
            return InputError(msg, path=init_from, field="params." + f[5:])
        return InputError(msg, field="--init " + f[5:])
    if f.startswith("fixed."):
        if init_from is not None:
            return InputError(msg, path=init_from, field=f)
        return InputError(msg, field="--fix " + f[6:])
    m = re.fullmatch(r"(scenes|masks|targets)\[(\d+)\]", f)
    if m:
        i = int(m.group(2))
        if m.group(1) == "scenes":
            return InputError(msg, path=scene_path, field=f"cameras[{i}]")
        if m.group(1) == "masks" and i < len(masks) and masks[i] is not None:
            return InputError(msg, path=masks[i], field=f"cameras[{i}].mask")
        if m.group(1) == "targets" and i < len(images):
            return InputError(msg, path=images[i])
    return e


def _load_previous(path: Path, model: str) -> dict:
    """The result.json ``--resume`` continues: an object of ``model`` with its ``params`` (checked
    by the caller through the fit's own checks) and an optional ``fixed``."""
    from diffenv import InputError

    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"invalid JSON ({getattr(e, 'msg', None) or e.reason})", path=path) from None
    if not isinstance(data, dict):
        raise InputError(f"expected a JSON object (a diffenv fit result), got {type(data).__name__}", path=path)
    if data.get("model") != model:
        hint = f" (give --model {data['model']} to resume it)" if isinstance(data.get("model"), str) else ""
        raise InputError(f"the previous fit is of model {data.get('model')!r}, this one of {model!r}{hint}", path=path, field="model")
    for key in ("params", "fixed"):
        if not isinstance(data.get(key, {}), dict):
            raise InputError(f"expected an object of parameter names, got {type(data[key]).__name__}", path=path, field=key)
    if "params" not in data:
        raise InputError("missing field 'params' (the parameters to resume from)", path=path)
    return data


def _plot_cost(history, path):
    """Write the cost per residual evaluation to ``path`` (PNG); False when matplotlib is absent.

    Through ``matplotlib.figure.Figure`` and the Agg canvas, with fixed margins: ``pyplot`` and
    ``tight_layout`` took 1.4 s of a 3.5 s warm fit command, this about 0.7 s.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        return False
    fig = Figure(figsize=(5, 3.2), dpi=100)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.17, right=0.96, bottom=0.16, top=0.9)
    ax = fig.add_subplot()
    ax.semilogy([max(h, 1e-300) for h in history], lw=1.2)
    ax.set_xlabel("residual evaluation")
    ax.set_ylabel("cost 0.5*sum(r^2)")
    ax.set_title("fit progress")
    fig.savefig(path)
    return True


def _cmd_fit(args) -> int:
    from diffenv import InputError

    folder = Path(args.folder)
    if not folder.is_dir():
        raise InputError("fit folder not found", path=folder)
    out = Path(args.out) if args.out else folder / "fit"
    result_path = out / "result.json"
    if args.resume:
        if args.init:
            raise InputError("--resume starts from the previous result's parameters: give --init without --resume", field="--init")
        if not result_path.is_file():
            raise InputError("no previous result to resume (run diffenv fit without --resume first)", path=result_path, field="--resume")
    elif result_path.exists() and not args.force:
        raise FileExistsError(f"{result_path}: exists (use --force to overwrite)")
    check_out_folder(out)
    remove_stale_tmp(out)  # left by a killed run: removed before anything else can fail

    import jax

    if not args.f32:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    import diffenv
    import fitting
    from fitting.nuisance import nuisance_spec
    from fitting.options import DEFAULT_ETA_RANGE, FitOptions, check_scan_start

    sf, images, targets, masks, truth = load_folder(folder)
    preset = args.preset
    if args.spp is not None:
        # Every camera at --spp samples per pixel: the fit, the object masks and the written
        # renders alike; with --preset, the preset's own spp gives way to it.
        sf = dataclasses.replace(sf, scenes=[dataclasses.replace(s, camera=s.camera.with_spp(args.spp)) for s in sf.scenes])
        if preset is not None:
            preset = dataclasses.replace(diffenv.get_preset(preset), spp=args.spp)
    model = args.model or sf.model
    names = set(diffenv.MODELS[model].names) if model != "auto" else {"eta", "bias", "scale", "power"}
    nuisance = nuisance_spec(sf.scene.geometry)
    for flag, pairs in (("--fix", args.fix), ("--init", args.init), ("--free", [(n, None) for n in args.free or []])):
        for k, _ in pairs:
            if k not in names and k not in nuisance:
                raise InputError(
                    f"unknown parameter {k!r} for model {model!r}; it has {sorted(names) or 'none'} and the nuisance parameters "
                    f"{sorted(nuisance)}",
                    field=flag,
                )
    free = args.free
    # The scene's own "params" are render parameters: the fit never starts from them (a target
    # rendered from the same file would otherwise be "recovered" for free).
    init, fixed, strategy, previous = dict(args.init), dict(args.fix), args.strategy, None
    mask_files = list(sf.masks)
    if args.resume:
        previous = _load_previous(result_path, model)
        try:  # the previous result's own parameters: errors name result.json
            kept = {k: v for k, v in previous.get("fixed", {}).items() if k not in fixed}
            fitting.check_start(
                FitOptions(model=model, init=previous["params"], fixed=kept, ordered=args.ordered, strategy="local", nuisance=nuisance)
            )
        except InputError as e:
            raise _for_cli(e, sf.path, images, mask_files, result_path) from None
        fixed = {**kept, **fixed}
        init = dict(previous["params"])
        # The nuisance parameters the previous fit moved start where it left them, and stay free.
        moved = {k: d["value"] for k, d in (previous.get("nuisance") or {}).items() if isinstance(d, dict) and not d.get("fixed")}
        init.update({k: v for k, v in moved.items() if k in nuisance})
        if free is None and moved:
            free = [n for n in diffenv.MODELS[model].names if n not in fixed] + [k for k in moved if k in nuisance and k not in fixed]
        strategy = "local"  # the scans ran (or were interrupted) in the fit resumed
    init = {k: v for k, v in init.items() if k not in fixed} or None
    try:  # counts, types and bounds first; the scan's range below, in the command line's words
        fitting.check_start(
            FitOptions(model=model, init=init, free=free, fixed=fixed, ordered=args.ordered, strategy="local", nuisance=nuisance)
        )
    except InputError as e:
        raise _for_cli(e, sf.path, images, mask_files) from None
    if strategy == "scan" and init and "eta" in init and "eta" in names and "eta" not in fixed:
        check_scan_start(init["eta"], DEFAULT_ETA_RANGE, field="--init eta", hint="--strategy local")
    if args.mask == "object":
        # The object's pixels in every view (shrunk by the pose margin), within the mask files' weights.
        # Under the fit's compile options, so that the fit's geometry passes are these programs
        # again, not a second compilation.
        from fitting.solve import compile_options

        objects = []
        with compile_options(sf.scenes, model or sf.scenes[0].model, free, init, fixed):
            for i, s in enumerate(sf.scenes):
                try:
                    objects.append(fitting.object_mask(s))
                except InputError as e:
                    raise InputError(f"--mask object: {e.message}", path=sf.path, field=f"cameras[{i}]") from None
        masks = [o[..., None] if m is None else o[..., None] * np.asarray(m) for o, m in zip(objects, masks, strict=True)]
    if sf.has_params:
        print("note: scene.json params are render parameters; the fit does not start from them (use --init)", file=sys.stderr)
    quiet = args.quiet
    # The first evaluation waits for XLA to compile the fit's programs (seconds): on a terminal, say
    # so, so that the start is not silent; the evaluation lines then overwrite this one, and an
    # error erases it (errors stay one line).
    tty = sys.stderr.isatty()
    compiling = not quiet and tty
    if compiling:
        print(f"  compiling the fit for {len(targets)} view(s) ...", end="", file=sys.stderr, flush=True)

    def progress(i, cost):
        # On a terminal one line, rewritten; in a log (not a terminal) a line per evaluation.
        if quiet:
            return
        if tty:
            print(f"\r  evaluation {i:4d}  cost {cost:.6e}" + " " * 24, end="", file=sys.stderr, flush=True)
        else:
            print(f"  evaluation {i:4d}  cost {cost:.6e}", file=sys.stderr, flush=True)

    # SIGTERM stops the fit as Ctrl-C does (the best parameters so far are written); before this
    # point it ends the process, which has written nothing yet.
    with sigterm_interrupts():
        try:
            res = fitting.fit(
                sf.scenes,
                targets,
                model=model,
                init=init,
                free=free,
                fixed=fixed,
                masks=masks,
                solver=args.solver,
                strategy=strategy,
                ordered=args.ordered,
                max_steps=args.max_steps,
                sigma_tol=args.sigma_tol,
                progress=progress,
                preset=preset,
                noise=args.noise,
            )
        except BaseException as e:
            if compiling:
                print("\r\033[K", end="", file=sys.stderr, flush=True)  # erase the progress line
            if isinstance(e, InputError):
                raise _for_cli(e, sf.path, images, mask_files) from None
            raise
        if not quiet and tty:
            print(file=sys.stderr)  # end the rewritten line
        # An interrupted resumed fit replaces the previous result only if it improved on it (beyond
        # the rounding of re-evaluating the same parameters).
        if previous is not None and res.interrupted and not res.cost < _number(previous.get("cost"), np.inf) * (1 - 1e-9):
            print(res.summary())
            print(f"interrupted before improving on {result_path}: left as it was")
            return 130
        data = res.to_json()
        if truth is not None:
            data["truth"] = truth
        if previous is not None:
            data["resumed_from"] = {k: previous.get(k) for k in ("steps", "cost", "rmse", "interrupted", "seconds")}
        with signals_deferred() as signalled:
            write_staged(out, lambda tmp: _write_files(tmp, data, res, sf, targets, masks))
    print(res.summary())
    if res.selection is not None:
        print("model selection: " + res.selection["reason"])
    if truth is not None and "params" in truth:
        print("truth:")
        for k, v in truth["params"].items():
            print(f"  {k:10s} {json.dumps(v)}")
    print(f"wrote {out}/result.json")
    return 130 if res.interrupted or signalled else 0


def _number(v, default: float) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else default


def _fitted_renders(problem, params: dict, nuisance: dict):
    """Every view's render at the fitted parameters (``Problem.renders``)."""
    return problem.renders(params, nuisance)


@functools.cache
def _renders_program():
    """:func:`_fitted_renders` as one compiled program, kept by :mod:`diffenv.exported` (made at
    first use: importing it imports JAX)."""
    from diffenv import exported

    return exported.filter_jit(_fitted_renders)


def _write_files(tmp: Path, data: dict, res, sf, targets, masks) -> None:
    """result.json, the fitted renders and residuals of every view, and the cost plot, into ``tmp``."""
    import numpy as np

    import fitting
    from diffenv import compileopts
    from diffenv.images import write_image
    from fitting.solve import kernel_fit

    (tmp / "result.json").write_text(json.dumps(data, indent=2) + "\n")
    scenes = sf.scenes
    if res.selection is not None and res.selection.get("interfaces") is not None:
        # model="auto" chose a candidate traced through the object (fitting.selection).
        scenes = [dataclasses.replace(s, interfaces=res.selection["interfaces"]) for s in scenes]
    nuisance = {k: np.asarray(d["value"], dtype=float) for k, d in res.nuisance.items()}
    # Compiled as the fit compiled them (diffenv.compileopts), so that its geometry passes and
    # texture are not compiled a second time.
    with compileopts.applied(kernel_fit(scenes, res.model, list(nuisance))):
        problem = fitting.Problem.build(scenes, targets, masks, model=res.model)
        renders = _renders_program()(problem, res.params, nuisance)
    for i, (img, t) in enumerate(zip(renders, targets, strict=True)):
        img = np.asarray(img)
        write_image(tmp / f"fit_view{i}.png", img)
        # A target's NaN/Inf (allowed where its mask's weight is 0) has no residual: NaN in the
        # .npy, mid-grey (0) in the picture.
        ok = np.isfinite(t)
        r = np.where(ok, img - t, np.nan)
        write_image(tmp / f"residual_view{i}.png", 0.5 + np.where(ok, r, 0.0))
        np.save(tmp / f"residual_view{i}.npy", r.astype(np.float32))
    _plot_cost(res.history, tmp / "cost.png")


def register(sub) -> None:
    """Add the ``fit`` subcommand to ``sub`` (an ``argparse`` subparsers object)."""
    p = sub.add_parser(
        "fit",
        help="fit material parameters to the images in a folder",
        description="Fit a scene's material parameters to target images. FOLDER holds scene.json and the target images.",
    )
    p.add_argument("folder", help="folder with scene.json and target image(s)")
    p.add_argument(
        "--model",
        choices=["glass", "fresnel", "dispersion", "dielectric", "glossy", "mirror", "auto"],
        default=None,
        help="model to fit (default: the scene's)",
    )
    p.add_argument(
        "--init",
        type=name_value,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="start value (repeatable), e.g. eta=0.7,0.7,0.7 (default: the library's; never scene.json's params, which are for rendering)",
    )
    p.add_argument(
        "--free",
        type=name_list,
        default=None,
        metavar="NAMES",
        help="exactly the parameters to fit, comma-separated, e.g. eta,exposure,geometry.radius (default: every material parameter; "
        "the nuisance parameters exposure and the pose, geometry.center/radius/major/minor/translation/scale/rotation, only when named)",
    )
    p.add_argument(
        "--mask",
        choices=["object"],
        default=None,
        help="object: fit only the pixels that see the object, shrunk by a margin for the pose's uncertainty (for photographs, "
        "whose background is not the environment map); combined with the scene's mask files",
    )
    p.add_argument("--fix", type=name_value, action="append", default=[], metavar="NAME=VALUE", help="hold a parameter fixed (repeatable)")
    p.add_argument("--solver", choices=["lm", "gn", "dogleg", "bfgs"], default=None, help="optimistix solver (default lm, or the preset's)")
    p.add_argument(
        "--preset",
        choices=["fast", "balanced", "accurate"],
        default=None,
        help="speed/accuracy preset (filter, edges, spp, cube size, dtype, coarse-to-fine schedule)",
    )
    p.add_argument(
        "--spp",
        type=positive_int,
        default=None,
        metavar="N",
        help="samples per pixel of every camera, over the scene file's and the preset's (default: the scene file's; "
        "cameras of sRGB photo targets that give none take 16)",
    )
    p.add_argument("--strategy", choices=["scan", "local"], default="scan", help="global eta scan first (default) or local only")
    p.add_argument("--ordered", action="store_true", help="physically ordered dispersion eta_r >= eta_g >= eta_b")
    p.add_argument(
        "--noise",
        type=positive_float,
        default=None,
        metavar="SIGMA",
        help="the images' noise standard deviation (linear units), for the verdict: a residual rmse over 3x it flags the model "
        "(default: estimated from the images)",
    )
    p.add_argument("--max-steps", type=positive_int, default=200, help="solver step limit (default 200)")
    p.add_argument(
        "--sigma-tol",
        type=nonnegative_float,
        default=0.01,
        metavar="K",
        help="also stop the lm solver once its predicted Gauss-Newton step is shorter than K standard errors "
        "(default 0.01; 0: the tolerances alone; gn, dogleg and bfgs do not use it)",
    )
    p.add_argument("--out", default=None, help="output folder (default FOLDER/fit)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the fit in OUT/result.json (e.g. an interrupted one) from its parameters, locally; replaces it when done",
    )
    p.add_argument("--f32", action="store_true", help="compute in float32 (default float64)")
    p.add_argument("--force", action="store_true", help="overwrite an existing result")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines (the summary and the 'wrote' line still print)")
    p.set_defaults(func=_cmd_fit)
