"""Render and Jacobian speed: compile time apart from steady state, medians and ratios.

    python benchmarks/render_speed.py [--size 512] [--cube 512] [--repeats 7] [--x64]

Prints a markdown table: per model, compile seconds, steady-state median and spread (ms) of the
``(H, W, 3)`` render and of the three channel planes (``render_planes``), and the ratio to the
mirror render; then the 6-parameter forward-mode Jacobian as the fit computes it (planes plus six
tangents), ``jacfwd`` of the image and the fit's per-view normal equations, timed round-robin
with one forward render and relative to it (issue 13's target for the normal equations is
<= 2x); last, round-robin, what one uncached ``render(scene, params)`` pays for: ``camera.rays()``,
the geometry pass and the cube-map padding, each as its own jitted call, and the same call with
``interfaces=2`` (the refractions traced out through the sphere; issue 13's target is <= 3x). Elsewhere the geometry
pass and the padded cube map are prepared once, outside the timings; the
timings come from the harness's one timing loop (``diffenv_cli.harness.timing.time_call``).
"""

from __future__ import annotations

import argparse

import jax
import jax.flatten_util

from diffenv_cli.harness.tables import markdown_table
from diffenv_cli.harness.timing import time_call, time_calls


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
        t = time_call(fn, *a, repeats=args.repeats)
        return t.first_s, t.median_s, t.spread_s

    rows = []
    base = None
    for name, p in models.items():
        scene = diffenv.Scene(cam, sphere, env, name, edges="seamless")
        gp = eqx.filter_jit(diffenv.geometry_pass)(scene)
        tex = eqx.filter_jit(diffenv.prepare_texture)(scene)
        hwc = eqx.filter_jit(lambda s, p, g, t: diffenv.render(s, p, g, t))
        planes = eqx.filter_jit(lambda s, p, g, t: diffenv.render_planes(s, p, g, t))
        c, m, spread = timed(hwc, scene, p, gp, tex)
        cp, mp, sp = timed(planes, scene, p, gp, tex)
        base = base or m
        rows.append((name, c, m, spread, m / base, cp, mp, sp))
    dtype = "float64" if args.x64 else "float32"
    print(
        f"\n{args.size}x{args.size}, cube {args.cube}^2 seamless bilinear, {dtype}, 1 spp, sphere, "
        f"geometry pass and padded cube map cached, {jax.devices()[0].platform}\n"
    )
    head = [
        "model",
        "compile s",
        "(H, W, 3) median ms",
        "spread ms",
        "ratio to mirror",
        "planes compile s",
        "3 planes median ms",
        "spread ms",
    ]
    body = [
        [name, f"{c:.2f}", f"{m * 1e3:.1f}", f"{s_ * 1e3:.1f}", f"{r:.2f}", f"{cp:.2f}", f"{mp * 1e3:.1f}", f"{sp * 1e3:.1f}"]
        for name, c, m, s_, r, cp, mp, sp in rows
    ]
    print(markdown_table(head, body))
    scene = diffenv.Scene(cam, sphere, env, "dispersion", edges="seamless")
    gp = eqx.filter_jit(diffenv.geometry_pass)(scene)
    tex = eqx.filter_jit(diffenv.prepare_texture)(scene)

    def planes(theta, g, t):
        p = diffenv.Dispersion(theta[:3], theta[3], theta[4], theta[5])
        return diffenv.render_planes(scene, p, g, t)

    def image(theta, g, t):
        p = diffenv.Dispersion(theta[:3], theta[3], theta[4], theta[5])
        return diffenv.render(scene, p, g, t)

    def fit_jacobian(theta, g, t):
        # What the fit computes per view (fitting.normal): 6 forward tangents of the planes.
        return jax.vmap(lambda e: jax.jvp(lambda th: planes(th, g, t), (theta,), (e,)), out_axes=(None, 0))(jnp.eye(6, dtype=theta.dtype))

    from fitting.normal import view_terms

    dt = jnp.float64 if args.x64 else jnp.float32
    z = {
        "eta": jnp.asarray([0.65, 0.66, 0.67], dt),
        "bias": jnp.asarray(0.1, dt),
        "scale": jnp.asarray(0.9, dt),
        "power": jnp.asarray(2.0, dt),
    }
    u, unravel = jax.flatten_util.ravel_pytree(z)
    target = jnp.zeros((args.size, args.size, 3), dt)
    weight = jnp.ones((args.size, args.size, 1), dt)

    def fit_terms(u, g, t, per_channel_eta):
        # One view's (cost, J^T r, J^T J) exactly as fitting.normal computes it per view.
        return view_terms(lambda zz: diffenv.Dispersion(**zz), u, (scene, (g, t, target, weight), unravel), per_channel_eta)

    theta = jnp.asarray([0.65, 0.66, 0.67, 0.1, 0.9, 2.0], dtype=dt)
    # Round-robin, as below: background load slows the forward and the Jacobians alike, so the
    # ratios hold on a noisy machine (timed one after the other, they moved by 2x between runs).
    fns = {
        "forward dispersion, 3 planes": (jax.jit(planes), theta),
        "forward dispersion, (H, W, 3)": (jax.jit(image), theta),
        "planes + 6 forward tangents (no accumulation)": (jax.jit(fit_jacobian), theta),
        "jacfwd of the (H, W, 3) image over 6 parameters": (jax.jit(jax.jacfwd(image)), theta),
        "fit's per-view normal equations, the three eta entries as one tangent (per-channel eta; the default)": (
            jax.jit(lambda u, g, t: fit_terms(u, g, t, True)),
            u,
        ),
        "fit's per-view normal equations, dense Jacobian (6 tangents)": (jax.jit(lambda u, g, t: fit_terms(u, g, t, False)), u),
    }
    timings = time_calls({k: (lambda f=f, x=x: f(x, gp, tex)) for k, (f, x) in fns.items()}, args.repeats)
    mf = timings["forward dispersion, 3 planes"].median_s
    body = [[k, f"{t.first_s:.2f}", f"{t.median_s * 1e3:.1f}", f"{t.median_s / mf:.2f}"] for k, t in timings.items()]
    print()
    print(markdown_table(["what", "compile s", "median ms", "ratio to the forward planes"], body))

    # What one uncached render call pays for, timed round-robin against the README call itself.
    params = models["dispersion"]
    readme = eqx.filter_jit(diffenv.render)
    rays = eqx.filter_jit(lambda c: c.rays())
    trace = eqx.filter_jit(diffenv.geometry_pass)
    pad = eqx.filter_jit(diffenv.prepare_texture)
    scene2 = diffenv.Scene(cam, sphere, env, "dispersion", edges="seamless", interfaces=2)
    parts = {
        "the README call, render(scene, params)": lambda: readme(scene, params),
        "the README call with interfaces=2 (issue 13: at most 3x)": lambda: readme(scene2, params),
        "camera.rays()": lambda: rays(scene.camera),
        "geometry_pass(scene)": lambda: trace(scene),
        "prepare_texture(scene)": lambda: pad(scene),
    }
    timings = time_calls(parts, args.repeats)
    ref = timings["the README call, render(scene, params)"].median_s
    body = [[k, f"{t.first_s:.2f}", f"{t.median_s * 1e3:.1f}", f"{t.median_s / ref:.2f}"] for k, t in timings.items()]
    print()
    print(markdown_table(["per call (dispersion, nothing cached)", "compile s", "median ms", "ratio to the README call"], body))


if __name__ == "__main__":
    main()
