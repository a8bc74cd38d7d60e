"""Render and Jacobian speed: compile time apart from steady state, medians and ratios.

    python benchmarks/render_speed.py [--size 512] [--cube 512] [--repeats 7] [--x64]

Prints a markdown table: per model, compile seconds, steady-state median and spread (ms), and
the ratio to the mirror render; then the 6-parameter forward-mode Jacobian of the dispersion
image relative to one forward render (the issue-6 target is <= 3x).
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--cube", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--x64", action="store_true")
    args = ap.parse_args()
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import equinox as eqx
    import jax.numpy as jnp

    import diffenv

    env = diffenv.procedural_envmap(args.cube, "studio")
    cam = diffenv.Camera.look_at((0, 0.5, 4), (0, 0, 0), (0, 1, 0), 40, args.size, args.size)
    sphere = diffenv.Sphere()
    models = {
        "mirror": diffenv.Mirror(),
        "glass": diffenv.Glass(0.67),
        "fresnel": diffenv.Fresnel(),
        "dispersion": diffenv.Dispersion(),
    }

    def timed(fn, *a):
        t = time.perf_counter()
        jax.block_until_ready(fn(*a))
        compile_s = time.perf_counter() - t
        ts = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            jax.block_until_ready(fn(*a))
            ts.append(time.perf_counter() - t)
        return compile_s, statistics.median(ts), max(ts) - min(ts)

    rows = []
    base = None
    for name, p in models.items():
        scene = diffenv.Scene(cam, sphere, env, name, edges="seamless")
        gp = eqx.filter_jit(diffenv.trace)(scene)
        f = eqx.filter_jit(lambda s, p, g: diffenv.render(s, p, g))
        c, m, spread = timed(f, scene, p, gp)
        base = base or m
        rows.append((name, c, m, spread, m / base))
    dtype = "float64" if args.x64 else "float32"
    print(f"\n{args.size}x{args.size}, cube {args.cube}^2, {dtype}, 1 spp, sphere, geometry pass cached, {jax.devices()[0].platform}\n")
    print("| model | compile s | median ms | spread ms | ratio to mirror |")
    print("|---|---|---|---|---|")
    for name, c, m, s, r in rows:
        print(f"| {name} | {c:.2f} | {m * 1e3:.1f} | {s * 1e3:.1f} | {r:.2f} |")
    scene = diffenv.Scene(cam, sphere, env, "dispersion", edges="seamless")
    gp = eqx.filter_jit(diffenv.trace)(scene)

    def image(theta):
        p = diffenv.Dispersion(theta[:3], theta[3], theta[4], theta[5])
        return diffenv.render(scene, p, gp)

    theta = jnp.asarray([0.65, 0.66, 0.67, 0.1, 0.9, 2.0])
    fwd = eqx.filter_jit(image)
    jac = eqx.filter_jit(jax.jacfwd(image))
    _, mf, _ = timed(fwd, theta)
    cj, mj, sj = timed(jac, theta)
    print("\n| what | compile s | median ms | ratio to forward |")
    print("|---|---|---|---|")
    print(f"| forward dispersion | - | {mf * 1e3:.1f} | 1.00 |")
    print(f"| jacfwd over 6 parameters | {cj:.2f} | {mj * 1e3:.1f} | {mj / mf:.2f} |")


if __name__ == "__main__":
    main()
