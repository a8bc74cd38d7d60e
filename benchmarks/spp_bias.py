"""Parameter bias from point-sampled pixels: fits at 1, 4 and 16 spp against pixel-area-averaged targets.

A photograph integrates the light over each pixel. ``data/physical/sphere_glass`` was rendered by
Mitsuba 3 with a box reconstruction filter, so each target pixel is the pixel-area average (plus
Monte Carlo noise, recorded in its truth.json). A fit that renders ``spp`` samples per pixel
(diffenv's camera: stratified jittered samples, the mean over them) approximates that average;
1 spp is the pixel centre. For each spp this script fits the ``dielectric`` model (RGB eta,
two interfaces) to the targets as they are ("bias": the error against the truth 1/n), and to the
targets plus Gaussian noise of ``--sigma`` (default 0.01) to read the standard error a fit
reports at that noise. The fit's default spp is chosen so that the bias stays below that
standard error (README, "Photographs").

Run from the repository root::

    .venv/bin/python benchmarks/spp_bias.py [--spp 1 4 16] [--sigma 0.01] [--dataset sphere_glass]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import fitting  # noqa: E402
from diffenv_cli.fit_folder import load_folder  # noqa: E402
from diffenv_cli.harness.tables import markdown_table  # noqa: E402

ROOT = Path(__file__).resolve().parents[1] / "data" / "physical"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--spp", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--sigma", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dataset", default="sphere_glass")
    args = ap.parse_args()
    folder = ROOT / args.dataset
    ff = load_folder(folder)
    truth = np.asarray(json.loads((folder / "truth.json").read_text())["params"]["eta"], dtype=float)
    rng = np.random.default_rng(args.seed)
    noisy = [t + rng.normal(0.0, args.sigma, t.shape) for t in ff.targets]
    rows = []
    for spp in args.spp:
        scenes = [dataclasses.replace(s, camera=s.camera.with_spp(spp)) for s in ff.scene_file.scenes]
        init = {"eta": [0.6, 0.6, 0.6]}
        t0 = time.perf_counter()
        clean = fitting.fit(scenes, ff.targets, model="dielectric", init=init)
        seconds = time.perf_counter() - t0
        # The noisy fit starts from the clean one's answer (a local solve): only its stderr is read.
        noisy_fit = fitting.fit(scenes, noisy, model="dielectric", init={"eta": clean.params_dict["eta"]}, strategy="local")
        bias = np.abs(np.asarray(clean.params_dict["eta"]) - truth)
        se = np.asarray(noisy_fit.stderr["eta"], dtype=float)
        rows.append(
            [
                spp,
                ", ".join(f"{b:.1e}" for b in bias),
                ", ".join(f"{s:.1e}" for s in se),
                "yes" if np.all(bias < se) else "no",
                f"{clean.rmse:.2e}",
                f"{seconds:.1f}",
            ]
        )
        print(f"spp {spp}: bias {bias}, stderr at sigma {args.sigma}: {se}")
    header = [
        "spp",
        "bias: fitted 1/n minus truth, absolute (R, G, B)",
        f"stderr at sigma {args.sigma} (R, G, B)",
        "bias < stderr",
        "rmse",
        "fit s",
    ]
    print()
    print(markdown_table(header, rows))


if __name__ == "__main__":
    main()
