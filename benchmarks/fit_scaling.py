"""Fit time and peak memory against the number of views (per-view normal equations).

    python benchmarks/fit_scaling.py [--views 1,4,16,64] [--size 256] [--float32]

Each view count runs in a fresh subprocess (so its peak resident memory, ``ru_maxrss``, is its
own): a 6-parameter dispersion fit of ``V`` views of a sphere (cameras on a ring around it,
noise-free targets at a known truth), first call (with compilation) apart from a second,
steady-state call (the harness's timing loop, ``diffenv_cli.harness.timing.time_call``). Prints
a markdown table with the steady time per view (flat when time grows linearly) and the peak
memory; the issue-6 target is < 2 GB at 64 views of 256x256.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

from diffenv_cli.harness.tables import markdown_table

CHILD = r"""
import json, math, sys
import jax
x64 = sys.argv[3] == "1"
jax.config.update("jax_enable_x64", x64)
import jax.numpy as jnp
import numpy as np
import diffenv, fitting
from diffenv.presets import cast_floats
from diffenv_cli.harness.timing import peak_rss_mib, time_call

V, size = int(sys.argv[1]), int(sys.argv[2])
dtype = jnp.float64 if x64 else jnp.float32
env = cast_floats(diffenv.procedural_envmap(128, "checker"), dtype)  # one map shared by every view
truth = diffenv.Dispersion(jnp.array([0.66, 0.67, 0.68]), 0.1, 0.9, 2.0)
scenes, targets = [], []
sphere = cast_floats(diffenv.Sphere(), dtype)
for v in range(V):
    a = 2 * math.pi * v / max(V, 1)
    cam = diffenv.Camera.look_at((4 * math.sin(a), 0.5, 4 * math.cos(a)), (0, 0, 0), (0, 1, 0), 30, size, size)
    cam = cast_floats(cam, dtype)
    s = diffenv.Scene(cam, sphere, env, "dispersion", edges="seamless")
    scenes.append(s)
render = jax.jit(lambda s: diffenv.render(s, truth))
targets = [np.asarray(render(s)) for s in scenes]
init = dict(eta=[0.7, 0.7, 0.7], bias=0.05, scale=1.0, power=1.5)
t = time_call(fitting.fit, scenes, targets, init=init, repeats=1)
r, first, steady = t.result, t.first_s, t.times_s[0]
err = max(float(np.max(np.abs(np.asarray(r.params.eta) - np.array([0.66, 0.67, 0.68])))), abs(float(r.params.power) - 2.0))
print(json.dumps(dict(views=V, first=first, steady=steady, rss_mib=peak_rss_mib(), err=err, steps=r.steps)))
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", default="1,4,16,64", help="comma-separated view counts")
    ap.add_argument("--size", type=int, default=256, help="image size (square)")
    ap.add_argument("--float32", action="store_true", help="fit in float32 (default float64)")
    args = ap.parse_args()
    rows = []
    for v in [int(x) for x in args.views.split(",")]:
        out = subprocess.run(
            [sys.executable, "-c", CHILD, str(v), str(args.size), "0" if args.float32 else "1"], capture_output=True, text=True
        )
        if out.returncode != 0:
            print(f"views {v}: failed\n{out.stderr[-2000:]}", file=sys.stderr)
            continue
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f"views {v}: done", file=sys.stderr, flush=True)
    import jax

    dtype = "float32" if args.float32 else "float64"
    print(f"\n6-parameter dispersion fit, {args.size}x{args.size} views, {dtype}, jax {jax.__version__}, {jax.devices()[0].platform}\n")
    head = ["views", "first fit s (with compile)", "steady fit s", "steady s per view", "peak RSS MiB", "max param error", "joint steps"]
    body = [
        [
            r["views"],
            f"{r['first']:.1f}",
            f"{r['steady']:.2f}",
            f"{r['steady'] / r['views']:.3f}",
            f"{r['rss_mib']:.0f}",
            f"{r['err']:.1e}",
            r["steps"],
        ]
        for r in rows
    ]
    print(markdown_table(head, body))


if __name__ == "__main__":
    main()
