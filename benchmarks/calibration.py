"""Calibration of the reported standard errors: coverage of the 2-sigma intervals over noisy trials.

A small dispersion sphere (32x32 view, 32^2-face "studio" map) is rendered with known truth; each
trial adds fresh Gaussian pixel noise (``--sigma``, default 0.01) and fits it with the default
strategy. For each parameter the table gives the fraction of trials whose interval
``fit +- 2 stderr`` contains the truth (goal 90-98%; a Gaussian estimator gives 95.4%), the mean
reported stderr, the empirical standard deviation of the estimates and their ratio. Each fit is
timed with the harness (``diffenv_cli.harness.timing``): the first (with compilation) apart from
the median of the others.

Run from the repository root::

    .venv/bin/python benchmarks/calibration.py               # 100 trials
    .venv/bin/python benchmarks/calibration.py --trials 30 --model fresnel
"""

from __future__ import annotations

import argparse
import math

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import numpy as np  # noqa: E402

import diffenv  # noqa: E402
import fitting  # noqa: E402
from diffenv_cli.harness.tables import markdown_table  # noqa: E402
from diffenv_cli.harness.timing import Timing, timed  # noqa: E402

TRUTHS = {
    "dispersion": {"eta": [0.6613, 0.6718, 0.6839], "bias": 0.1, "scale": 0.9, "power": 2.0},
    "fresnel": {"eta": 0.7137, "bias": 0.05, "scale": 1.2, "power": 3.0},
}
INITS = {
    "dispersion": {"eta": [0.8, 0.8, 0.8], "bias": 0.25, "scale": 1.2, "power": 4.0},
    "fresnel": {"eta": 0.8, "bias": 0.25, "scale": 1.2, "power": 4.0},
}


def flat(d: dict) -> tuple[list[str], np.ndarray]:
    labels, vals = [], []
    for k, v in d.items():
        v = np.atleast_1d(np.asarray(v, dtype=float))
        labels += [k] if v.size == 1 else [f"{k}[{i}]" for i in range(v.size)]
        vals += v.tolist()
    return labels, np.array(vals)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100, help="noisy trials (default 100)")
    ap.add_argument("--sigma", type=float, default=0.01, help="pixel noise standard deviation (default 0.01)")
    ap.add_argument("--size", type=int, default=32, help="view width = height (default 32)")
    ap.add_argument("--face", type=int, default=32, help="cube-map face size (default 32)")
    ap.add_argument("--env", default="studio", help="procedural map (default studio)")
    ap.add_argument("--model", choices=sorted(TRUTHS), default="dispersion")
    ap.add_argument("--k", type=float, default=2.0, help="interval half-width in standard errors (default 2)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    truth = TRUTHS[args.model]
    env = diffenv.procedural_envmap(args.face, args.env)
    cam = diffenv.Camera.look_at([0.0, 0.5, 4.0], [0, 0, 0], [0, 1, 0], 38.0, args.size, args.size)
    scene = diffenv.Scene(cam, diffenv.Sphere([0, 0, 0], 1.0), env, args.model, filter="bilinear", edges="seamless")
    clean = np.asarray(eqx.filter_jit(diffenv.render)(scene, diffenv.make_params(args.model, truth)), dtype=np.float64)
    labels, t = flat(truth)
    rng = np.random.default_rng(args.seed)
    est, se, flagged, times = [], [], 0, []
    for _ in range(args.trials):
        img = clean + rng.normal(0.0, args.sigma, clean.shape)
        res, seconds = timed(fitting.fit, scene, img, init=INITS[args.model])
        times.append(seconds)
        flagged += bool(res.flags)
        est.append(flat({k: res.params_dict[k] for k in truth})[1])
        se.append(flat({k: res.stderr[k] for k in truth})[1])
    est, se = np.array(est), np.array(se)
    inside = np.abs(est - t) <= args.k * se
    timing = Timing.of_series(times)
    print()
    print(
        f"{args.model} sphere, {args.size}x{args.size} view, {args.face}^2 '{args.env}' map, sigma {args.sigma}, "
        f"{args.trials} trials (seed {args.seed}), {args.k:g}-sigma intervals; fits with flags: {flagged}; "
        f"fit time median {timing.median_s if timing.times_s else timing.first_s:.3f} s (first, with compile, {timing.first_s:.2f} s)"
    )
    print()
    body = []
    for j, lab in enumerate(labels):
        cov = inside[:, j].mean()
        mse_ = se[:, j].mean()
        sd = est[:, j].std(ddof=1) if len(est) > 1 else math.nan
        bias = (est[:, j].mean() - t[j]) / mse_
        hits = f"{100 * cov:.0f}% ({int(inside[:, j].sum())}/{len(est)})"
        body.append([lab, f"{t[j]:g}", hits, f"{mse_:.3g}", f"{sd:.3g}", f"{sd / mse_:.2f}", f"{bias:+.2f}"])
    head = ["parameter", "truth", f"coverage of +-{args.k:g} se", "mean reported se", "empirical sd", "sd / se", "mean bias / se"]
    print(markdown_table(head, body))
    # binomial standard error of a 95% coverage over n trials
    print(f"\n(binomial sd of a 95.4% coverage over {len(est)} trials: {100 * math.sqrt(0.954 * 0.046 / len(est)):.1f} points)")


if __name__ == "__main__":
    main()
