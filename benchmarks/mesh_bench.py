"""Mesh hit-search benchmark: diffenv's Mesh.intersect against trimesh's own Embree queries.

    .venv/bin/python benchmarks/mesh_bench.py               # full run (teapot 512x512, 100k mesh)
    .venv/bin/python benchmarks/mesh_bench.py --quick       # smaller, for a smoke test

Sections (each prints a markdown table; times are medians of interleaved repetitions, so that a
machine shared with other work slows every method alike: the harness's timing loop,
``diffenv_cli.harness.timing.time_calls``):

1. Primary hits of the 9.4k-triangle Utah teapot (``../shared/data/meshes``, else a trimesh torus
   of similar size) at ``--size`` (512x512 = 262,144 rays): trimesh ``intersects_first`` (triangle
   index only) and ``intersects_location`` (first hit with its location), against diffenv's jitted
   ``Mesh.intersect`` (Embree search in ``jax.pure_callback`` + differentiable Möller-Trumbore
   re-attachment: t, position, normal): the search as it was before this benchmark (trimesh's
   RayMeshIntersector, float64 copies, a sha1 of the mesh per call), and now (embreex directly,
   float32, on 1 thread and on all threads). Ratios are to ``intersects_first``.
2. The pure-JAX brute-force backend against Embree at ``--jax-size``.
3. A ~100k-triangle mesh (trimesh torus): primary hits at ``--size``, and a full 512x512 render
   (``fresnel`` model, ``interfaces=2``), with the peak resident memory (``ru_maxrss``).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import trimesh

import diffenv
from diffenv.safemath import cross, dot, safe_div
from diffenv_cli.harness.tables import markdown_table
from diffenv_cli.harness.timing import peak_rss_mib, time_call, time_calls

TEAPOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes" / "utah_teapot_solid.stl"


def interleaved(fns: dict, reps: int) -> dict:
    """Median wall time (s) per function over ``reps`` round-robin rounds (after one call each)."""
    return {k: t.median_s for k, t in time_calls(fns, reps).items()}


def first_call(f):
    """Wall time (s) of one call of ``f`` (its compilation or build, when it is the first)."""
    return time_call(f, repeats=0).first_s


def embree_threads() -> int:
    """Threads of one Embree query: ``$DIFFENV_EMBREE_THREADS``, else the CPU count, at most 8 (diffenv's rule)."""
    return max(1, int(os.environ.get("DIFFENV_EMBREE_THREADS") or min(os.cpu_count() or 1, 8)))


# -- the search as it was before (HEAD of diffenv/geometry/mesh.py), for a before/after row -------
_LEGACY_CACHE: dict = {}


def _legacy_search(self, o, d, t_min):
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    def cb(verts, faces, o_, d_, tmin_):
        o_ = np.asarray(o_, np.float64)
        d_ = np.asarray(d_, np.float64)
        out = np.full(o_.shape[0], -1, np.int32)
        if o_.shape[0] == 0:
            return out
        verts, faces = np.asarray(verts, np.float64), np.asarray(faces, np.int64)
        key = hashlib.sha1(verts.tobytes() + faces.tobytes()).hexdigest()
        if key not in _LEGACY_CACHE:
            _LEGACY_CACHE[key] = RayMeshIntersector(trimesh.Trimesh(verts, faces, process=False))
        out[:] = _LEGACY_CACHE[key].intersects_first(o_ + float(tmin_) * d_, d_)
        return out

    shape = jax.ShapeDtypeStruct((o.shape[0],), jnp.int32)
    verts = jax.lax.stop_gradient(self.vertices)
    t_min = jax.lax.stop_gradient(jnp.asarray(t_min, o.dtype))
    return jax.pure_callback(cb, shape, verts, self.faces, o, d, t_min, vmap_method="sequential")


class LegacyMesh(diffenv.Mesh):
    """diffenv.Mesh with the hit searches of the previous revision."""

    def _search_embree(self, o, d, t_min):
        return _legacy_search(self, o, d, t_min)

    def _search_jax(self, o, d, t_min, ray_chunk=2048, tri_chunk=1024):
        # The previous brute force: (2048, 1024, 3) array-of-structures tiles.
        tri = self.vertices[self.faces]
        F = tri.shape[0]
        nt = -(-F // tri_chunk)
        tri = jnp.concatenate([tri, jnp.zeros((nt * tri_chunk - F, 3, 3), tri.dtype)]).reshape(nt, tri_chunk, 3, 3)
        R = o.shape[0]
        nr = -(-R // ray_chunk)
        rpad = nr * ray_chunk - R
        oo = jnp.concatenate([o, jnp.zeros((rpad, 3), o.dtype)]).reshape(nr, ray_chunk, 1, 3)
        dd = jnp.concatenate([d, jnp.ones((rpad, 3), d.dtype)]).reshape(nr, ray_chunk, 1, 3)

        def per_rays(args):
            ro, rd = args

            def step(carry, xs):
                best_t, best_i = carry
                k, tr = xs
                ok, t, _, _ = _moller_trumbore(ro, rd, tr[None, :, 0], tr[None, :, 1], tr[None, :, 2])
                t = jnp.where(ok & (t > t_min), t, jnp.inf)
                j = jnp.argmin(t, axis=-1).astype(jnp.int32)
                tj = jnp.take_along_axis(t, j[:, None], axis=-1)[:, 0]
                better = tj < best_t
                return (jnp.where(better, tj, best_t), jnp.where(better, j + k * tri_chunk, best_i)), None

            init = (jnp.full((ray_chunk,), jnp.inf, o.dtype), jnp.full((ray_chunk,), -1, jnp.int32))
            (bt, bi), _ = jax.lax.scan(step, init, (jnp.arange(nt, dtype=jnp.int32), tri))
            return jnp.where(jnp.isfinite(bt), bi, -1)

        return jax.lax.map(per_rays, (oo, dd)).reshape(-1)[:R]


def _moller_trumbore(o, d, v0, v1, v2):
    """The previous revision's ray/triangle test: ``(ok, t, u, v)``; degenerate triangles never hit."""
    e1 = v1 - v0
    e2 = v2 - v0
    p = cross(d, e2)
    det = dot(e1, p)
    inv = safe_div(1.0, det)
    s = o - v0
    u = dot(s, p) * inv
    q = cross(s, e1)
    v = dot(d, q) * inv
    t = dot(e2, q) * inv
    ok = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1)
    return ok, t, u, v


# -- scenes ------------------------------------------------------------------------------------
def teapot() -> tuple[trimesh.Trimesh, str]:
    if TEAPOT.is_file():
        return trimesh.load(TEAPOT, force="mesh"), "Utah teapot (shared data)"
    tm = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4, major_sections=98, minor_sections=48)
    return tm, "trimesh torus (teapot not present)"


def camera_for(tm: trimesh.Trimesh, size: int) -> diffenv.Camera:
    lo, hi = tm.bounds
    c = 0.5 * (lo + hi)
    r = 0.5 * float(np.linalg.norm(hi - lo))
    up = (0.0, 0.0, 1.0) if TEAPOT.is_file() and tm.faces.shape[0] == 9438 else (0.0, 1.0, 0.0)
    view = np.array([0.0, -1.0, 0.45]) if up[2] == 1.0 else np.array([0.0, 0.45, 1.0])
    eye = c + 2.2 * r * view / np.linalg.norm(view)
    return diffenv.Camera.look_at(eye, c, up=up, fov_y=40, width=size, height=size)


def fmt_ms(s):
    return f"{1e3 * s:.1f}"


def bench_primary(tm, label, size, reps, legacy=True):
    cam = camera_for(tm, size)
    o, d = cam.rays()
    o, d = o[0], d[0]
    on, dn = np.asarray(o).reshape(-1, 3), np.asarray(d).reshape(-1, 3)
    mesh = diffenv.Mesh.from_trimesh(tm, backend="embree")
    # trimesh on the same (welded, float) mesh; its Embree scene is built outside the timing.
    tmw = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces), process=False)
    ray = tmw.ray
    t_build = first_call(lambda: ray.intersects_first(on[:1], dn[:1]))
    f = eqx.filter_jit(lambda m, o, d: m.intersect(o, d))
    compile_new = first_call(lambda: f(mesh, o, d))
    fns = {
        "trimesh intersects_first": lambda: ray.intersects_first(on, dn),
        "trimesh intersects_location": lambda: ray.intersects_location(on, dn, multiple_hits=False),
    }
    compiles = {"trimesh intersects_first": t_build, "trimesh intersects_location": 0.0}
    if legacy:
        lmesh = LegacyMesh(mesh.vertices, mesh.faces, mesh.vertex_normals, mesh.smooth, mesh.watertight, "embree")
        compiles["diffenv before (trimesh search, f64)"] = first_call(lambda: f(lmesh, o, d))
        fns["diffenv before (trimesh search, f64)"] = lambda: f(lmesh, o, d)
    nthreads = embree_threads()

    def with_threads(n):
        # diffenv reads $DIFFENV_EMBREE_THREADS at every query (not at trace time).
        def run():
            old = os.environ.get("DIFFENV_EMBREE_THREADS")
            os.environ["DIFFENV_EMBREE_THREADS"] = str(n)
            try:
                return jax.block_until_ready(f(mesh, o, d))
            finally:
                if old is None:
                    del os.environ["DIFFENV_EMBREE_THREADS"]
                else:
                    os.environ["DIFFENV_EMBREE_THREADS"] = old

        return run

    fns["diffenv now, 1 thread"] = with_threads(1)
    compiles["diffenv now, 1 thread"] = compile_new
    if nthreads > 1:
        fns[f"diffenv now, {nthreads} threads"] = with_threads(nthreads)
        compiles[f"diffenv now, {nthreads} threads"] = compile_new
    med = interleaved(fns, reps)
    # Agreement with trimesh (the same triangle; shared-edge ties aside).
    h = f(mesh, o, d)
    ref = ray.intersects_first(on, dn)
    agree = float(np.mean(np.asarray(h.prim).reshape(-1) == ref))
    base = med["trimesh intersects_first"]
    rows = [[k, fmt_ms(v), f"{compiles.get(k, 0.0):.2f}", f"{v / base:.2f}x"] for k, v in med.items()]
    hdr = (
        f"{label}: {len(tm.faces)} triangles, {size}x{size} = {size * size} rays, {float(np.mean(ref >= 0)):.1%} hit; "
        f"diffenv/trimesh same triangle: {agree:.4%}"
    )
    return hdr, rows, med


def bench_jax_backend(tm, size, reps, legacy=False):
    cam = camera_for(tm, size)
    o, d = cam.rays()
    o, d = o[0], d[0]
    f = eqx.filter_jit(lambda m, o, d: m.intersect(o, d))
    mj = diffenv.Mesh.from_trimesh(tm, backend="jax")
    me = diffenv.Mesh.from_trimesh(tm, backend="embree")
    on, dn = np.asarray(o).reshape(-1, 3), np.asarray(d).reshape(-1, 3)
    ray = trimesh.Trimesh(np.asarray(me.vertices, np.float64), np.asarray(me.faces), process=False).ray
    ray.intersects_first(on[:1], dn[:1])
    cj = first_call(lambda: f(mj, o, d))
    ce = first_call(lambda: f(me, o, d))
    med = interleaved(
        {
            "trimesh intersects_first": lambda: ray.intersects_first(on, dn),
            "diffenv embree": lambda: f(me, o, d),
            "diffenv jax (brute force)": lambda: f(mj, o, d),
        },
        reps,
    )
    same = float(jnp.mean(f(mj, o, d).prim == f(me, o, d).prim))
    base = med["trimesh intersects_first"]
    comp = {"diffenv embree": ce, "diffenv jax (brute force)": cj, "trimesh intersects_first": 0.0}
    if legacy:
        # One timed call after the compile: the old tiles take tens of seconds.
        ml = LegacyMesh(mj.vertices, mj.faces, mj.vertex_normals, mj.smooth, mj.watertight, "jax")
        comp["diffenv jax before (2048x1024x3 tiles)"] = first_call(lambda: f(ml, o, d))
        med["diffenv jax before (2048x1024x3 tiles)"] = first_call(lambda: f(ml, o, d))
    rows = [[k, fmt_ms(v), f"{comp[k]:.2f}", f"{v / base:.2f}x"] for k, v in med.items()]
    return f"JAX brute-force backend, {len(tm.faces)} triangles, {size}x{size} rays; same triangle as Embree: {same:.4%}", rows


def bench_big(size, reps, sections):
    tm = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4, major_sections=sections[0], minor_sections=sections[1])
    hdr, rows, _ = bench_primary(tm, "100k mesh (trimesh torus)", size, reps, legacy=False)
    rss_before = peak_rss_mib()
    mesh = diffenv.Mesh.from_trimesh(tm, backend="embree")
    cam = camera_for(tm, size)
    scene = diffenv.Scene(cam, mesh, diffenv.procedural_envmap(128), model="fresnel", interfaces=2)
    r = eqx.filter_jit(diffenv.render)
    p = {"eta": 1 / 1.5}
    c = first_call(lambda: r(scene, p))
    med = interleaved({"render": lambda: r(scene, p)}, max(3, reps // 2))["render"]
    img = np.asarray(r(scene, p))
    rows.append([f"diffenv full render, fresnel interfaces=2 (max_bounces {scene.max_bounces})", fmt_ms(med), f"{c:.2f}", "-"])
    return hdr, rows, dict(rss_before=rss_before, rss_after=peak_rss_mib(), finite=bool(np.all(np.isfinite(img))))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=512, help="image size for primary hits (default 512)")
    ap.add_argument("--jax-size", type=int, default=96, help="image size for the JAX brute-force backend (default 96)")
    ap.add_argument("--reps", type=int, default=9, help="interleaved repetitions per method (default 9)")
    ap.add_argument(
        "--big-sections", type=int, nargs=2, default=(320, 160), help="torus sections of the big mesh (default 320 160: 102,400 triangles)"
    )
    ap.add_argument("--skip-big", action="store_true", help="skip the ~100k-triangle section")
    ap.add_argument("--legacy-jax", action="store_true", help="also time the previous JAX brute force once (slow: tens of seconds)")
    ap.add_argument("--quick", action="store_true", help="size 128, 3 reps, small big mesh (smoke test)")
    a = ap.parse_args(argv)
    if a.quick:
        a.size, a.jax_size, a.reps, a.big_sections = 128, 32, 3, (80, 40)
    print(
        f"# diffenv mesh benchmark\n\n{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.2f}; "
        f"python {sys.version.split()[0]}, jax {jax.__version__}, trimesh {trimesh.__version__}; dtype {jnp.result_type(float)}; "
        f"command: {' '.join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:]))}\n"
    )
    header = ["method", "median ms", "compile/build s", "vs intersects_first"]
    tm, label = teapot()
    hdr, rows, _ = bench_primary(tm, label, a.size, a.reps)
    print(f"## {hdr}\n\n{markdown_table(header, rows)}\n")
    hdr, rows = bench_jax_backend(tm, a.jax_size, a.reps, legacy=a.legacy_jax)
    print(f"## {hdr}\n\n{markdown_table(header, rows)}\n")
    if not a.skip_big:
        hdr, rows, info = bench_big(a.size, a.reps, a.big_sections)
        print(f"## {hdr}\n\n{markdown_table(header, rows)}\n")
        print(
            f"peak RSS: {info['rss_after']:.0f} MiB (before the 100k render: {info['rss_before']:.0f} MiB); "
            f"image finite: {info['finite']}\n"
        )
    print(f"load average at the end {os.getloadavg()[0]:.2f}; peak RSS {peak_rss_mib():.0f} MiB")


if __name__ == "__main__":
    main()
