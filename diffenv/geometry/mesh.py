"""Triangle meshes via trimesh: a non-differentiable hit search, then a differentiable re-attachment."""

from __future__ import annotations

import hashlib
import os
import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ..errors import InputError
from ..limits import COORD_MAX, SIZE_MAX, SIZE_MIN, check_coords, check_size, format_number
from ..safemath import cross, dot, safe_div, safe_normalize
from .cleaning import clean_mesh, load_failure_reason, mesh_size
from .hits import Hits

if TYPE_CHECKING:  # imported where a mesh is loaded or converted: importing trimesh costs about a second
    import trimesh

__all__ = ["Mesh", "embree_available"]


def embree_available() -> bool:
    """Whether trimesh's Embree-backed ray queries (the ``embreex`` package) can be used."""
    try:
        import trimesh.ray
        from trimesh.ray import ray_pyembree  # noqa: F401
    except Exception:
        return False
    return bool(getattr(trimesh.ray, "has_embree", False))


# -- Embree hit search -------------------------------------------------------------------------
# The BVH is built straight with embreex (what trimesh's RayMeshIntersector wraps), so a query is
# one float32 conversion and one `scene.run` per chunk: trimesh's `intersects_first` adds
# float64 round trips, a unitize and a per-call mesh hash that cost about 2x the Embree time.
_EMBREE_CACHE: OrderedDict = OrderedDict()
_EMBREE_CACHE_SIZE = 8
_EMBREE_LOCK = threading.Lock()
_EMBREE_POOL: ThreadPoolExecutor | None = None
# Below this many rays a query runs on the calling thread (a pool hand-off costs more than it saves).
_EMBREE_CHUNK = 16384
# Threads for one query (embreex releases the GIL); None: os.cpu_count(), at most 8. The
# DIFFENV_EMBREE_THREADS environment variable overrides it; read at every query, not at trace time.
_EMBREE_THREADS: int | None = None


def _embree_threads() -> int:
    n = os.environ.get("DIFFENV_EMBREE_THREADS") or _EMBREE_THREADS or min(os.cpu_count() or 1, 8)
    return max(1, int(n))


class _EmbreeBVH:
    """An Embree scene of one mesh, shifted and scaled to a ~100-unit box as trimesh does (float32 precision)."""

    def __init__(self, verts: np.ndarray, faces: np.ndarray):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        v = np.asarray(verts, np.float64)
        self.origin = v.min(axis=0)
        extent = float(np.linalg.norm(v.max(axis=0) - self.origin))
        self.factor = 100.0 / extent if extent > 0 else 1.0
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self.scene, vertices=((v - self.origin) * self.factor).astype(np.float32), indices=np.asarray(faces, np.int32))
        # embreex commits the scene on its first run; do it now, on one thread, so that later
        # runs can go concurrently (Embree's queries on a committed scene are thread-safe).
        self.scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))

    def first(self, o: np.ndarray, d: np.ndarray, t_min: float) -> np.ndarray:
        """Index of the first triangle hit with ``t > t_min`` (-1 on a miss), int32 ``(R,)``."""
        # Embree has no t_min: start the rays at t_min (the hit is recomputed in JAX anyway).
        # Shift and scale in the rays' own precision (float32 rays stay float32, no copies to
        # float64); Embree itself works in float32.
        dt = np.float32 if o.dtype == np.float32 else np.float64
        x = o.astype(dt, copy=True)
        if t_min:
            x += dt(t_min) * d
        x -= self.origin.astype(dt)
        x *= dt(self.factor)
        x = np.ascontiguousarray(x, np.float32)
        # Directions need not be unit length for a first-hit index, so no unitize.
        dd = np.ascontiguousarray(d, np.float32)
        R = x.shape[0]
        out = np.empty(R, np.int32)
        workers = min(_embree_threads(), max(1, R // _EMBREE_CHUNK))
        if workers == 1:
            out[:] = self.scene.run(x, dd)
            return out
        # embreex releases the GIL inside run: contiguous slices on a few threads.
        bounds = np.linspace(0, R, workers + 1).astype(int)

        def run(k):
            a, b = bounds[k], bounds[k + 1]
            out[a:b] = self.scene.run(x[a:b], dd[a:b])

        list(_pool(workers).map(run, range(workers)))
        return out


def _pool(workers: int) -> ThreadPoolExecutor:
    global _EMBREE_POOL
    with _EMBREE_LOCK:
        if _EMBREE_POOL is None or _EMBREE_POOL._max_workers < workers:
            # An old, smaller pool is left to finish its work and be collected.
            _EMBREE_POOL = ThreadPoolExecutor(workers, thread_name_prefix="diffenv-embree")
        return _EMBREE_POOL


def _embree_bvh(verts: np.ndarray, faces: np.ndarray) -> _EmbreeBVH:
    """Embree BVH for a mesh, cached by content (a fit traces the same mesh many times).

    The key hashes the vertex and face bytes (about 0.3 ms for 10k triangles, against ~25 ms
    for a 512x512 query): the callback sees fresh numpy views of the JAX buffers every call,
    so neither object identity nor buffer addresses can tell whether the mesh changed.
    """
    key = (verts.shape, verts.dtype.str, faces.shape, hashlib.blake2b(verts.tobytes() + faces.tobytes(), digest_size=16).digest())
    with _EMBREE_LOCK:
        bvh = _EMBREE_CACHE.get(key)
        if bvh is not None:
            _EMBREE_CACHE.move_to_end(key)
            return bvh
    bvh = _EmbreeBVH(verts, faces)
    with _EMBREE_LOCK:
        _EMBREE_CACHE[key] = bvh
        while len(_EMBREE_CACHE) > _EMBREE_CACHE_SIZE:
            _EMBREE_CACHE.popitem(last=False)  # least recently used
    return bvh


def _moller_trumbore(o, d, v0, v1, v2):
    """Ray/triangle test; returns (ok, t, u, v). Degenerate triangles (det = 0) never hit."""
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


class Mesh(eqx.Module):
    """A triangle mesh with smooth (interpolated vertex normals) or flat shading normals.

    Attributes:
        vertices: ``(V, 3)``; faces: ``(F, 3)`` int32 with counter-clockwise (outward) winding;
        vertex_normals: ``(V, 3)`` unit; smooth: interpolate vertex normals by barycentric
        coordinates (static); watertight: whether trimesh found the mesh closed (static);
        backend: hit search ``"auto"`` (Embree when available, else ``"jax"``), ``"embree"`` or
        ``"jax"`` (brute force in chunks, runs inside jit and on any JAX device) (static).

    Intersection finds each ray's triangle without gradients, then recomputes the hit on that
    triangle with Möller-Trumbore in JAX, so ``t``, the position and the normal are
    differentiable with respect to the vertices and the rays (away from triangle edges, where
    the triangle changes). Rays exactly through an edge may hit either neighbour.

    The Embree search runs in ``jax.pure_callback`` (CPU, float32, on up to 8 threads; see
    ``DIFFENV_EMBREE_THREADS``) with the BVH cached by mesh content; its operands carry no
    tangents, so ``jit``, ``vmap`` (one callback per batch element), ``jvp`` and ``grad`` all
    work through it.
    """

    vertices: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    vertex_normals: Float[Array, "V 3"]
    smooth: bool = eqx.field(static=True, default=True)
    watertight: bool = eqx.field(static=True, default=False)
    backend: str = eqx.field(static=True, default="auto")

    backends: ClassVar[tuple[str, ...]] = ("auto", "embree", "jax")

    def __check_init__(self):
        if self.backend not in self.backends:
            raise InputError(f"expected one of {list(self.backends)}, got {self.backend!r}", field="mesh.backend")

    @property
    def closed(self) -> bool:
        return self.watertight

    @property
    def scale(self):
        lo = jnp.min(self.vertices, axis=0)
        hi = jnp.max(self.vertices, axis=0)
        return 0.5 * jnp.linalg.norm(hi - lo)

    @classmethod
    def from_trimesh(
        cls,
        mesh: trimesh.Trimesh,
        *,
        smooth: bool = True,
        backend: str = "auto",
        scale: float = 1.0,
        translate=(0.0, 0.0, 0.0),
        source: object = "mesh",
    ) -> "Mesh":
        """From a :class:`trimesh.Trimesh`, cleaned with tolerances relative to its size, then scaled and moved.

        Cleaning: vertices closer than ``MERGE_REL`` (1e-8) of the mesh size (its bounding-box
        diagonal) are merged, and triangles thinner than ``DEGENERATE_REL`` (1e-12) of it (zero
        area up to float64 rounding) are dropped with a warning. Both are relative, so a mesh
        and the same mesh in other units keep the same triangles. Then vertices become
        ``scale * v + translate``; this comes after cleaning, so neither changes which
        triangles survive (nor the normals, nor ``watertight``).

        Raises:
            InputError: an empty mesh, non-finite vertices, faces referring to missing vertices,
                no non-degenerate triangle, ``scale`` outside [1e-6, 1e6], ``translate`` or the
                final vertices outside ``|x| <= 1e6``, or a final size outside [1e-6, 1e6]
                (:mod:`diffenv.limits`).
        """
        check_size(scale, "mesh.scale")
        translate = np.asarray(translate, dtype=np.float64)
        if translate.shape != (3,):
            raise InputError(f"expected 3 numbers, got shape {translate.shape}", field="mesh.translate")
        check_coords(translate, "mesh.translate")
        import trimesh

        if not isinstance(mesh, trimesh.Trimesh):
            raise InputError(f"expected a trimesh.Trimesh, got {type(mesh).__name__}", path=source)
        mesh = clean_mesh(mesh, source)
        size = float(scale) * mesh_size(mesh.vertices)
        if not SIZE_MIN <= size <= SIZE_MAX:
            after = " after scale" if scale != 1 else ""
            lo, hi = format_number(SIZE_MIN), format_number(SIZE_MAX)
            raise InputError(
                f"mesh size (bounding-box diagonal) {format_number(size, 3)}{after} is outside the supported [{lo}, {hi}]", path=source
            )
        verts = np.asarray(mesh.vertices, np.float64) * float(scale) + translate
        reach = float(np.max(np.abs(verts)))
        if reach > COORD_MAX:
            moved = " after scale and translate" if scale != 1 or np.any(translate) else ""
            limit = format_number(COORD_MAX)
            raise InputError(
                f"vertex coordinates reach {format_number(reach, 3)}{moved}; the supported range is |x| <= {limit}", path=source
            )
        dtype = jnp.result_type(float)
        return cls(
            jnp.asarray(verts, dtype),
            jnp.asarray(mesh.faces, jnp.int32),
            jnp.asarray(mesh.vertex_normals, dtype),
            smooth,
            bool(mesh.is_watertight),
            backend,
        )

    @classmethod
    def from_file(
        cls, path: str | os.PathLike, *, smooth: bool = True, backend: str = "auto", scale: float = 1.0, translate=(0.0, 0.0, 0.0)
    ) -> "Mesh":
        """Load OBJ, PLY, STL, GLB, ... through trimesh; a multi-object scene is merged into one mesh.

        The file is read without trimesh's own processing (which merges vertices with an
        absolute tolerance) and cleaned as :meth:`from_trimesh` describes; ``scale`` and
        ``translate`` are applied after cleaning.

        Raises:
            InputError: naming the file: missing, not a mesh trimesh can read (with trimesh's
                reason where it says something), no triangles, or any error of :meth:`from_trimesh`.
        """
        path = Path(path)
        if not path.is_file():
            raise InputError("mesh file not found", path=path)
        import trimesh

        try:
            loaded = trimesh.load(path, force="mesh", process=False)
        except Exception as exc:  # trimesh's readers raise anything from KeyError to ImportError on bad bytes
            raise InputError(f"not a mesh trimesh can read ({load_failure_reason(exc, path)})", path=path) from None
        if isinstance(loaded, trimesh.Scene):
            geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
            if not geoms:
                raise InputError("not a mesh trimesh can read (no triangles found)", path=path)
            loaded = trimesh.util.concatenate(geoms)
        if isinstance(loaded, trimesh.Trimesh) and len(loaded.faces) == 0:
            raise InputError("no triangles found: not a mesh trimesh can read, or an empty mesh", path=path)
        return cls.from_trimesh(loaded, smooth=smooth, backend=backend, scale=scale, translate=translate, source=path)

    def to_trimesh(self) -> trimesh.Trimesh:
        import trimesh

        return trimesh.Trimesh(np.asarray(self.vertices), np.asarray(self.faces), process=False)

    # -- hit search (no gradients) -------------------------------------------------------------
    def _search_jax(self, o, d, t_min, ray_chunk=512, tri_chunk=256):
        # Brute force over (ray chunk x triangle chunk) tiles. Structure of arrays: each tile is a
        # few (ray_chunk, tri_chunk) planes, no trailing axis of size 3, and small enough to stay
        # in cache (the earlier (2048, 1024, 3) tiles ran ~20x slower on CPU).
        tri = jax.lax.stop_gradient(self.vertices)[self.faces]  # (F, 3, 3)
        v0 = tri[:, 0]
        comps = jnp.concatenate([v0, tri[:, 1] - v0, tri[:, 2] - v0], axis=-1).T  # (9, F): v0, e1, e2
        F = comps.shape[1]
        nt = -(-F // tri_chunk)
        # Zero triangles pad the last chunk: det = 0, never a hit.
        comps = jnp.pad(comps, ((0, 0), (0, nt * tri_chunk - F))).reshape(9, nt, tri_chunk).transpose(1, 0, 2)
        R = o.shape[0]
        ray_chunk = max(1, min(ray_chunk, R))
        nr = -(-R // ray_chunk)
        rpad = nr * ray_chunk - R
        oo = jnp.concatenate([o, jnp.zeros((rpad, 3), o.dtype)]).reshape(nr, ray_chunk, 3)
        dd = jnp.concatenate([d, jnp.ones((rpad, 3), d.dtype)]).reshape(nr, ray_chunk, 3)
        t_min = jnp.asarray(t_min, o.dtype)

        def per_rays(args):
            ro, rd = args
            ox, oy, oz = (ro[:, i : i + 1] for i in range(3))
            dx, dy, dz = (rd[:, i : i + 1] for i in range(3))

            def step(carry, xs):
                best_t, best_i = carry
                k, c = xs
                ax, ay, az, e1x, e1y, e1z, e2x, e2y, e2z = (c[i][None, :] for i in range(9))
                # Möller-Trumbore, as _moller_trumbore, written out per component.
                px, py, pz = dy * e2z - dz * e2y, dz * e2x - dx * e2z, dx * e2y - dy * e2x
                det = e1x * px + e1y * py + e1z * pz
                nz = det != 0
                inv = jnp.where(nz, 1.0 / jnp.where(nz, det, 1.0), 0.0)
                sx, sy, sz = ox - ax, oy - ay, oz - az
                u = (sx * px + sy * py + sz * pz) * inv
                qx, qy, qz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
                v = (dx * qx + dy * qy + dz * qz) * inv
                t = (e2x * qx + e2y * qy + e2z * qz) * inv
                ok = nz & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > t_min)
                t = jnp.where(ok, t, jnp.inf)
                j = jnp.argmin(t, axis=-1).astype(jnp.int32)
                tj = jnp.min(t, axis=-1)
                better = tj < best_t
                return (jnp.where(better, tj, best_t), jnp.where(better, j + k * tri_chunk, best_i)), None

            init = (jnp.full((ray_chunk,), jnp.inf, o.dtype), jnp.full((ray_chunk,), -1, jnp.int32))
            (bt, bi), _ = jax.lax.scan(step, init, (jnp.arange(nt, dtype=jnp.int32), comps))
            return jnp.where(jnp.isfinite(bt), bi, -1)

        idx = jax.lax.map(per_rays, (oo, dd)).reshape(-1)[:R]
        return idx

    def _search_embree(self, o, d, t_min):
        def cb(verts, faces, o_, d_, tmin_):
            o_ = np.asarray(o_)
            if o_.shape[0] == 0:
                return np.full(0, -1, np.int32)
            return _embree_bvh(np.asarray(verts), np.asarray(faces)).first(o_, np.asarray(d_), float(tmin_))

        shape = jax.ShapeDtypeStruct((o.shape[0],), jnp.int32)
        verts = jax.lax.stop_gradient(self.vertices)
        # Every operand carries no tangent: pure_callback has no JVP rule, and t_min (e.g.
        # rel_eps * self.scale, a function of the vertices) would otherwise give it one.
        t_min = jax.lax.stop_gradient(jnp.asarray(t_min, o.dtype))
        return jax.pure_callback(cb, shape, verts, self.faces, o, d, t_min, vmap_method="sequential")

    def intersect(self, origins, directions, t_min=0.0) -> Hits:
        """First hit with ``t > t_min`` (see the class docstring)."""
        batch = origins.shape[:-1]
        o = jax.lax.stop_gradient(jnp.broadcast_to(origins, directions.shape).reshape(-1, 3))
        d = jax.lax.stop_gradient(directions.reshape(-1, 3))
        use_embree = self.backend == "embree" or (self.backend == "auto" and embree_available())
        if self.backend == "embree" and not embree_available():
            raise InputError("backend 'embree' needs the embreex package (pip install embreex)", field="mesh.backend")
        idx = self._search_embree(o, d, t_min) if use_embree else self._search_jax(o, d, t_min)
        idx = idx.reshape(batch)
        mask = idx >= 0
        safe_idx = jnp.where(mask, idx, 0)
        fv = self.faces[safe_idx]
        v0, v1, v2 = (self.vertices[fv[..., i]] for i in range(3))
        _, t, u, v = _moller_trumbore(origins, directions, v0, v1, v2)
        geo = safe_normalize(cross(v1 - v0, v2 - v0))
        if self.smooth:
            n0, n1, n2 = (self.vertex_normals[fv[..., i]] for i in range(3))
            n = safe_normalize((1 - u - v)[..., None] * n0 + u[..., None] * n1 + v[..., None] * n2)
            # Keep the shading normal on the geometric normal's side (it can flip at creases).
            n = jnp.where((dot(n, geo) < 0)[..., None], geo, n)
        else:
            n = geo
        hits = Hits.build(mask, t, origins, directions, n, prim=jnp.where(mask, idx, -1).astype(jnp.int32))
        # Inside/outside from the geometric normal, which the winding defines.
        inside = mask & (dot(directions, geo) > 0)
        return eqx.tree_at(lambda h: h.inside, hits, inside)
