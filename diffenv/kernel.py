"""The fused CPU shading kernel: ``render``'s fast path in one pass over the pixels.

XLA's CPU backend runs the component-wise shading (:func:`diffenv.shading.shade_channel`) as a
fused loop that gathers each bilinear tap as a scalar load and recomputes a pixel's work per
channel. The kernel (``csrc/shade.cc``, an XLA FFI custom call built on ``pip install``) computes
the same colours in one pass per pixel over the camera's samples: the facing normal, the
reflection, one refraction per channel, the lookups and the Fresnel blend, with the reference's
operations in the reference's order (so the two agree to rounding; ``tests/test_kernel.py``).
Without a geometry pass (one sample per pixel; a sphere or no geometry) it also computes the
primary rays and first hits from the camera and the sphere (``tests/test_kernel_view.py``).

When it is used: :func:`active` is true on the CPU backend when the library was built and
``DIFFENV_KERNEL`` is unset or ``auto``; ``DIFFENV_KERNEL=jax`` forces the pure-JAX reference
(read when a program is traced). Accelerators always take the reference. Cases the kernel does
not cover (two interfaces through a torus or a mesh, trilinear, Phong lights, mixed dtypes, float16)
take the reference too.

Derivatives: :func:`shade_image` is a ``jax.custom_jvp``. Where only the material parameters
carry tangents (the fits, with a given geometry pass and texture) the kernel also returns
d colour / d parameters, written from the reference's derivative conventions (``csrc/shade.cc``;
they agree with the reference's automatic derivatives to rounding, ``tests/test_kernel.py``).
Where the rays, normals, texels, the camera or the sphere carry tangents, the tangent is the
reference's JVP. For a fit's free pose, :func:`pose_tangents` carries tangents of the normals
(and with two interfaces through a sphere, of the hit points and the sphere) through the kernel,
four per pass (``fitting.kernelterms`` calls it directly, not through the JVP). Forward
and reverse mode work either way. Under ``vmap`` the call runs once per batch element.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import sys
import warnings
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .errors import InputError
from .kernelcall import MODEL_CODES
from .kernelcall import call as _call  # noqa: F401 (tests, benchmarks/stability.py)
from .kernelcall import call_view as _call_view  # noqa: F401 (tests, benchmarks/stability.py)
from .kernelcall import fused as _fused
from .kernelcall import fused_jac as _fused_jac
from .kernelcall import fused_view as _fused_view
from .kernelcall import fused_view_jac as _fused_view_jac
from .kernelcall import given_inputs as _given_inputs
from .kernelcall import reference as _reference  # noqa: F401 (tests, benchmarks/stability.py)
from .kernelcall import reference_view as _reference_view  # noqa: F401 (tests, benchmarks/stability.py)
from .kernelcall import sphere_vector as _sphere_vector
from .kernelcall import target_name as _target
from .kernelcall import view_inputs as _view_inputs

__all__ = [
    "ALL_TARGETS",
    "Case",
    "ENV",
    "MODES",
    "TARGETS",
    "active",
    "available",
    "case",
    "image",
    "image_and_jacobian",
    "library_path",
    "mode",
    "normal_terms",
    "has_pose_tangents",
    "param_vector",
    "pose_tangents",
    "shade_image",
]

ENV = "DIFFENV_KERNEL"
MODES = ("auto", "jax")
TARGETS = {np.dtype(np.float32): "diffenv_shade_f32", np.dtype(np.float64): "diffenv_shade_f64"}
_SYMBOLS = {
    "diffenv_shade_f32": "DiffenvShadeF32",
    "diffenv_shade_f64": "DiffenvShadeF64",
    "diffenv_shade_jac_f32": "DiffenvShadeJacF32",
    "diffenv_shade_jac_f64": "DiffenvShadeJacF64",
    "diffenv_normal_f32": "DiffenvNormalF32",
    "diffenv_normal_f64": "DiffenvNormalF64",
    "diffenv_shade2_f32": "DiffenvShade2F32",
    "diffenv_shade2_f64": "DiffenvShade2F64",
    "diffenv_shade2_jac_f32": "DiffenvShade2JacF32",
    "diffenv_shade2_jac_f64": "DiffenvShade2JacF64",
    "diffenv_normal2_f32": "DiffenvNormal2F32",
    "diffenv_normal2_f64": "DiffenvNormal2F64",
    "diffenv_shade_tan_f32": "DiffenvShadeTanF32",
    "diffenv_shade_tan_f64": "DiffenvShadeTanF64",
    "diffenv_shade2_tan_f32": "DiffenvShade2TanF32",
    "diffenv_shade2_tan_f64": "DiffenvShade2TanF64",
}
ALL_TARGETS = tuple(_SYMBOLS)
_LIBRARY = "libdiffenv_kernels.so"
# The renderer's surface offset for the next hit inside an object (diffenv.shading.shade's rel_eps).
REL_EPS = 1e-5


def library_path() -> Path | None:
    """Where the built kernel library is (beside the package, in any of ``diffenv.__path__``), or ``None``."""
    package = sys.modules[__name__.rpartition(".")[0]]
    for root in getattr(package, "__path__", [Path(__file__).parent]):
        p = Path(root) / _LIBRARY
        if p.is_file():
            return p
    return None


@functools.cache
def _register() -> str | None:
    """Load the library and register its targets with XLA (once); returns the library's SHA-256, or
    ``None`` when there is no library or it cannot be loaded."""
    path = library_path()
    if path is None:
        return None
    try:
        lib = ctypes.CDLL(str(path))
        if not lib.DiffenvCpuSupported():  # built for instructions (-march=native) this CPU lacks
            raise OSError("the library was built for another CPU (reinstall, or build with -C cmake.define.DIFFENV_NATIVE=OFF)")
        for target, symbol in _SYMBOLS.items():
            jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    except Exception as e:  # any failure (e.g. an FFI API newer than this jaxlib's): the reference runs
        warnings.warn(f"diffenv's fused CPU kernel ({path}) is not used: {e}", RuntimeWarning, stacklevel=2)
        return None
    return hashlib.sha256(path.read_bytes()).hexdigest()


def available() -> bool:
    """Whether the kernel library is built and registered."""
    return _register() is not None


def mode() -> str:
    """``DIFFENV_KERNEL``'s value: ``"auto"`` (the default) or ``"jax"``; anything else is an :class:`InputError`."""
    value = os.environ.get(ENV, "").strip().lower() or "auto"
    if value not in MODES:
        raise InputError(f"expected one of {list(MODES)}, got {os.environ[ENV]!r}", field=ENV)
    return value


def active() -> bool:
    """Whether programs traced now take the kernel: ``auto`` mode, the CPU backend, the library built."""
    return mode() == "auto" and jax.default_backend() == "cpu" and available()


def key_part() -> tuple:
    """What the kernel contributes to :mod:`diffenv.exportkey`: the mode and the library's hash."""
    return (mode(), _register())


def covers(model: str, filter: str, dtype) -> bool:
    """Whether the kernel implements this case (see the module docstring)."""
    return model in MODEL_CODES and filter in ("nearest", "bilinear") and np.dtype(dtype) in TARGETS


class Case(NamedTuple):
    """The kernel's inputs for one render: static ``cfg`` ``(model, filter, tir, size)`` (with
    two interfaces also ``max_bounces, exit, rel_eps``) and arrays."""

    cfg: tuple
    directions: jax.Array | None  # (spp, H, W, 3); None with a view
    normal: jax.Array | None  # (spp, H, W, 3) outward
    mask: jax.Array | None  # (spp, H, W) bool
    inside: jax.Array | None  # (spp, H, W) bool
    table: jax.Array | tuple  # (N, C) padded, or (faces (6 S S, C), border (6 (4 S + 4), C)) unpadded
    prm: jax.Array  # (6,): eta RGB, bias, scale, power
    geo: tuple = ()  # two interfaces: (position (spp, H, W, 3), sphere (4,) centre and radius); () with a view
    view: tuple = ()  # (camera, geometry): the kernel computes the rays and first hits (spp = 1)


_NAMES = (("Fresnel", "fresnel"), ("Glass", "glass"), ("Mirror", "mirror"), ("Skybox", "skybox"), ("Dielectric", "dielectric"))


def _prm(eta, bias, scale, power, dtype) -> jax.Array:
    """``(6,)``: eta RGB (a scalar repeated), bias, scale, power."""
    eta = jnp.broadcast_to(jnp.asarray(eta, dtype), (3,))
    return jnp.concatenate([eta, jnp.stack([jnp.asarray(x, dtype) for x in (bias, scale, power)])])


def param_vector(params, dtype) -> jax.Array:
    """``(6,)`` eta RGB (a scalar eta repeated), bias, scale, power of a material (0, 0, 1 where it has none)."""
    return _prm(*(getattr(params, n, d) for n, d in (("eta", 1.0), ("bias", 0.0), ("scale", 0.0), ("power", 1.0))), dtype)


def case(scene, params, gp, tex=None) -> Case | None:
    """The kernel's inputs for ``render(scene, params, gp, tex)`` (``params`` after
    :func:`~diffenv.materials.make_params`), or ``None`` where the kernel is not active or does not
    cover it. It covers the renderer's fast path (one interface, nearest or bilinear, no Phong
    lights) and its models, and two interfaces through a :class:`~diffenv.Sphere` for the
    refracting ones; with one float32 or float64 dtype for rays, normals, texels, parameters (and
    the sphere and hit points with two interfaces).

    ``gp`` is a geometry pass, or ``None``: the kernel then computes the primary rays and first
    hits itself (pixel centres at one sample per pixel; a :class:`~diffenv.Sphere` or no
    geometry, whose camera and sphere have that dtype too), and ``None`` is returned where it
    cannot (the caller then computes a pass and asks again).

    ``tex`` is a prepared :class:`~diffenv.sampling.Texture`, or ``None`` for the scene's cube map
    as it is: the kernel then reads the faces unpadded and only their one-texel borders are
    gathered (:func:`diffenv.sampling.border_texels`), so no padded copy is made per render.
    """
    from . import materials
    from .geometry import Sphere
    from .sampling import border_texels

    if not active():
        return None
    filter = scene.filter if tex is None else tex.filter
    faces = scene.envmap.faces if tex is None else tex.table
    model = next((name for cls, name in _NAMES if isinstance(params, getattr(materials, cls))), None)
    if model is None or scene.lights or filter != scene.filter or faces.shape[-1] < 3:
        return None
    # Two interfaces change only the refraction (a skybox or a mirror has none).
    two = scene.interfaces == 2 and model in ("glass", "fresnel", "dielectric")
    sphere = type(scene.geometry) is Sphere
    if two and not sphere:
        return None
    leaves = [faces, *[x for x in jax.tree.leaves(params) if hasattr(x, "dtype")]]
    arrays = [faces]
    if gp is None:
        if scene.camera.spp != 1 or not (sphere or scene.geometry is None):
            return None
        arrays += [scene.camera.eye, scene.camera.basis]
    else:
        leaves += [gp.directions, gp.hits.normal]
        arrays += [gp.directions, gp.hits.normal] + ([gp.hits.position] if two else [])
    if sphere and (two or gp is None):
        arrays += [scene.geometry.center, scene.geometry.radius]
    dtype = jnp.result_type(*leaves)
    if any(x.dtype != dtype for x in arrays) or not covers(model, filter, dtype):
        return None
    if tex is None:
        size, C = int(faces.shape[1]), faces.shape[-1]
        table = (faces.reshape(-1, C), border_texels(faces, scene.edges).reshape(-1, C))
    else:
        size, table = int(tex.sizes[0]), tex.table
    cfg = (model, filter, scene.tir, size)
    if two:
        cfg += (int(scene.max_bounces), scene.exit, REL_EPS)
    prm = param_vector(params, dtype)
    if gp is None:
        return Case(cfg, None, None, None, None, table, prm, (), (scene.camera, scene.geometry))
    geo = ()
    if two:
        geo = (gp.hits.position, _sphere_vector(scene.geometry))
    return Case(cfg, gp.directions, gp.hits.normal, gp.hits.mask, gp.hits.inside, table, prm, geo)


def image(c: Case) -> jax.Array:
    """The ``(H, W, 3)`` image of a :class:`Case` (differentiable: see the module docstring)."""
    if c.view:
        return _fused_view(c.cfg, c.view, c.table, c.prm)
    return _fused(c.cfg, c.directions, c.normal, c.mask, c.inside, c.table, c.geo, c.prm)


def image_and_jacobian(c: Case) -> tuple[jax.Array, jax.Array]:
    """The ``(H, W, 3)`` image of a :class:`Case` and its ``(H, W, 3, 6)`` Jacobian in ``c.prm``,
    in one pass (differentiable: its own derivatives are the reference's)."""
    if c.view:
        return _fused_view_jac(c.cfg, c.view, c.table, c.prm)
    return _fused_jac(c.cfg, c.directions, c.normal, c.mask, c.inside, c.table, c.geo, c.prm)


def normal_terms(c: Case, target, sw) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The fit's terms of one view in one pass: ``r = sw * (image - target)``, ``J = d r / d prm``;
    returns ``(r.r / 2, J^T r (6,), J^T J (6, 6))``, summed in float64 inside the kernel.

    ``target`` is ``(H, W, 3)``, ``sw`` ``(H, W)`` (the square roots of the pixel weights). Not
    differentiable itself (the fits only solve with it).
    """
    dtype = np.dtype(c.prm.dtype)
    if c.view:
        inputs, attrs, pixels = _view_inputs(c.cfg, c.view, c.table, c.prm)
    else:
        inputs, attrs, pixels = _given_inputs(c.cfg, c.directions, c.normal, c.mask, c.inside, c.table, c.geo, c.prm)
    n = int(np.prod(pixels, dtype=np.int64))
    outs = [jax.ShapeDtypeStruct((1,), dtype), jax.ShapeDtypeStruct((6,), dtype), jax.ShapeDtypeStruct((6, 6), dtype)]
    call = jax.ffi.ffi_call(_target("normal", c.cfg, dtype), outs, vmap_method="sequential")
    extra = (jnp.asarray(target, dtype).reshape(n, 3), jnp.asarray(sw, dtype).reshape(n))
    cost, g, H = call(*inputs, *extra, **attrs)
    return cost[0], g, H


def has_pose_tangents(c: Case) -> bool:
    """Whether :func:`pose_tangents` takes ``c``: given rays (a geometry pass), with one interface
    or with two through a sphere (a refracting model)."""
    return not c.view and (not c.geo or c.cfg[0] in ("glass", "fresnel", "dielectric"))


def pose_tangents(c: Case, dnormal, dposition=None, dsphere=None) -> tuple[jax.Array, jax.Array]:
    """The ``(H, W, 3)`` image of a :class:`Case` with given rays and its tangents ``(H, W, 3, K)``
    along ``K`` tangents of the geometry: ``dnormal`` ``(K, spp, H, W, 3)``, the tangents of the
    pass's outward normals, and with two interfaces ``dposition`` (same shape), of its hit points,
    and ``dsphere`` ``(K, 4)``, of the sphere's centre and radius (the directions, the texture and
    the parameters held; one interface reads no hit point). These are the forward derivatives of
    the reference's image, as ``jax.jvp`` of :func:`image` gives them with those tangents
    (``tests/test_kernel_pose.py``): the ``shade_tan`` and ``shade2_tan`` targets carry four
    tangents per pass through the per-ray dual numbers, so ``K > 4`` takes ``ceil(K / 4)`` passes.
    The fits use it for a free pose (:func:`fitting.kernelterms.kernel_terms`): the tangents come
    from the geometry pass's own JVP. Not differentiable itself.

    Raises ``ValueError`` where :func:`has_pose_tangents` is false, or two interfaces lack
    ``dposition`` or ``dsphere``.
    """
    if not has_pose_tangents(c):
        raise ValueError("pose_tangents needs given rays, and with two interfaces a sphere and a refracting model")
    two = bool(c.geo)
    if two and (dposition is None or dsphere is None):
        raise ValueError("pose_tangents with two interfaces needs dposition and dsphere")
    dtype = np.dtype(c.prm.dtype)
    inputs, attrs, pixels = _given_inputs(c.cfg, c.directions, c.normal, c.mask, c.inside, c.table, c.geo, c.prm)
    n = int(np.prod(pixels, dtype=np.int64))
    spp, K = c.directions.shape[0], dnormal.shape[0]
    if K < 1:
        raise ValueError("pose_tangents needs at least one tangent")
    outs = [jax.ShapeDtypeStruct((n, 3), dtype), jax.ShapeDtypeStruct((n, 3, 6), dtype)]
    call = jax.ffi.ffi_call(_target("shade_tan", c.cfg, dtype), outs, vmap_method="sequential")

    def slots(t, tail, k0):  # tangents k0 .. k0 + 3 as (4, ...), zeros past K
        t = jnp.asarray(t, dtype).reshape(K, *tail)[k0 : k0 + 4]
        return jnp.concatenate([t, jnp.zeros((4 - t.shape[0], *tail), dtype)]) if t.shape[0] < 4 else t

    img, parts = None, []
    for k0 in range(0, K, 4):
        extra = [slots(dnormal, (spp, n, 3), k0)]
        if two:
            extra += [slots(dposition, (spp, n, 3), k0), slots(dsphere, (4,), k0)]
        img, tan = call(*inputs, *extra, **attrs)
        parts.append(tan[..., : min(4, K - k0)])
    return img.reshape(*pixels, 3), jnp.concatenate(parts, axis=-1).reshape(*pixels, 3, K)


def shade_image(model: str, filter: str, tir: str, texture, directions, hits, eta, bias, scale, power):
    """The ``(H, W, 3)`` mean over samples of the fast path's colours, by the kernel.

    Args:
        model: ``"skybox" | "mirror" | "glass" | "fresnel"`` (dispersion is ``fresnel`` with an RGB eta).
        filter: ``"nearest" | "bilinear"``; ``tir``: ``"reflect" | "black"``.
        texture: the prepared :class:`~diffenv.sampling.Texture` (one level, ``(N, C >= 3)``).
        directions: ``(spp, H, W, 3)`` unit primary directions; ``hits`` their first hits.
        eta: scalar or ``(3,)``; ``bias``, ``scale``, ``power``: scalars (ignored by models without them).

    Equal to ``mean(shade_channel(...), axis=0)`` up to rounding; derivatives as the reference's.
    """
    dtype = directions.dtype
    prm = _prm(eta, bias, scale, power, dtype)
    cfg = (model, filter, tir, int(texture.sizes[0]))
    return _fused(cfg, directions, hits.normal.astype(dtype), hits.mask, hits.inside, texture.table.astype(dtype), (), prm)


# Registered on import: a program exported by diffenv.exported and loaded in a later process calls
# the targets without tracing this module's code.
_register()
