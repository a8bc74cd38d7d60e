"""Triangle meshes via trimesh: a non-differentiable hit search, then a differentiable re-attachment."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from jaxtyping import Array, Float, Int

from .._errors import InputError
from .._math import cross, dot, safe_div, safe_normalize
from ._hits import Hits

__all__ = ["Mesh", "embree_available"]


def embree_available() -> bool:
    """Whether trimesh's Embree-backed ray queries (the ``embreex`` package) can be used."""
    try:
        from trimesh.ray import ray_pyembree  # noqa: F401
    except Exception:
        return False
    return bool(getattr(trimesh.ray, "has_embree", False))


_EMBREE_CACHE: dict = {}


def _embree_intersector(verts: np.ndarray, faces: np.ndarray):
    """Embree BVH for a mesh, cached by content (a fit traces the same mesh many times)."""
    import hashlib

    from trimesh.ray.ray_pyembree import RayMeshIntersector

    key = hashlib.sha1(verts.tobytes() + faces.tobytes()).hexdigest()
    if key not in _EMBREE_CACHE:
        if len(_EMBREE_CACHE) > 8:
            _EMBREE_CACHE.clear()
        _EMBREE_CACHE[key] = RayMeshIntersector(trimesh.Trimesh(verts, faces, process=False))
    return _EMBREE_CACHE[key]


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
    """

    vertices: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    vertex_normals: Float[Array, "V 3"]
    smooth: bool = eqx.field(static=True, default=True)
    watertight: bool = eqx.field(static=True, default=False)
    backend: str = eqx.field(static=True, default="auto")

    def __check_init__(self):
        if self.backend not in ("auto", "embree", "jax"):
            raise InputError(f"must be 'auto', 'embree' or 'jax', got {self.backend!r}", field="mesh.backend")

    @property
    def closed(self) -> bool:
        return self.watertight

    @property
    def scale(self):
        lo = jnp.min(self.vertices, axis=0)
        hi = jnp.max(self.vertices, axis=0)
        return 0.5 * jnp.linalg.norm(hi - lo)

    @classmethod
    def from_trimesh(cls, mesh: trimesh.Trimesh, *, smooth: bool = True, backend: str = "auto", source: object = "mesh") -> "Mesh":
        """From a :class:`trimesh.Trimesh`. Degenerate triangles are dropped with a warning.

        Raises:
            InputError: empty mesh or non-finite vertices.
        """
        if not isinstance(mesh, trimesh.Trimesh):
            raise InputError(f"expected a trimesh.Trimesh, got {type(mesh).__name__}", path=source)
        if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
            raise InputError("mesh has no triangles", path=source)
        if not np.all(np.isfinite(mesh.vertices)):
            raise InputError("mesh has non-finite (NaN or Inf) vertex coordinates", path=source)
        mesh = mesh.copy()
        mesh.merge_vertices()
        good = mesh.nondegenerate_faces() if hasattr(mesh, "nondegenerate_faces") else mesh.area_faces > 0
        good = np.asarray(good) & (mesh.area_faces > 0)
        if not np.all(good):
            warnings.warn(f"{source}: dropped {int((~good).sum())} degenerate triangle(s)", stacklevel=2)
            mesh.update_faces(good)
            mesh.remove_unreferenced_vertices()
        if len(mesh.faces) == 0:
            raise InputError("mesh has no non-degenerate triangles", path=source)
        dtype = jnp.result_type(float)
        return cls(
            jnp.asarray(mesh.vertices, dtype),
            jnp.asarray(mesh.faces, jnp.int32),
            jnp.asarray(mesh.vertex_normals, dtype),
            smooth,
            bool(mesh.is_watertight),
            backend,
        )

    @classmethod
    def from_file(cls, path: str | os.PathLike, *, smooth: bool = True, backend: str = "auto") -> "Mesh":
        """Load OBJ, PLY, STL, GLB, ... through trimesh; a multi-object scene is merged into one mesh."""
        path = Path(path)
        if not path.is_file():
            raise InputError("mesh file not found", path=path)
        try:
            loaded = trimesh.load(path, force="mesh")
        except Exception as exc:
            raise InputError(f"cannot read mesh ({type(exc).__name__}: {exc})", path=path) from None
        if isinstance(loaded, trimesh.Scene):
            geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
            if not geoms:
                raise InputError("mesh file holds no triangles", path=path)
            loaded = trimesh.util.concatenate(geoms)
        return cls.from_trimesh(loaded, smooth=smooth, backend=backend, source=path)

    def to_trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(np.asarray(self.vertices), np.asarray(self.faces), process=False)

    # -- hit search (no gradients) -------------------------------------------------------------
    def _search_jax(self, o, d, t_min, ray_chunk=2048, tri_chunk=1024):
        tri = self.vertices[self.faces]  # (F, 3, 3)
        F = tri.shape[0]
        nt = -(-F // tri_chunk)
        pad = nt * tri_chunk - F
        tri = jnp.concatenate([tri, jnp.zeros((pad, 3, 3), tri.dtype)])  # zero triangles: det = 0, no hit
        tri = tri.reshape(nt, tri_chunk, 3, 3)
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

        idx = jax.lax.map(per_rays, (oo, dd)).reshape(-1)[:R]
        return idx

    def _search_embree(self, o, d, t_min):
        def cb(verts, faces, o_, d_, tmin_):
            o_ = np.asarray(o_, np.float64)
            d_ = np.asarray(d_, np.float64)
            out = np.full(o_.shape[0], -1, np.int32)
            if o_.shape[0] == 0:
                return out
            inter = _embree_intersector(np.asarray(verts, np.float64), np.asarray(faces, np.int64))
            # Embree has no t_min: start the rays at t_min (the hit is recomputed in JAX anyway).
            out[:] = inter.intersects_first(o_ + float(tmin_) * d_, d_)
            return out

        shape = jax.ShapeDtypeStruct((o.shape[0],), jnp.int32)
        verts = jax.lax.stop_gradient(self.vertices)
        return jax.pure_callback(cb, shape, verts, self.faces, o, d, jnp.asarray(t_min, o.dtype), vmap_method="sequential")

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
