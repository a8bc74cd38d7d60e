"""diffenv's compile options (diffenv.compileopts) against JAX's defaults: first calls and steady state.

    python benchmarks/compile_options.py [--repeats 3]

Each cell is a fresh subprocess; each row runs once with diffenv's options (``XLA_FLAGS`` unset,
so :data:`diffenv.compileopts.COMPILER_OPTIONS` applies) and once with JAX's default emitters
(``XLA_FLAGS=--xla_cpu_use_fusion_emitters=true``: a user's flag, which leaves diffenv's options
empty). The workloads:

* ``fit``: :func:`fitting.fit` of the 6-parameter dispersion model on 2 views of 96² (float64,
  bilinear/clamp, a procedural 256² map, noise-free targets), the problem of
  ``benchmarks/scipy_compare.py``: the first call (tracing and compilation included) and the
  second call of the same process;
* ``geometry pass (torus)`` / ``(sphere)``: :func:`diffenv.geometry_pass` at 256² (float32)
  through :func:`diffenv.compileopts.filter_jit` inside :func:`diffenv.compileopts.applied`, the
  way a fit the kernel does the work of compiles it: the first call and the median of 15 more.

Prints per row and setting the medians over ``--repeats`` processes of the first call, of XLA's
backend compilation within it (JAX's ``/jax/core/compile/backend_compile_duration`` events),
and of the steady call, then the ratios of diffenv's options to the defaults.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

from diffenv_cli.harness.tables import markdown_table

CHILD = r"""
import json, sys, time
import jax
import jax.monitoring
compile_s = [0.0]
def _listen(event, seconds, **kw):
    if event == "/jax/core/compile/backend_compile_duration":
        compile_s[0] += seconds
jax.monitoring.register_event_duration_secs_listener(_listen)
what = sys.argv[1]
jax.config.update("jax_enable_x64", what == "fit")
import numpy as np
import diffenv, fitting
from diffenv import compileopts

env = diffenv.procedural_envmap(256, "studio")
if what == "fit":
    truth = diffenv.Dispersion(eta=(0.66, 0.67, 0.68), bias=0.1, scale=0.9, power=2.0)
    cams = [diffenv.Camera.look_at(e, (0, 0, 0), (0, 1, 0), 38.0, 96, 96) for e in ((0.0, 0.5, 4.0), (2.8, 0.8, 2.8))]
    scenes = [diffenv.Scene(c, diffenv.Sphere(), env, "dispersion", filter="bilinear", edges="clamp") for c in cams]
    targets = [np.asarray(diffenv.render(s, truth)) for s in scenes]
    call = lambda: fitting.fit(scenes, targets, model="dispersion").params.eta
    repeats = 1
else:
    geo = diffenv.Torus() if what == "torus" else diffenv.Sphere()
    cam = diffenv.Camera.look_at((0, 0.5, 4), (0, 0, 0), (0, 1, 0), 40.0, 256, 256)
    scene = diffenv.Scene(cam, geo, env, "dispersion")
    gp = compileopts.filter_jit(diffenv.geometry_pass)
    def call():
        with compileopts.applied():  # as inside a fit the kernel does the work of (fitting.solve.kernel_fit)
            return gp(scene)
    repeats = 15
compile_s[0] = 0.0
t0 = time.perf_counter()
jax.block_until_ready(call())
first, first_compile = time.perf_counter() - t0, compile_s[0]
steady = []
for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(call())
    steady.append(time.perf_counter() - t0)
print(json.dumps(dict(first=first, compile=first_compile, steady=float(np.median(steady)))))
"""

SETTINGS = (("diffenv's options", None), ("JAX's default emitters", "--xla_cpu_use_fusion_emitters=true"))
ROWS = (
    ("fit", "fit (dispersion, 2 views of 96², float64)"),
    ("torus", "geometry pass (torus, 256²)"),
    ("sphere", "geometry pass (sphere, 256²)"),
)


def run(what: str, flags: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_", "DIFFENV_"))}
    env["DIFFENV_NO_CACHE"] = "1"
    if flags:
        env["XLA_FLAGS"] = flags
    out = subprocess.run([sys.executable, "-c", CHILD, what], capture_output=True, text=True, env=env)
    if out.returncode != 0:
        sys.exit(f"child failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="fresh processes per cell (the median is reported)")
    args = ap.parse_args()
    import jax

    from diffenv import compileopts

    print(f"jax {jax.__version__}, {os.cpu_count()} CPU cores; diffenv's options: {compileopts.COMPILER_OPTIONS or 'none (this jaxlib)'}")
    body, ratios = [], []
    for what, label in ROWS:
        runs = {name: [] for name, _ in SETTINGS}
        for _ in range(args.repeats):  # the settings alternate, so that a drift of the machine meets both
            for name, flags in SETTINGS:
                runs[name].append(run(what, flags))
        med = {}
        for name, _ in SETTINGS:
            med[name] = m = {k: statistics.median(r[k] for r in runs[name]) for k in ("first", "compile", "steady")}
            body.append([label, name, f"{m['first']:.2f}", f"{m['compile']:.2f}", f"{m['steady'] * 1e3:.1f}"])
        print(f"{label}: done", file=sys.stderr, flush=True)
        a, b = (med[n] for n, _ in SETTINGS)
        ratios.append([label, f"{a['first'] / b['first']:.2f}", f"{a['compile'] / b['compile']:.2f}", f"{a['steady'] / b['steady']:.2f}"])
    print()
    print(markdown_table(["workload", "setting", "first call s", "of which XLA compile s", "steady ms"], body))
    print()
    print(markdown_table(["workload", "first call, options / defaults", "XLA compile", "steady"], ratios))


if __name__ == "__main__":
    main()
