"""Geometry: analytic shapes and triangle meshes; ``intersect`` returns :class:`Hits`."""

from .hits import Hits as Hits
from .mesh import Mesh as Mesh
from .mesh import embree_available as embree_available
from .plane import Plane as Plane
from .sphere import Sphere as Sphere
from .torus import Torus as Torus

__all__ = ["Hits", "Mesh", "Plane", "Sphere", "Torus", "embree_available"]
