"""Cleaning triangle meshes with tolerances relative to their size, and why trimesh could not read a file."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError

if TYPE_CHECKING:  # trimesh is imported where a mesh is cleaned (importing it costs about a second)
    import trimesh

__all__ = ["DEGENERATE_REL", "MERGE_REL", "OFFSET_MAX", "clean_mesh", "load_failure_reason", "mesh_size"]

# Tolerances relative to the mesh size (its bounding-box diagonal), so that a mesh in metres and
# the same mesh in millimetres keep the same triangles (trimesh's defaults are absolute: the Utah
# teapot, 17 units across, scaled by 0.12 lost two real slivers and its watertightness).
# Vertices closer than MERGE_REL * size are merged (trimesh's 1e-8, made relative). A triangle
# is degenerate when thinner than DEGENERATE_REL * size: zero area up to float64 rounding. Real
# slivers are kept (the teapot's thinnest is 2.3e-9 of its size; dropping one opens a hole).
MERGE_REL = 1e-8
DEGENERATE_REL = 1e-12
# The merge rounds coordinates / tolerance to 64-bit integers: vertices at most this many mesh
# sizes from the origin keep that in range (9.2e18 > 1e10 / 1e-8 * 10).
OFFSET_MAX = 1e10


def mesh_size(v) -> float:
    """The bounding-box diagonal of the vertices ``(V, 3)``."""
    v = np.asarray(v, np.float64)
    return float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))


def clean_mesh(mesh: trimesh.Trimesh, source) -> trimesh.Trimesh:
    """A copy of ``mesh`` with vertices merged and degenerate triangles dropped (relative tolerances, see above)."""
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise InputError("mesh has no triangles", path=source)
    v = np.asarray(mesh.vertices, np.float64)
    if not np.all(np.isfinite(v)):
        raise InputError("mesh has non-finite (NaN or Inf) vertex coordinates", path=source)
    f = np.asarray(mesh.faces)
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(f"mesh faces refer to vertices outside 0..{len(v) - 1}", path=source)
    used = v[np.unique(f)]
    size = mesh_size(used)
    if size == 0:
        raise InputError("mesh has no non-degenerate triangles (all its vertices coincide)", path=source)
    far = float(np.max(np.abs(used)))
    if far > OFFSET_MAX * size:
        raise InputError(f"mesh lies {far:.3g} from the origin, more than {OFFSET_MAX:g} times its size {size:.3g}", path=source)
    mesh = mesh.copy()
    # Rounding to 10**-digits, between 0.1x and 1x the relative tolerance.
    mesh.merge_vertices(digits_vertex=int(np.ceil(-np.log10(MERGE_REL * size))))
    area = mesh.area_faces
    from trimesh.triangles import nondegenerate

    good = nondegenerate(mesh.triangles, areas=area, height=DEGENERATE_REL * size) & (area > 0)
    if not np.all(good):
        warnings.warn(f"{source}: dropped {int((~good).sum())} degenerate triangle(s)", stacklevel=3)
        mesh.update_faces(good)
        mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise InputError("mesh has no non-degenerate triangles", path=source)
    return mesh


def load_failure_reason(exc: Exception, path: Path) -> str:
    """trimesh's reason for failing to read ``path``, where it is about the file; else which reader failed.

    Readers fed bytes of another format fail inside their own code (a KeyError, an ImportError
    of a text-encoding detector): those messages say nothing about the file.
    """
    msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if isinstance(exc, (NotImplementedError, ValueError, OSError)) and not isinstance(exc, UnicodeError) and msg and len(msg) <= 200:
        return msg
    kind = path.suffix.lower().lstrip(".")
    return f"its {kind} reader failed" if kind else "its reader failed"
