"""diffenv's fit against scipy.optimize.least_squares over a numpy renderer of the same model (issue 13).

    python benchmarks/scipy_compare.py [--repeats 3] [--skybox PATH] [--face-size 256]

The problem: the 6-parameter ``dispersion`` model (eta RGB, bias, scale, power) on a unit sphere,
2 views of 96x96 at 1 sample per pixel, bilinear lookups with clamped edges, float64, noise-free
targets rendered by diffenv at a known truth, environment the real Yokohama skybox
(``../shared/data/skybox_yokohama``, or ``$DIFFENV_SHARED_DATA/skybox_yokohama``, or ``--skybox``;
a procedural map when absent, which the output says). Both solvers see the same face texels.

The numpy renderer below is written from docs/conventions.md, vectorised; its render at the truth is
first compared with diffenv's. Each timed run is a fresh subprocess, timed from its launch to the
end of the fit (interpreter start, imports, loading the data, JAX tracing and compilation
included): (a) ``fitting.fit(scenes, targets, model="dispersion")`` with its defaults, then the
same call again in the same process (steady state); (b) ``least_squares(..., jac="2-point",
bounds=...)`` (trf) over the numpy residual, from diffenv's default start and from the truth
perturbed by a few percent. The numpy side precomputes everything the parameters do not change
(rays, hits, the reflected colour, the background) and renders only the pixels that hit. Prints
the medians over ``--repeats`` processes per row (and of the setup, launch to the fit call:
imports, loading, building scenes or views), the ratio of diffenv's first call to scipy and the
issue-13 target (<= 0.5), and (c) the first call of (a) in a process whose caches an earlier
process filled (``diffenv_cli.cache.enable``: JAX's persistent compilation cache and
:mod:`diffenv.exported`, as ``diffenv fit`` keeps them), which no longer compiles.
Evaluations: scipy's ``nfev`` and ``njev`` (each Jacobian 6 renders); diffenv's residual
evaluations in its local solves (``len(history)``), besides its eta scans.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SIZE, FOV, EYES = 96, 38.0, ((0.0, 0.5, 4.0), (2.8, 0.8, 2.8))
TRUTH = np.array([0.66, 0.67, 0.68, 0.1, 0.9, 2.0])  # eta (RGB), bias, scale, power
DEFAULT_START = np.array([0.72, 0.72, 0.72, 0.1, 1.0, 2.0])  # fitting.params.DEFAULT_INIT
NEAR_START = TRUTH * np.array([1.02, 0.98, 1.02, 1.1, 0.95, 1.05])
LOWER, UPPER = [0, 0, 0, -1, -1, 0], [np.inf, np.inf, np.inf, 1, 4, np.inf]  # fitting.params.BOUNDS


# -- the numpy renderer (docs/conventions.md) ------------------------------------------------------
def camera_rays(eye, target, up, fov_y, width, height):
    """gluLookAt pinhole (§1.2-1.3): unit directions ``(H, W, 3)`` through the pixel centres."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    th = np.tan(np.radians(fov_y) / 2)
    x = (2 * (np.arange(width) + 0.5) / width - 1) * th * width / height
    y = (1 - 2 * (np.arange(height) + 0.5) / height) * th
    d = x[None, :, None] * r + y[:, None, None] * u + f
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def sphere_hits(eye, dirs, center=(0.0, 0.0, 0.0), radius=1.0):
    """First hits of rays ``eye + t dirs`` (``dirs`` ``(..., 3)``): hit mask ``(...)``, unit normals ``(..., 3)``."""
    oc = np.asarray(eye, float) - np.asarray(center, float)
    b = dirs @ oc
    perp = oc - b[..., None] * dirs  # the perpendicular-distance discriminant (no cancellation)
    disc = radius * radius - np.sum(perp * perp, axis=-1)
    t = -b - np.sqrt(np.maximum(disc, 0))  # the near root (the eye is outside)
    hit = (disc >= 0) & (t > 0)
    return hit, (eye + t[..., None] * dirs - center) / radius


def face_st(d):
    """Face index, s, t ``(n,)`` of directions ``(n, 3)`` (§2.2-2.3; ties X, Y, Z; ``>= 0`` positive)."""
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    is_x = (ax >= ay) & (ax >= az)
    is_y = ~is_x & (ay >= az)
    pos = np.where(is_x, x >= 0, np.where(is_y, y >= 0, z >= 0))
    face = np.where(is_x, 0, np.where(is_y, 2, 4)) + ~pos
    sc = np.select([is_x & pos, is_x, is_y, pos], [-z, z, x, x], -x)
    tc = np.select([is_x, is_y & pos, is_y], [-y, z, -z], -y)
    ma = np.maximum(np.maximum(ax, ay), az)
    ma = np.where(ma > 0, ma, 1.0)  # a zero direction: face 0, s = t = 0.5
    return face, (sc / ma + 1) / 2, (tc / ma + 1) / 2


def lookup(plane, d):
    """Bilinear, clamp-to-edge lookup (§2.5, §2.7) of one channel ``plane`` ``(6, S, S)`` along ``d`` ``(n, 3)``: ``(n,)``."""
    S = plane.shape[1]
    face, s, t = face_st(d)
    u, v = s * S - 0.5, t * S - 0.5
    c0, r0 = np.floor(u), np.floor(v)
    a, b = u - c0, v - r0
    c0, r0 = c0.astype(np.int64), r0.astype(np.int64)
    flat, base = plane.reshape(-1), face * S * S
    c = [np.clip(c0, 0, S - 1), np.clip(c0 + 1, 0, S - 1)]
    r = [(base + np.clip(r0, 0, S - 1) * S), (base + np.clip(r0 + 1, 0, S - 1) * S)]
    top = (1 - a) * flat[r[0] + c[0]] + a * flat[r[0] + c[1]]
    bot = (1 - a) * flat[r[1] + c[0]] + a * flat[r[1] + c[1]]
    return (1 - b) * top + b * bot


def prepare_view(faces, eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_y=FOV, width=SIZE, height=SIZE):
    """What the parameters do not change: a dict of the hit mask ``(H, W)``, ``I`` and ``N`` ``(n, 3)``
    of the ``n`` hit pixels, their reflected colour ``(n, 3)`` and the image of misses ``(H, W, 3)``."""
    planes = [np.ascontiguousarray(faces[..., c]) for c in range(3)]
    dirs = camera_rays(eye, target, up, fov_y, width, height)
    hit, normal = sphere_hits(eye, dirs)
    I, N = dirs[hit], normal[hit]
    R = I - 2 * np.sum(N * I, axis=-1, keepdims=True) * N  # §3.1
    background = np.stack([lookup(p, dirs.reshape(-1, 3)).reshape(dirs.shape[:2]) for p in planes], axis=-1)
    background[hit] = 0.0
    return dict(planes=planes, hit=hit, I=I, N=N, refl=np.stack([lookup(p, R) for p in planes], axis=-1), background=background)


def shade_hits(view, x):
    """Colours ``(n, 3)`` of the hit pixels for ``x = (eta_r, eta_g, eta_b, bias, scale, power)`` (§3.2-3.5, §4.1)."""
    I, N, refl = view["I"], view["N"], view["refl"]
    d = np.sum(N * I, axis=-1)
    base = np.maximum(1 + d, 0.0)
    w = np.clip(x[3] + x[4] * base ** x[5], 0.0, 1.0)
    out = np.empty_like(refl)
    for c in range(3):
        k = 1 - x[c] ** 2 * (1 - d * d)
        tir = k < 0
        T = x[c] * I - (x[c] * d + np.sqrt(np.maximum(k, 0)))[:, None] * N
        col = np.where(tir, refl[:, c], lookup(view["planes"][c], np.where(tir[:, None], 0.0, T)))  # TIR takes the reflection
        out[:, c] = w * refl[:, c] + (1 - w) * col
    return out


def render(view, x):
    """The whole image ``(H, W, 3)`` of a prepared view."""
    img = view["background"].copy()
    img[view["hit"]] = shade_hits(view, x)
    return img


# -- the timed children ---------------------------------------------------------------------------
DIFFENV_CHILD = r"""
import json, os, sys, time
t_launch = float(sys.argv[2])
if len(sys.argv) > 3:  # the command line's caches (JAX's and diffenv.exported's) in this folder
    os.environ["DIFFENV_CACHE_DIR"] = sys.argv[3]
    from diffenv_cli import cache
    if cache.enable() is None:
        sys.exit("the caches did not turn on")
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import diffenv, fitting
data = np.load(sys.argv[1])
env = diffenv.CubeMap.from_faces(data["faces"])
cams = [diffenv.Camera.look_at(e, (0, 0, 0), (0, 1, 0), float(data["fov"]), int(data["size"]), int(data["size"])) for e in data["eyes"]]
scenes = [diffenv.Scene(c, diffenv.Sphere(), env, "dispersion", filter="bilinear", edges="clamp") for c in cams]
targets = list(data["targets"])
rows = []
for _ in range(2):
    t0 = time.time()
    r = fitting.fit(scenes, targets, model="dispersion")
    t1 = time.time()
    p = r.params
    x = np.concatenate([np.asarray(p.eta), [float(p.bias), float(p.scale), float(p.power)]])
    rows.append(dict(seconds=t1 - (t_launch if not rows else t0), setup=None if rows else t0 - t_launch, x=x.tolist(),
                     evals=len(r.history), steps=r.steps, ok=r.result == "successful"))
print(json.dumps(rows))
"""

SCIPY_CHILD = r"""
import importlib.util, json, sys, time
t_launch = float(sys.argv[2])
import numpy as np
from scipy.optimize import least_squares
spec = importlib.util.spec_from_file_location("scipy_compare", sys.argv[3])
spec.loader.exec_module(bench := importlib.util.module_from_spec(spec))
data = np.load(sys.argv[1])
views = [bench.prepare_view(data["faces"], e) for e in data["eyes"]]
want = [t[v["hit"]] for t, v in zip(data["targets"], views)]
residual = lambda x: np.concatenate([(bench.shade_hits(v, x) - w).ravel() for v, w in zip(views, want)])
t0 = time.time()
res = least_squares(residual, np.array(json.loads(sys.argv[4])), jac="2-point", bounds=(bench.LOWER, bench.UPPER))
t1 = time.time()
print(json.dumps([dict(seconds=t1 - t_launch, setup=t0 - t_launch, x=res.x.tolist(), nfev=res.nfev, njev=res.njev, ok=res.success)]))
"""


def run_child(code, *args):
    """Run ``code`` in a fresh interpreter; its last stdout line is a JSON list of rows.

    The JAX, XLA and diffenv cache settings of this environment are left out
    (``JAX_COMPILATION_CACHE_DIR`` alone would turn JAX's persistent cache on, and later repeats
    would not compile; ``DIFFENV_NO_CACHE`` would turn off the caches of the cached row).
    """
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_", "DIFFENV_"))}
    out = subprocess.run([sys.executable, "-c", code, *args[:1], repr(time.time()), *args[1:]], capture_output=True, text=True, env=env)
    if out.returncode != 0:
        sys.exit(f"child failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def load_environment(args):
    """Faces ``(6, S, S, 3)`` float64 and a sentence saying where they came from."""
    import diffenv

    shared = Path(os.environ.get("DIFFENV_SHARED_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data")
    folder = Path(args.skybox) if args.skybox else shared / "skybox_yokohama"
    if not folder.is_dir():
        faces = np.asarray(diffenv.procedural_envmap(args.face_size, "studio").faces, np.float64)
        return faces, f"NO REAL SKYBOX at {folder}: procedural 'studio' map instead, faces {args.face_size}x{args.face_size}"
    sub = folder / str(args.face_size)
    src = sub if sub.is_dir() else folder
    faces = np.asarray(diffenv.CubeMap.from_folder(src).faces, np.float64)
    S = faces.shape[1]
    note = f"real skybox {src}, faces {S}x{S}"
    if S > args.face_size and S % args.face_size == 0:
        k = S // args.face_size
        faces = faces.reshape(6, args.face_size, k, args.face_size, k, 3).mean(axis=(2, 4))
        note += f", box-downsampled to {args.face_size}x{args.face_size}"
    return faces, note


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="fresh processes per row (the median is reported)")
    ap.add_argument("--skybox", help="a cube-map folder (default: the shared Yokohama skybox)")
    ap.add_argument("--face-size", type=int, default=256, help="face size: a subfolder of that name, or a box downsample")
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    import diffenv
    from diffenv_cli.harness.tables import markdown_table
    from fitting.params import BOUNDS, DEFAULT_INIT

    # The children do not import fitting (it would add JAX's import to scipy's time): its
    # constants are copied above, and checked here.
    assert DEFAULT_START.tolist() == [DEFAULT_INIT["eta"]] * 3 + [DEFAULT_INIT[k] for k in ("bias", "scale", "power")]
    assert [list(BOUNDS[k]) for k in ("eta", "bias", "scale", "power")] == [[LOWER[i], UPPER[i]] for i in (0, 3, 4, 5)]
    faces, note = load_environment(args)
    env = diffenv.CubeMap.from_faces(faces)
    truth = diffenv.Dispersion(eta=tuple(TRUTH[:3]), bias=TRUTH[3], scale=TRUTH[4], power=TRUTH[5])
    targets, diffs = [], []
    for e in EYES:
        cam = diffenv.Camera.look_at(e, (0, 0, 0), (0, 1, 0), FOV, SIZE, SIZE)
        scene = diffenv.Scene(cam, diffenv.Sphere(), env, "dispersion", filter="bilinear", edges="clamp")
        target = np.asarray(diffenv.render(scene, truth))
        diffs.append(float(np.max(np.abs(render(prepare_view(faces, e), TRUTH) - target))))
        targets.append(target)
    print(f"environment: {note}", flush=True)
    print(f"numpy render vs diffenv render at the truth, float64: max |difference| per view {[f'{d:.1e}' for d in diffs]}", flush=True)
    if max(diffs) > 1e-6:
        sys.exit("the numpy renderer is not diffenv's model: stopping")

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "problem.npz"
        np.savez(data, faces=faces, targets=np.stack(targets), eyes=np.array(EYES), fov=FOV, size=SIZE)
        runs = {"diffenv": [], "cached": [], "default": [], "near": []}
        # With the caches a user can turn on (diffenv.exported.enable and JAX's persistent cache, as
        # the command line does), filled by one untimed process first: what keeping programs
        # across processes would leave of a first fit.
        cache = str(Path(tmp) / "cache")
        run_child(DIFFENV_CHILD, str(data), cache)
        for i in range(args.repeats):
            runs["diffenv"].append(run_child(DIFFENV_CHILD, str(data)))
            runs["cached"].append(run_child(DIFFENV_CHILD, str(data), cache))
            for key, x0 in (("default", DEFAULT_START), ("near", NEAR_START)):
                runs[key].append(run_child(SCIPY_CHILD, str(data), str(Path(__file__).resolve()), json.dumps(x0.tolist()))[0])
            print(f"repeat {i + 1}/{args.repeats} done", file=sys.stderr, flush=True)

    def row(label, rs, evals):
        secs = [r["seconds"] for r in rs]
        err = max(float(np.max(np.abs(np.array(r["x"]) - TRUTH))) for r in rs)
        setup = f"{statistics.median(r['setup'] for r in rs):.2f}" if rs[0]["setup"] is not None else "-"
        conv = f"{sum(r['ok'] for r in rs)}/{len(rs)}"
        return [label, f"{statistics.median(secs):.2f}", f"{min(secs):.2f}-{max(secs):.2f}", setup, f"{err:.1e}", evals(rs[0]), conv]

    scipy_evals = lambda r: f"{r['nfev']} f + {r['njev']} J ({r['nfev'] + 6 * r['njev']} renders)"
    diffenv_evals = lambda r: f"{r['evals']} local evals, {r['steps']} joint steps (+ eta scans)"
    first, steady = [r[0] for r in runs["diffenv"]], [r[1] for r in runs["diffenv"]]
    print(f"\n6-parameter dispersion fit, 2 views of {SIZE}x{SIZE}, float64, bilinear/clamp, {args.repeats} processes per row")
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPU cores; truth {TRUTH.tolist()}")
    print(f"default start {DEFAULT_START.tolist()}, near-truth start {np.round(NEAR_START, 4).tolist()}\n")
    head = ["run", "seconds (median)", "spread (min-max)", "of which setup", "max abs error to truth", "evaluations", "converged"]
    body = [
        row("diffenv first call (whole process)", first, diffenv_evals),
        row("diffenv steady (2nd call, same process)", steady, diffenv_evals),
        row("diffenv first call, caches filled by an earlier process (whole process)", [r[0] for r in runs["cached"]], diffenv_evals),
        row("scipy from default start (whole process)", runs["default"], scipy_evals),
        row("scipy from near truth (whole process)", runs["near"], scipy_evals),
    ]
    print(markdown_table(head, body))
    t_first = statistics.median(r["seconds"] for r in first)
    print()
    for key, label in (("default", "default start"), ("near", "near truth")):
        ratio = t_first / statistics.median(r["seconds"] for r in runs[key])
        print(f"diffenv first / scipy {label}: {ratio:.2f} (target <= 0.5: {'met' if ratio <= 0.5 else 'not met'})")
    cached = statistics.median(r[0]["seconds"] for r in runs["cached"]) / statistics.median(r["seconds"] for r in runs["default"])
    note = "not the target's measurement: this first fit loads its programs from the caches"
    print(f"with the caches filled ({note}): {cached:.2f} of scipy from the default start")


if __name__ == "__main__":
    main()
