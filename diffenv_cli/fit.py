"""``diffenv fit FOLDER``: the command-line layer over :func:`fitting.fit` (no numerics here)."""

from __future__ import annotations

import json
import shutil
import signal
import sys
import tempfile
from pathlib import Path

from .argtypes import name_value, positive_int

__all__ = ["TARGET_NAMES", "load_folder", "register"]

TARGET_NAMES = ("target.png", "target.exr", "target.hdr", "target.npy", "target.jpg")


def load_folder(folder: Path):
    """Read a fit folder: ``scene.json`` plus one target image per camera (and optional masks).

    Layout: ``scene.json`` with ``"cameras": [{..., "image": "view0.png", "mask": "mask0.png"}]``,
    or with one ``"camera"`` and a ``target.png`` (or .exr/.hdr/.npy) beside it. Returns
    ``(scene_file, targets, masks, truth_or_None)``.
    """
    import numpy as np

    import diffenv
    from diffenv import InputError
    from diffenv.images import read_image

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("fit folder not found", path=folder)
    scene_path = folder / "scene.json"
    if not scene_path.is_file():
        raise InputError("missing scene file scene.json", path=folder)
    sf = diffenv.load_scene(scene_path)
    images = list(sf.images)
    if len(images) == 1 and images[0] is None:
        found = [folder / n for n in TARGET_NAMES if (folder / n).is_file()]
        if not found:
            raise InputError(f"no target image: give cameras[i].image in scene.json or add one of {list(TARGET_NAMES)}", path=folder)
        images = [found[0]]
    targets, masks = [], []
    for i, (img, msk, sc) in enumerate(zip(images, sf.masks, sf.scenes, strict=True)):
        if img is None:
            raise InputError("missing field 'image' (each camera needs its target image)", path=scene_path, field=f"cameras[{i}].image")
        t = read_image(img)
        if not np.all(np.isfinite(t)):
            raise InputError(f"target holds {int((~np.isfinite(t)).sum())} NaN/Inf value(s)", path=img)
        H, W = sc.camera.height, sc.camera.width
        if t.shape[:2] != (H, W):
            raise InputError(f"image is {t.shape[1]}x{t.shape[0]} but its camera is {W}x{H}", path=img)
        targets.append(t)
        if msk is not None:
            m = read_image(msk, channels=1)
            if m.shape[:2] != (H, W):
                raise InputError(f"mask is {m.shape[1]}x{m.shape[0]} but its camera is {W}x{H}", path=msk)
            masks.append(m)
        else:
            masks.append(None)
    truth = None
    tp = folder / "truth.json"
    if tp.is_file():
        try:
            truth = json.loads(tp.read_text())
        except json.JSONDecodeError as e:
            raise InputError(f"invalid JSON ({e.msg})", path=tp) from None
    return sf, targets, masks, truth


def _plot_cost(history, path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    ax.semilogy([max(h, 1e-300) for h in history], lw=1.2)
    ax.set_xlabel("residual evaluation")
    ax.set_ylabel("cost 0.5*sum(r^2)")
    ax.set_title("fit progress")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def _cmd_fit(args) -> int:
    import jax

    if not args.f32:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    import diffenv
    import fitting
    from diffenv import InputError
    from diffenv.images import write_image

    folder = Path(args.folder)
    out = Path(args.out) if args.out else folder / "fit"
    if (out / "result.json").exists() and not args.force:
        raise FileExistsError(f"{out / 'result.json'}: exists (use --force to overwrite)")
    sf, targets, masks, truth = load_folder(folder)
    model = args.model or sf.model
    names = set(diffenv.MODELS[model].names) if model != "auto" else {"eta", "bias", "scale", "power"}
    for flag, pairs in (("--fix", args.fix), ("--init", args.init)):
        for k, _ in pairs:
            if k not in names:
                raise InputError(f"unknown parameter {k!r} for model {model!r}; it has {sorted(names) or 'none'}", field=flag)
    init = dict(args.init) or (diffenv.materials.params_to_dict(sf.params) if sf.has_params and model == sf.model else None)
    fixed = dict(args.fix)
    if init:
        init = {k: v for k, v in init.items() if k not in fixed}
    quiet = args.quiet

    def progress(i, cost):
        if not quiet:
            print(f"\r  evaluation {i:4d}  cost {cost:.6e}", end="", file=sys.stderr, flush=True)

    def on_term(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        res = fitting.fit(
            sf.scenes,
            targets,
            model=model,
            init=init,
            fixed=fixed,
            masks=masks,
            solver=args.solver,
            strategy=args.strategy,
            ordered=args.ordered,
            max_steps=args.max_steps,
            progress=progress,
            preset=args.preset,
        )
    finally:
        signal.signal(signal.SIGTERM, old)
    if not quiet:
        print(file=sys.stderr)
    # Write everything into a temporary folder first, then move the files into place.
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".fit-", dir=out))
    try:
        data = res.to_json()
        if truth is not None:
            data["truth"] = truth
        (tmp / "result.json").write_text(json.dumps(data, indent=2) + "\n")
        import equinox as eqx

        problem = fitting.Problem.build(sf.scenes, targets, masks, model=res.model)
        renders = eqx.filter_jit(lambda pr, p: pr.renders(p))(problem, res.params)
        for i, (img, t) in enumerate(zip(renders, targets, strict=True)):
            img = np.asarray(img)
            write_image(tmp / f"fit_view{i}.png", img)
            write_image(tmp / f"residual_view{i}.png", 0.5 + (img - t))
            np.save(tmp / f"residual_view{i}.npy", (img - t).astype(np.float32))
        _plot_cost(res.history, tmp / "cost.png")
        for f in sorted(tmp.iterdir(), key=lambda p: p.name == "result.json"):  # result.json last
            f.replace(out / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if not quiet:
        print(res.summary())
        if truth is not None and "params" in truth:
            print("truth:")
            for k, v in truth["params"].items():
                print(f"  {k:10s} {json.dumps(v)}")
        print(f"wrote {out}/result.json")
    return 130 if res.interrupted else 0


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
        choices=["glass", "fresnel", "dispersion", "glossy", "mirror", "auto"],
        default=None,
        help="model to fit (default: the scene's)",
    )
    p.add_argument(
        "--init", type=name_value, action="append", default=[], metavar="NAME=VALUE", help="start value (repeatable), e.g. eta=0.7,0.7,0.7"
    )
    p.add_argument("--fix", type=name_value, action="append", default=[], metavar="NAME=VALUE", help="hold a parameter fixed (repeatable)")
    p.add_argument("--solver", choices=["lm", "gn", "dogleg", "bfgs"], default=None, help="optimistix solver (default lm, or the preset's)")
    p.add_argument(
        "--preset",
        choices=["fast", "balanced", "accurate"],
        default=None,
        help="speed/accuracy preset (filter, edges, spp, cube size, dtype, coarse-to-fine schedule)",
    )
    p.add_argument("--strategy", choices=["scan", "local"], default="scan", help="global eta scan first (default) or local only")
    p.add_argument("--ordered", action="store_true", help="physically ordered dispersion eta_r >= eta_g >= eta_b")
    p.add_argument("--max-steps", type=positive_int, default=200, help="solver step limit (default 200)")
    p.add_argument("--out", default=None, help="output folder (default FOLDER/fit)")
    p.add_argument("--f32", action="store_true", help="compute in float32 (default float64)")
    p.add_argument("--force", action="store_true", help="overwrite an existing result")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=_cmd_fit)
