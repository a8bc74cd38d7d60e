"""Recovered 1/n on the Mitsuba-rendered datasets of ``data/physical`` (the README's table).

For each dataset and fit configuration: the fitted eta per channel (eta = 1/n for glass in air)
against the truth in ``truth.json``, the largest error, the reported standard errors, whether the
truth lies inside the 2-sigma interval of every channel, the model flag (``flags["model"]``: the
residual is several times the noise), the residual over the noise, and the wall time of the fit
(compilation included; each configuration is a new set of compiled programs), and with
``--steady`` the wall time of the same fit called again in the same process (compiled programs
reused: the steady state, the issue-12 target of at most 10 s).

Configurations: the lecture's single-interface ``dispersion``; ``dispersion`` with two interfaces;
``dielectric`` (RGB eta, two interfaces); ``auto``; and on the photo-like variant (sphere 1% off in
size and position, exposure 0.8, sigma 0.01 noise, sRGB 8-bit) ``dielectric`` with and without the
nuisance parameters (exposure and pose free, ``--mask object``).

Run from the repository root (float64, as the CLI)::

    .venv/bin/python benchmarks/physical_fits.py [--only sphere_glass] [--fit "pose free"] [--steady] [--spp 16] [--f32]
        [--json rows.json]

``--f32`` fits in float32 (as ``diffenv fit --f32``). ``--spp`` sets every camera's samples per
pixel (default: the scene files'), to measure the pixel-sampling bias of the fitted eta.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax

# float64 as the CLI, unless --f32 (the CLI's --f32); decided before anything makes an array.
jax.config.update("jax_enable_x64", "--f32" not in sys.argv[1:])

import numpy as np  # noqa: E402

import fitting  # noqa: E402
from diffenv_cli.fit_folder import load_folder  # noqa: E402
from diffenv_cli.harness.tables import fmt, markdown_table  # noqa: E402

ROOT = Path(__file__).resolve().parents[1] / "data" / "physical"
POSE = ["geometry.center", "geometry.radius"]


def configs(name: str, sf) -> list[tuple[str, dict, int | None]]:
    """``(label, fit kwargs, interfaces)`` per configuration of one dataset."""
    rgb = {"eta": [0.6, 0.6, 0.6]}
    if name == "sphere_photo":
        free = ["eta", "exposure", *POSE]
        return [
            ("dielectric, no nuisance", dict(model="dielectric", init=rgb, masks="object"), None),
            ("dielectric, exposure + pose free", dict(model="dielectric", init=rgb, free=free, masks="object"), None),
        ]
    out = [
        ("dispersion, 1 interface (lecture)", dict(model="dispersion"), 1),
        ("dispersion, 2 interfaces", dict(model="dispersion"), 2),
        ("dielectric (RGB), 2 interfaces", dict(model="dielectric", init=rgb), None),
    ]
    if name == "sphere_glass":
        out.append(("auto", dict(model="auto"), None))
    return out


def run(name: str, only_fit: str | None = None, steady: bool = False, spp: int | None = None) -> list[dict]:
    folder = ROOT / name
    ff = load_folder(folder)
    truth = json.loads((folder / "truth.json").read_text())
    eta_true = np.asarray(truth["params"]["eta"], dtype=float)
    rows = []
    for label, kwargs, interfaces in configs(name, ff.scene_file):
        if only_fit and only_fit not in label:
            continue
        scenes = ff.scene_file.scenes
        if interfaces is not None:
            scenes = [dataclasses.replace(s, interfaces=interfaces, exit="transmit") for s in scenes]
        if spp is not None:
            scenes = [dataclasses.replace(s, camera=s.camera.with_spp(spp)) for s in scenes]
        masks = kwargs.pop("masks", ff.masks)
        t0 = time.perf_counter()
        res = fitting.fit(scenes, ff.targets, masks=masks, **kwargs)
        seconds = time.perf_counter() - t0
        steady_s = None
        if steady:
            t1 = time.perf_counter()
            fitting.fit(scenes, ff.targets, masks=masks, **kwargs)
            steady_s = time.perf_counter() - t1
        eta = np.broadcast_to(np.asarray(res.params_dict["eta"], dtype=float), (3,))
        se = np.broadcast_to(np.asarray(res.stderr.get("eta", np.nan), dtype=float), (3,))
        err = np.abs(eta - eta_true)
        rows.append(
            {
                "dataset": name,
                "fit": label + (f" -> {res.selection['chosen']}" if res.selection else ""),
                "eta": eta.tolist(),
                "truth": eta_true.tolist(),
                "max_error": float(err.max()),
                "stderr": se.tolist(),
                "within_2sigma": bool(np.all(err <= 2 * se)),
                "model_flag": "model" in res.flags,
                "residual_ratio": res.residual_ratio,
                "nuisance": {k: d["value"] for k, d in res.nuisance.items()},
                "seconds": seconds,
                "steady_seconds": steady_s,
            }
        )
        r = rows[-1]
        print(
            f"{name}: {r['fit']}: eta {np.round(eta, 5).tolist()} (truth {np.round(eta_true, 5).tolist()}), max error {r['max_error']:.2e}"
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default=None, help="one dataset of data/physical")
    ap.add_argument("--fit", default=None, help="only the fits whose label contains this text (e.g. 'pose free')")
    ap.add_argument("--json", default=None, help="also write the rows as JSON")
    ap.add_argument("--steady", action="store_true", help="also time each fit called again (compiled programs reused)")
    ap.add_argument("--spp", type=int, default=None, help="samples per pixel of every camera (default: the scene files')")
    ap.add_argument("--f32", action="store_true", help="float32 (as diffenv fit --f32); default float64")
    args = ap.parse_args()
    names = [args.only] if args.only else ["sphere_glass", "mesh_glass", "sphere_photo"]
    rows = [r for n in names for r in run(n, args.fit, args.steady, args.spp)]
    header = ["dataset", "fit", "1/n fitted (R, G, B)", "truth", "max error", "2-sigma", "within 2 sigma", "model flag", "rmse/noise", "s"]
    header += ["steady s"] if args.steady else []
    table = [
        [
            r["dataset"],
            r["fit"],
            ", ".join(f"{v:.5f}" for v in r["eta"]),
            ", ".join(f"{v:.5f}" for v in r["truth"]),
            f"{r['max_error']:.1e}",
            ", ".join(fmt(2 * v, ".1e") for v in r["stderr"]),
            "yes" if r["within_2sigma"] else "no",
            "yes" if r["model_flag"] else "no",
            fmt(r["residual_ratio"], ".2f"),
            f"{r['seconds']:.1f}",
        ]
        + ([f"{r['steady_seconds']:.1f}"] if args.steady else [])
        for r in rows
    ]
    print()
    print(markdown_table(header, table))
    for r in rows:
        if r["nuisance"]:
            print(f"{r['dataset']}, {r['fit']}: " + ", ".join(f"{k} {np.round(v, 4).tolist()}" for k, v in r["nuisance"].items()))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
