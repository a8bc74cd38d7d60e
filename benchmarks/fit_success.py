"""Fitting success rate from random starts: plain local LM vs the default global eta scan.

The problem of MEASUREMENTS.md: a dispersion sphere, one 128x128 view, a procedural cube map with
128^2 faces ("checker", the rough one, and "studio"), truth eta (0.66, 0.67, 0.68), bias 0.1,
scale 0.9, power 2. ``--n`` random starts are drawn uniformly from the plausible box
(fitting.PLAUSIBLE: eta [0.5, 0.95] per channel, bias [0, 0.5], scale [0, 2], power [0.5, 8]);
the same starts serve both strategies. A fit succeeds when every parameter is within ``--tol``
(default 1e-3) of the truth. Times: the first fit of each (map, strategy) includes jit
compilation and is reported on its own; the steady state is the median of the others (each fit
timed with the harness, ``diffenv_cli.harness.timing``).

Run from the repository root::

    .venv/bin/python benchmarks/fit_success.py            # N = 20, both maps
    .venv/bin/python benchmarks/fit_success.py --n 5 --envs checker

Note: the default truth lies on the scan's eta grid (0.40, 0.41, ...); ``--truth-offgrid`` uses
eta (0.6613, 0.6718, 0.6839) instead, so the scan cannot land on the answer by construction.
"""

from __future__ import annotations

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import numpy as np  # noqa: E402

import diffenv  # noqa: E402
import fitting  # noqa: E402
from diffenv_cli.harness.tables import markdown_table  # noqa: E402
from diffenv_cli.harness.timing import Timing, timed  # noqa: E402
from fitting import PLAUSIBLE  # noqa: E402

TRUTH = {"eta": [0.66, 0.67, 0.68], "bias": 0.1, "scale": 0.9, "power": 2.0}
TRUTH_OFFGRID = {"eta": [0.6613, 0.6718, 0.6839], "bias": 0.1, "scale": 0.9, "power": 2.0}


def random_starts(n: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        out.append(
            {
                "eta": rng.uniform(*PLAUSIBLE["eta"], 3).tolist(),
                "bias": float(rng.uniform(*PLAUSIBLE["bias"])),
                "scale": float(rng.uniform(*PLAUSIBLE["scale"])),
                "power": float(rng.uniform(*PLAUSIBLE["power"])),
            }
        )
    return out


def make_problem(env_kind: str, face: int, size: int, truth: dict):
    env = diffenv.procedural_envmap(face, env_kind)
    cam = diffenv.Camera.look_at([0.0, 0.5, 4.0], [0, 0, 0], [0, 1, 0], 38.0, size, size)
    scene = diffenv.Scene(cam, diffenv.Sphere([0, 0, 0], 1.0), env, "dispersion", filter="bilinear", edges="seamless")
    img = np.asarray(eqx.filter_jit(diffenv.render)(scene, diffenv.make_params("dispersion", truth)), dtype=np.float64)
    return scene, img


def max_errors(result, truth) -> dict:
    p = result.params_dict
    return {k: float(np.max(np.abs(np.asarray(p[k]) - np.asarray(v)))) for k, v in truth.items()}


def run(env_kind, strategy, starts, scene, img, truth, tol, verbose):
    times, ok, fails = [], 0, []
    for i, s in enumerate(starts):
        res, seconds = timed(fitting.fit, scene, img, init=s, strategy=strategy)
        times.append(seconds)
        err = max_errors(res, truth)
        good = all(e <= tol for e in err.values())
        ok += good
        if not good:
            fails.append(res.params_dict)
        if verbose:
            worst = max(err, key=err.get)
            print(
                f"  {env_kind:8s} {strategy:5s} start {i:2d}: {'ok  ' if good else 'FAIL'} worst {worst} {err[worst]:.2e} "
                f"eta {np.round(res.params_dict['eta'], 4).tolist()} ({times[-1]:.2f} s)",
                flush=True,
            )
    return ok, Timing.of_series(times), fails


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20, help="random starts per (map, strategy) (default 20)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    ap.add_argument("--envs", default="checker,studio", help="procedural maps, comma separated")
    ap.add_argument("--strategies", default="local,scan", help="strategies, comma separated")
    ap.add_argument("--face", type=int, default=128, help="cube-map face size (default 128)")
    ap.add_argument("--size", type=int, default=128, help="view width = height (default 128)")
    ap.add_argument("--tol", type=float, default=1e-3, help="success: every parameter within tol of the truth")
    ap.add_argument("--truth-offgrid", action="store_true", help="truth eta (0.6613, 0.6718, 0.6839), off the scan grid")
    ap.add_argument("-v", "--verbose", action="store_true", help="one line per fit")
    args = ap.parse_args(argv)
    truth = TRUTH_OFFGRID if args.truth_offgrid else TRUTH
    starts = random_starts(args.n, args.seed)
    rows = []
    for env_kind in args.envs.split(","):
        scene, img = make_problem(env_kind, args.face, args.size, truth)
        for strategy in args.strategies.split(","):
            ok, timing, fails = run(env_kind, strategy, starts, scene, img, truth, args.tol, args.verbose)
            basins = sorted({tuple(round(float(e), 2) for e in f["eta"]) for f in fails})
            rows.append((env_kind, strategy, ok, len(starts), timing.first_s, timing.median_s, basins))
    print()
    print(
        f"dispersion sphere, one {args.size}x{args.size} view, {args.face}^2-face procedural maps, truth eta {truth['eta']}, "
        f"bias {truth['bias']}, scale {truth['scale']}, power {truth['power']}; {args.n} random starts (seed {args.seed}); "
        f"success = every parameter within {args.tol:g}; float64, {jax.devices()[0].platform}. The first fit of a "
        f"strategy includes jit compilation; later maps of the same size reuse it."
    )
    print()
    body = []
    for env_kind, strategy, ok, n, first, steady, basins in rows:
        b = ", ".join(str(list(x)) for x in basins[:4]) + (" ..." if len(basins) > 4 else "") if basins else "-"
        body.append([env_kind, strategy, f"{ok}/{n} ({100 * ok / n:.0f}%)", f"{first:.2f}", f"{steady:.3f}", b])
    head = ["map", "strategy", "success", "first fit (compile) s", "steady median s", "wrong basins (eta, rounded)"]
    print(markdown_table(head, body))


if __name__ == "__main__":
    main()
