"""diffenv against Mitsuba 3: the same glass sphere in the same environment, timed in one process.

    python benchmarks/compare_mitsuba.py [--size 512] [--cube 512] [--repeats 15] [--depth 3] [--settle 1] [--equirect W]

Renders a unit sphere at the origin, seen from (0, 0.5, 4) with a 40 degree vertical field of
view, lit by the procedural "studio" cube map, with (a) diffenv's ``dispersion`` model forward
render (float32, 1 sample per pixel) and (b) Mitsuba 3's ``llvm_ad_rgb`` path tracer (float32,
1 spp, ``path`` integrator with ``max_depth`` = --depth, a ``dielectric`` BSDF whose index is the
inverse of diffenv's green eta, an ``envmap`` emitter from ``env.to_equirect``). The two are not
the same light transport (diffenv is a one-refraction shader, Mitsuba a Monte-Carlo path tracer);
the comparison is the cost of one noisy-but-usable image of the same scene. The project target
is diffenv <= 0.5x Mitsuba at 512x512, cube faces 512^2, on 2 CPU cores.

Rows: ``diffenv (cached geometry)`` is ``render(scene, params, geometry_pass(scene))`` with the primary
hits computed once (the fitting loop's case); ``diffenv (traces inside)`` is ``render(scene,
params)``; ``diffenv (prepared texture)`` also reuses the padded cube map
(``diffenv.prepare_texture``), and ``... 3 planes`` returns the image as three ``(H, W)`` channel
planes (``diffenv.render_planes``); ``mitsuba`` is ``mi.render(scene, seed=i, spp=1)`` forced with ``dr.eval``.
"compile s" is the first call (JAX trace + XLA compile; Dr.Jit trace + LLVM compile, or a hit in
its on-disk kernel cache ~/.drjit); "median ms" and "spread ms" (max - min) are over --repeats
steady-state calls, interleaved across renderers (each round in a rotated order) so that background load
hits all rows alike, each after --settle untimed calls of the same renderer (its steady state: Dr.Jit's
threads spin for a while after a Mitsuba render, and the render timed next was up to 1.5x slower)
(the harness's timing loop, ``diffenv_cli.harness.timing.time_calls``).

Installing Mitsuba (the script prints one line and exits 0 when it is missing):
    pip install mitsuba==3.9.1          # pulls drjit
    apt-get install -y libllvm19        # Debian/Ubuntu; any libLLVM >= 16 works
    export DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM-19.so   # or wherever it is
When DRJIT_LIBLLVM_PATH is unset the script looks for the newest libLLVM >= 16 in the usual
library folders and uses it.

Orientation: diffenv's ``to_equirect`` uses Mitsuba's lat-long mapping (u = atan2(x, -z) / 2pi,
v = acos(y) / pi, +Y up), and Mitsuba's ``look_at`` camera matches diffenv's ``Camera.look_at``:
skybox renders of the two agree to about 1% mean relative difference (checked at 64x64 from four
viewpoints), so no ``to_world`` rotation is needed on the emitter.
"""

from __future__ import annotations

import argparse
import glob
import os
import platform
import re
import sys

LLVM_HINT = (
    "apt-get install libllvm19 and set DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM-19.so (or wherever your libLLVM >= 16 is)"
)


def find_libllvm() -> str | None:
    """The newest libLLVM >= 16 in the usual library folders, or None."""
    found = {}
    for d in ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib", "/usr/local/lib"):
        for pat in ("libLLVM-1[6-9]*.so*", "libLLVM-[2-9][0-9]*.so*", "libLLVM.so.*"):
            for p in glob.glob(os.path.join(d, pat)):
                m = re.search(r"libLLVM(?:-|\.so\.)(\d+)", os.path.basename(p))
                if m and int(m.group(1)) >= 16:
                    found.setdefault(int(m.group(1)), os.path.realpath(p))
    return found[max(found)] if found else None


def load_mitsuba():
    """Import Mitsuba with its LLVM variant set; returns (mi, dr) or prints why not and exits 0."""
    note = f"DRJIT_LIBLLVM_PATH={os.environ['DRJIT_LIBLLVM_PATH']} (from the environment)" if "DRJIT_LIBLLVM_PATH" in os.environ else None
    if note is None:
        lib = find_libllvm()
        if lib:  # must be set before drjit is imported
            os.environ["DRJIT_LIBLLVM_PATH"] = lib
            note = f"DRJIT_LIBLLVM_PATH={lib} (auto-located)"
        else:
            note = "no libLLVM >= 16 found; leaving Dr.Jit to its own search"
    print(f"libLLVM: {note}")
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError as e:
        print(f"SKIP: Mitsuba 3 is not importable ({e}); install it with `pip install mitsuba==3.9.1`.")
        sys.exit(0)
    try:
        mi.set_variant("llvm_ad_rgb")
        ok = dr.has_backend(dr.JitBackend.LLVM)
    except Exception as e:  # ImportError from jit_init_thread_state when libLLVM is not found
        ok, note = False, str(e).splitlines()[0]
    if not ok:
        print(f"SKIP: Mitsuba's llvm_ad_rgb variant cannot be set ({note}); {LLVM_HINT}.")
        sys.exit(0)
    return mi, dr


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512, help="image width and height")
    ap.add_argument("--cube", type=int, default=512, help="cube-map face size")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--depth", type=int, default=3, help="Mitsuba path max_depth")
    ap.add_argument(
        "--settle",
        type=int,
        default=1,
        help="untimed calls of a renderer before each timed one (Dr.Jit's threads spin for a while after a "
        "render and slowed the render after it); 0 for none",
    )
    ap.add_argument(
        "--equirect",
        type=int,
        default=None,
        help="width of Mitsuba's lat-long map (height half of it); default 2 x --cube. 4 x --cube matches "
        "the cube map's texel density at the equator (a 512^2 cube map has 1.57M texels, a 1024 x 512 "
        "lat-long map 0.52M, a 2048 x 1024 one 2.1M)",
    )
    args = ap.parse_args()
    mi, dr = load_mitsuba()
    ew = 2 * args.cube if args.equirect is None else args.equirect
    if ew < 2 or ew % 2:
        ap.error(f"--equirect must be an even width >= 2, got {ew}")

    import equinox as eqx
    import jax
    import numpy as np

    import diffenv
    from diffenv_cli.harness.tables import markdown_table
    from diffenv_cli.harness.timing import time_calls, timed

    eye, target, up, fov, n = (0.0, 0.5, 4.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 40.0, args.size
    env = diffenv.procedural_envmap(args.cube, "studio")
    cam = diffenv.Camera.look_at(eye, target, up, fov, n, n)
    sphere = diffenv.Sphere()  # centre (0, 0, 0), radius 1
    scene = diffenv.Scene(cam, sphere, env, "dispersion", edges="seamless")
    params = diffenv.Dispersion()
    eta_green = float(params.eta[1])  # n_outside / n_inside

    # --- diffenv renderers: each is a zero-argument callable returning a JAX array.
    render = eqx.filter_jit(diffenv.render)
    gp = jax.block_until_ready(eqx.filter_jit(diffenv.geometry_pass)(scene))
    runs = {
        "diffenv (cached geometry)": lambda: render(scene, params, gp),
        "diffenv (traces inside)": lambda: render(scene, params),
    }
    # The prepared cube map (padded once, like Mitsuba's loaded envmap), as an (H, W, 3) image
    # and as three channel planes (the layout XLA runs fastest; what the fits use).
    tex = jax.block_until_ready(eqx.filter_jit(diffenv.prepare_texture)(scene))
    planes = eqx.filter_jit(diffenv.render_planes)
    runs["diffenv (prepared texture)"] = lambda: render(scene, params, gp, tex)
    runs["diffenv (prepared texture, 3 planes)"] = lambda: planes(scene, params, gp, tex)

    # --- Mitsuba: the same scene as a dict.
    def load_scene():  # built inside the timing: to_equirect is part of the setup cost
        return mi.load_dict(
            {
                "type": "scene",
                "integrator": {"type": "path", "max_depth": args.depth},
                "sensor": {
                    "type": "perspective",
                    "fov": fov,
                    "fov_axis": "y",
                    "to_world": mi.ScalarTransform4f().look_at(origin=eye, target=target, up=up),
                    "film": {"type": "hdrfilm", "width": n, "height": n, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                    "sampler": {"type": "independent", "sample_count": 1},
                },
                "sphere": {
                    "type": "sphere",
                    "center": [0.0, 0.0, 0.0],
                    "radius": 1.0,
                    "bsdf": {"type": "dielectric", "int_ior": 1.0 / eta_green, "ext_ior": 1.0},
                },
                # Same lat-long mapping as Mitsuba's envmap: no to_world rotation needed (see docstring).
                "env": {"type": "envmap", "bitmap": mi.Bitmap(env.to_equirect(ew // 2, ew).astype(np.float32))},
            }
        )

    mscene, load_s = timed(load_scene, sync=lambda _: None)  # nothing to wait for: the load is synchronous
    seed = iter(range(1, 1_000_000))

    def mitsuba():
        img = mi.render(mscene, seed=next(seed), spp=1)
        dr.eval(img)
        return img

    runs["mitsuba"] = mitsuba

    def force(x):
        return jax.block_until_ready(x) if not isinstance(x, mi.TensorXf) else dr.sync_thread()

    # First calls (compile), then interleaved steady-state repeats.
    timings = time_calls(runs, args.repeats, sync=force, settle=args.settle)
    images = {k: np.asarray(t.result) for k, t in timings.items()}

    ncpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(
        f"\njax {jax.__version__} ({jax.devices()[0].platform}, XLA default: one thread per usable CPU), "
        f"mitsuba {mi.__version__} / drjit {dr.__version__} (llvm_ad_rgb, {dr.thread_count()} threads), "
        f"{platform.platform()}, {platform.processor() or platform.machine()}, {ncpu} usable of {os.cpu_count()} CPUs"
    )
    print(
        f"{n}x{n}, cube {args.cube}^2, float32, 1 spp; diffenv dispersion eta {[round(float(e), 3) for e in params.eta]}; "
        f"mitsuba path max_depth {args.depth}, lat-long map {ew} x {ew // 2}, "
        f"dielectric int_ior {1 / eta_green:.4f} (scene setup incl. to_equirect {load_s:.2f} s)\n"
    )
    mts = timings["mitsuba"].median_s
    body = [
        [k, f"{t.first_s:.2f}", f"{t.median_s * 1e3:.1f}", f"{t.spread_s * 1e3:.1f}", f"{t.median_s / mts:.2f}"] for k, t in timings.items()
    ]
    print(markdown_table(["renderer", "compile s", "median ms", "spread ms", "ratio to mitsuba"], body))
    means = ", ".join(f"{k} {images[k].mean():.3f}" for k in images)
    print(f"\nimage means (sanity, not expected equal): {means}")
    # The target is met by the call a user makes (the README's `eqx.filter_jit(diffenv.render)(scene,
    # params)`, the "traces inside" row), not by the fastest path one has to know to ask for.
    user = timings["diffenv (traces inside)"].median_s
    best = min(t.median_s for k, t in timings.items() if k.startswith("diffenv"))
    verdict = "MET" if user <= 0.5 * mts else "NOT met"
    print(f"target diffenv <= 0.5x mitsuba (the README call): {verdict} ({user / mts:.2f}x; fastest cached path {best / mts:.2f}x)")


if __name__ == "__main__":
    main()
