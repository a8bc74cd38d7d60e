"""The fused CPU shading kernel: ``render``'s fast path in one pass over the pixels.

XLA's CPU backend runs the component-wise shading (:func:`diffenv.shading.shade_channel`) as a
fused loop that gathers each bilinear tap as a scalar load and recomputes a pixel's work per
channel. The kernel (``csrc/shade.cc``, an XLA FFI custom call built on ``pip install``) computes
the same colours in one pass per pixel over the camera's samples: the facing normal, the
reflection, one refraction per channel, the lookups and the Fresnel blend, with the reference's
operations in the reference's order (so the two agree to rounding; ``tests/test_kernel.py``).

When it is used: :func:`active` is true on the CPU backend when the library was built and
``DIFFENV_KERNEL`` is unset or ``auto``; ``DIFFENV_KERNEL=jax`` forces the pure-JAX reference
(read when a program is traced). Accelerators always take the reference. Cases the kernel does
not cover (two interfaces through a torus or a mesh, trilinear, Phong lights, mixed dtypes, float16)
take the reference too.

Derivatives: :func:`shade_image` is a ``jax.custom_jvp``. Where only the material parameters
carry tangents (the fits, with a given geometry pass and texture) the kernel also returns
d colour / d parameters, written from the reference's derivative conventions (``csrc/shade.cc``;
they agree with the reference's automatic derivatives to rounding, ``tests/test_kernel.py``).
Where the rays, normals or texels carry tangents, the tangent is the reference's JVP. Forward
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
from jax.custom_derivatives import SymbolicZero

from .errors import InputError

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
    "param_vector",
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
}
ALL_TARGETS = tuple(_SYMBOLS)
_LIBRARY = "libdiffenv_kernels.so"
MODEL_CODES = {"skybox": 0, "mirror": 1, "glass": 2, "fresnel": 3, "dielectric": 4}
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


def _rays(directions, normal, mask, inside):
    """The ray arrays as the kernel takes them: ``(spp, P, 3)`` and ``(spp, P)``."""
    spp, n = directions.shape[0], int(np.prod(directions.shape[1:-1], dtype=np.int64))
    return directions.reshape(spp, n, 3), normal.reshape(spp, n, 3), mask.reshape(spp, n), inside.reshape(spp, n)


def _target(kind: str, cfg, dtype) -> str:
    """The target's name: ``kind`` is ``shade``, ``shade_jac`` or ``normal``; ``cfg`` with the
    two-interface fields takes the ``2`` variant."""
    two = "2" if len(cfg) > 4 else ""
    head, _, tail = kind.partition("_")
    return f"diffenv_{head}{two}{'_' + tail if tail else ''}_{'f32' if np.dtype(dtype) == np.float32 else 'f64'}"


def _attrs(cfg, directions) -> dict:
    """The kernel's attributes for ``cfg`` and ``(spp, H, W, 3)`` directions."""
    model, filter, tir, size = cfg[:4]
    pixels = directions.shape[1:-1]
    two = {}
    if len(cfg) > 4:
        bounces, exit_mode, rel_eps = cfg[4:]
        two = dict(bounces=np.int64(bounces), exit=np.int64(1 if exit_mode == "fresnel" else 0), eps=np.float64(rel_eps))
    return dict(
        model=np.int64(MODEL_CODES[model]),
        filter=np.int64(1 if filter == "bilinear" else 0),
        tir=np.int64(1 if tir == "black" else 0),
        size=np.int64(size),
        spp=np.int64(directions.shape[0]),
        width=np.int64(pixels[-1] if pixels else 1),
        **two,
    )


def _tables(table) -> tuple:
    """The kernel's two texture inputs: a padded ``(N, C)`` table and an empty ``(0, C)`` border,
    or for ``table = (faces, border)`` the six unpadded faces ``(6 S S, C)`` and their one-texel
    borders ``(6 (4 S + 4), C)`` (:func:`diffenv.sampling.border_texels`)."""
    if isinstance(table, tuple):
        return table
    return table, jnp.zeros((0, table.shape[-1]), table.dtype)


def _padded(table, size: int) -> jax.Array:
    """The padded ``(N, C)`` table of either texture form (:func:`_tables`), for the reference."""
    if not isinstance(table, tuple):
        return table
    from .sampling import assemble_padded

    faces, border = table
    C = faces.shape[-1]
    return assemble_padded(faces.reshape(6, size, size, C), border.reshape(6, 4 * size + 4, C)).reshape(-1, C)


def _geo(geo, directions) -> tuple:
    """The two-interface inputs as the kernel takes them: ``(spp, P, 3)`` positions and the
    ``(4,)`` sphere (none for one interface)."""
    if not geo:
        return ()
    position, sphere = geo
    return (position.reshape(directions.shape[0], -1, 3), sphere)


def _call(cfg, directions, normal, mask, inside, table, geo, prm, jacobian: bool = False):
    """The kernel: the ``(*pixels, 3)`` image, and with ``jacobian`` also ``(*pixels, 3, 6)``,
    d image / d ``prm``. ``geo`` is ``()`` for one interface, ``(position, sphere)`` for two."""
    pixels = directions.shape[1:-1]
    n = int(np.prod(pixels, dtype=np.int64))
    dtype = np.dtype(directions.dtype)
    outs = [jax.ShapeDtypeStruct((n, 3), dtype)] + ([jax.ShapeDtypeStruct((n, 3, 6), dtype)] if jacobian else [])
    call = jax.ffi.ffi_call(_target("shade_jac" if jacobian else "shade", cfg, dtype), outs, vmap_method="sequential")
    res = call(*_rays(directions, normal, mask, inside), *_tables(table), prm, *_geo(geo, directions), **_attrs(cfg, directions))
    img = res[0].reshape(*pixels, 3)
    return (img, res[1].reshape(*pixels, 3, 6)) if jacobian else img


def _reference(cfg, directions, normal, mask, inside, table, geo, prm):
    """The pure-JAX image the kernel computes: the mean over samples of :func:`shade_channel`
    (one interface) or of :func:`shade` with ``interfaces=2`` through the sphere."""
    import equinox as eqx

    from .geometry import Hits, Sphere
    from .materials import Dielectric, Fresnel, Glass, Mirror, Skybox
    from .sampling import Texture
    from .shading import shade, shade_mean_image

    model, filter, tir, size = cfg[:4]
    params = {
        "skybox": lambda: Skybox(),
        "mirror": lambda: Mirror(),
        "glass": lambda: Glass(prm[:3]),
        "fresnel": lambda: Fresnel(prm[:3], prm[3], prm[4], prm[5]),
        "dielectric": lambda: Dielectric(prm[:3]),
    }[model]()
    tex = Texture(_padded(table, size), (size,), (0,), filter)
    z = jnp.zeros(mask.shape, directions.dtype)
    position = geo[0] if geo else jnp.zeros_like(directions)
    hits = Hits(mask, z, position, normal, inside, jnp.zeros(mask.shape, jnp.int32))
    if not geo and model != "dielectric":
        return shade_mean_image(params, tex, directions, hits, tir=tir)
    if not geo:
        return jnp.mean(shade(params, tex, directions, hits, tir=tir), axis=0)
    bounces, exit_mode, rel_eps = cfg[4:]
    sphere = eqx.tree_at(lambda s: (s.center, s.radius), Sphere(), (geo[1][:3], geo[1][3]))
    opts = dict(tir=tir, interfaces=2, geometry=sphere, max_bounces=bounces, exit_mode=exit_mode, rel_eps=rel_eps)
    return jnp.mean(shade(params, tex, directions, hits, **opts), axis=0)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _fused(cfg, directions, normal, mask, inside, table, geo, prm):
    return _call(cfg, directions, normal, mask, inside, table, geo, prm)


def _is_zero(t) -> bool:
    return isinstance(t, SymbolicZero) or getattr(t, "dtype", None) == jax.dtypes.float0


def _instantiate(t, primal):
    if not isinstance(t, SymbolicZero):
        return t
    if not jnp.issubdtype(primal.dtype, jnp.inexact):
        return np.zeros(primal.shape, jax.dtypes.float0)
    return jnp.zeros(primal.shape, primal.dtype)


def _fused_jvp(cfg, primals, tangents):
    """Only the parameters vary (the fits: a given pass and texture): the kernel's own Jacobian,
    one pass for the image and all six derivatives. Otherwise the reference's JVP."""
    model = cfg[0]
    *others, t_prm = tangents
    if all(_is_zero(t) for t in jax.tree.leaves(others, is_leaf=_is_zero)):
        if model in ("skybox", "mirror") or isinstance(t_prm, SymbolicZero):
            out = _fused(cfg, *primals)
            return out, jnp.zeros_like(out)
        out, jac = _fused_jac(cfg, *primals)
        return out, jnp.einsum("...cj,j->...c", jac, t_prm)
    out = _fused(cfg, *primals)
    tangents = jax.tree.map(_instantiate, tangents, primals, is_leaf=_is_zero)
    _, tangent = jax.jvp(functools.partial(_reference, cfg), primals, tangents)
    return out, tangent


_fused.defjvp(_fused_jvp, symbolic_zeros=True)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _fused_jac(cfg, directions, normal, mask, inside, table, geo, prm):
    """``(image, d image / d prm)`` by the kernel; its own derivatives (second order and beyond,
    e.g. ``jax.hessian`` in the parameters) are the reference's."""
    return _call(cfg, directions, normal, mask, inside, table, geo, prm, jacobian=True)


@_fused_jac.defjvp
def _fused_jac_jvp(cfg, primals, tangents):
    def reference_pair(*args):
        return _reference(cfg, *args), jax.jacfwd(lambda q: _reference(cfg, *args[:-1], q))(args[-1])

    _, tangent = jax.jvp(reference_pair, primals, tangents)
    return _fused_jac(cfg, *primals), tangent


class Case(NamedTuple):
    """The kernel's inputs for one render: static ``cfg`` ``(model, filter, tir, size)`` (with
    two interfaces also ``max_bounces, exit, rel_eps``) and arrays."""

    cfg: tuple
    directions: jax.Array  # (spp, H, W, 3)
    normal: jax.Array  # (spp, H, W, 3) outward
    mask: jax.Array  # (spp, H, W) bool
    inside: jax.Array  # (spp, H, W) bool
    table: jax.Array | tuple  # (N, C) padded, or (faces (6 S S, C), border (6 (4 S + 4), C)) unpadded
    prm: jax.Array  # (6,): eta RGB, bias, scale, power
    geo: tuple = ()  # two interfaces: (position (spp, H, W, 3), sphere (4,) centre and radius)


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

    ``tex`` is a prepared :class:`~diffenv.sampling.Texture`, or ``None`` for the scene's cube map
    as it is: the kernel then reads the faces unpadded and only their one-texel borders are
    gathered (:func:`diffenv.sampling.border_texels`), so no padded copy is made per render.
    """
    from . import materials
    from .geometry import Sphere
    from .sampling import border_texels

    if gp is None or not active():
        return None
    filter = scene.filter if tex is None else tex.filter
    faces = scene.envmap.faces if tex is None else tex.table
    model = next((name for cls, name in _NAMES if isinstance(params, getattr(materials, cls))), None)
    if model is None or scene.lights or filter != scene.filter or faces.shape[-1] < 3:
        return None
    # Two interfaces change only the refraction (a skybox or a mirror has none).
    two = scene.interfaces == 2 and model in ("glass", "fresnel", "dielectric")
    if two and type(scene.geometry) is not Sphere:
        return None
    leaves = [gp.directions, gp.hits.normal, faces, *[x for x in jax.tree.leaves(params) if hasattr(x, "dtype")]]
    arrays = [gp.directions, gp.hits.normal, faces]
    if two:
        arrays += [gp.hits.position, scene.geometry.center, scene.geometry.radius]
    dtype = jnp.result_type(*leaves)
    if any(x.dtype != dtype for x in arrays) or not covers(model, filter, dtype):
        return None
    if tex is None:
        size, C = int(faces.shape[1]), faces.shape[-1]
        table = (faces.reshape(-1, C), border_texels(faces, scene.edges).reshape(-1, C))
    else:
        size, table = int(tex.sizes[0]), tex.table
    cfg = (model, filter, scene.tir, size)
    geo = ()
    if two:
        cfg += (int(scene.max_bounces), scene.exit, REL_EPS)
        geo = (gp.hits.position, jnp.concatenate([scene.geometry.center.reshape(3), scene.geometry.radius.reshape(1)]))
    return Case(cfg, gp.directions, gp.hits.normal, gp.hits.mask, gp.hits.inside, table, param_vector(params, dtype), geo)


def image(c: Case) -> jax.Array:
    """The ``(H, W, 3)`` image of a :class:`Case` (differentiable: see the module docstring)."""
    return _fused(c.cfg, c.directions, c.normal, c.mask, c.inside, c.table, c.geo, c.prm)


def image_and_jacobian(c: Case) -> tuple[jax.Array, jax.Array]:
    """The ``(H, W, 3)`` image of a :class:`Case` and its ``(H, W, 3, 6)`` Jacobian in ``c.prm``,
    in one pass (differentiable: its own derivatives are the reference's)."""
    return _fused_jac(c.cfg, c.directions, c.normal, c.mask, c.inside, c.table, c.geo, c.prm)


def normal_terms(c: Case, target, sw) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The fit's terms of one view in one pass: ``r = sw * (image - target)``, ``J = d r / d prm``;
    returns ``(r.r / 2, J^T r (6,), J^T J (6, 6))``, summed in float64 inside the kernel.

    ``target`` is ``(H, W, 3)``, ``sw`` ``(H, W)`` (the square roots of the pixel weights). Not
    differentiable itself (the fits only solve with it).
    """
    pixels = c.directions.shape[1:-1]
    n = int(np.prod(pixels, dtype=np.int64))
    dtype = np.dtype(c.directions.dtype)
    outs = [jax.ShapeDtypeStruct((1,), dtype), jax.ShapeDtypeStruct((6,), dtype), jax.ShapeDtypeStruct((6, 6), dtype)]
    call = jax.ffi.ffi_call(_target("normal", c.cfg, dtype), outs, vmap_method="sequential")
    rays = _rays(c.directions, c.normal, c.mask, c.inside)
    extra = (*_geo(c.geo, c.directions), jnp.asarray(target, dtype).reshape(n, 3), jnp.asarray(sw, dtype).reshape(n))
    cost, g, H = call(*rays, *_tables(c.table), c.prm, *extra, **_attrs(c.cfg, c.directions))
    return cost[0], g, H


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
