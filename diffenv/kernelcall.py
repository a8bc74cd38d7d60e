"""The fused kernel's XLA FFI calls and the pure-JAX references they equal, made differentiable.

:mod:`diffenv.kernel` decides where the kernel applies and builds its inputs (a ``Case``); this
module turns them into the custom calls of ``csrc/shade.cc`` (inputs, attributes, output shapes)
and defines their derivatives (:func:`differentiable`).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

__all__ = [
    "MODEL_CODES",
    "attributes",
    "call",
    "call_view",
    "differentiable",
    "fused",
    "fused_jac",
    "fused_view",
    "fused_view_jac",
    "given_attributes",
    "given_inputs",
    "padded_table",
    "ray_inputs",
    "reference",
    "reference_view",
    "sphere_vector",
    "target_name",
    "texture_inputs",
    "two_inputs",
    "view_inputs",
    "view_rays",
]

MODEL_CODES = {"skybox": 0, "mirror": 1, "glass": 2, "fresnel": 3, "dielectric": 4}


def ray_inputs(directions, normal, mask, inside):
    """The ray arrays as the kernel takes them: ``(spp, P, 3)`` and ``(spp, P)``."""
    spp, n = directions.shape[0], int(np.prod(directions.shape[1:-1], dtype=np.int64))
    return directions.reshape(spp, n, 3), normal.reshape(spp, n, 3), mask.reshape(spp, n), inside.reshape(spp, n)


def target_name(kind: str, cfg, dtype) -> str:
    """The target's name: ``kind`` is ``shade``, ``shade_jac``, ``normal`` or ``shade_tan``; ``cfg`` with the
    two-interface fields takes the ``2`` variant."""
    two = "2" if len(cfg) > 4 else ""
    head, _, tail = kind.partition("_")
    return f"diffenv_{head}{two}{'_' + tail if tail else ''}_{'f32' if np.dtype(dtype) == np.float32 else 'f64'}"


def attributes(cfg, spp: int, height: int, width: int, th: float = 0.0, aspect: float = 0.0) -> dict:
    """The kernel's attributes for ``cfg`` and ``(spp, height, width)`` rays (``th``, ``aspect``:
    the camera's ``tan(fov_y / 2)`` and ``width / height`` where the kernel computes the rays)."""
    model, filter, tir, size = cfg[:4]
    two = {}
    if len(cfg) > 4:
        bounces, exit_mode, rel_eps = cfg[4:]
        two = dict(bounces=np.int64(bounces), exit=np.int64(1 if exit_mode == "fresnel" else 0), eps=np.float64(rel_eps))
    return dict(
        model=np.int64(MODEL_CODES[model]),
        filter=np.int64(1 if filter == "bilinear" else 0),
        tir=np.int64(1 if tir == "black" else 0),
        size=np.int64(size),
        spp=np.int64(spp),
        width=np.int64(width),
        height=np.int64(height),
        th=np.float64(th),
        aspect=np.float64(aspect),
        **two,
    )


def given_attributes(cfg, directions) -> dict:
    """:func:`attributes` for given ``(spp, *pixels, 3)`` directions."""
    pixels = directions.shape[1:-1]
    width = pixels[-1] if pixels else 1
    return attributes(cfg, directions.shape[0], int(np.prod(pixels, dtype=np.int64)) // max(width, 1), width)


def texture_inputs(table) -> tuple:
    """The kernel's two texture inputs: a padded ``(N, C)`` table and an empty ``(0, C)`` border,
    or for ``table = (faces, border)`` the six unpadded faces ``(6 S S, C)`` and their one-texel
    borders ``(6 (4 S + 4), C)`` (:func:`diffenv.sampling.border_texels`)."""
    if isinstance(table, tuple):
        return table
    return table, jnp.zeros((0, table.shape[-1]), table.dtype)


def padded_table(table, size: int) -> jax.Array:
    """The padded ``(N, C)`` table of either texture form (:func:`texture_inputs`), for the reference."""
    if not isinstance(table, tuple):
        return table
    from .sampling import assemble_padded

    faces, border = table
    C = faces.shape[-1]
    return assemble_padded(faces.reshape(6, size, size, C), border.reshape(6, 4 * size + 4, C)).reshape(-1, C)


def two_inputs(geo, directions) -> tuple:
    """The two-interface inputs as the kernel takes them: ``(spp, P, 3)`` positions and the
    ``(4,)`` sphere (none for one interface)."""
    if not geo:
        return ()
    position, sphere = geo
    return (position.reshape(directions.shape[0], -1, 3), sphere)


def sphere_vector(sphere) -> jax.Array:
    """A sphere as the kernel takes it: ``(4,)`` centre and radius."""
    return jnp.concatenate([sphere.center.reshape(3), sphere.radius.reshape(1)])


def given_inputs(cfg, directions, normal, mask, inside, table, geo, prm) -> tuple[list, dict, tuple]:
    """Every target's leading inputs (rays, texture, an empty view, params, and for two
    interfaces position and sphere), its attributes and the pixel shape, for given rays; ``geo`` is
    ``()`` for one interface, ``(position, sphere)`` for two."""
    view = jnp.zeros((0,), directions.dtype)  # the rays are given
    rays = ray_inputs(directions, normal, mask, inside)
    inputs = [*rays, *texture_inputs(table), view, prm, *two_inputs(geo, directions)]
    return inputs, given_attributes(cfg, directions), directions.shape[1:-1]


def view_inputs(cfg, view, table, prm) -> tuple[list, dict, tuple]:
    """:func:`given_inputs` where the kernel computes the rays from ``view = (camera, geometry)``
    (a :class:`~diffenv.Sphere` or ``None``; one sample per pixel): empty ray arrays, the ``(12,)``
    or ``(16,)`` view vector (eye, basis, then the sphere's centre and radius), and for two
    interfaces an empty position and the ``(4,)`` sphere."""
    camera, geometry = view
    dtype = prm.dtype
    parts = [camera.eye.reshape(3), camera.basis.reshape(9)] + ([sphere_vector(geometry)] if geometry is not None else [])
    vec = jnp.concatenate([jnp.asarray(x, dtype) for x in parts])
    empty3, empty = jnp.zeros((0, 3), dtype), jnp.zeros((0,), bool)
    two = [empty3, vec[12:]] if len(cfg) > 4 else []
    th, aspect = math.tan(math.radians(camera.fov_y) / 2), camera.width / camera.height
    inputs = [empty3, empty3, empty, empty, *texture_inputs(table), vec, prm, *two]
    return inputs, attributes(cfg, 1, camera.height, camera.width, th, aspect), (camera.height, camera.width)


def _image_call(cfg, inputs, attrs, pixels, dtype, jacobian):
    n = int(np.prod(pixels, dtype=np.int64))
    outs = [jax.ShapeDtypeStruct((n, 3), dtype)] + ([jax.ShapeDtypeStruct((n, 3, 6), dtype)] if jacobian else [])
    res = jax.ffi.ffi_call(target_name("shade_jac" if jacobian else "shade", cfg, dtype), outs, vmap_method="sequential")(*inputs, **attrs)
    img = res[0].reshape(*pixels, 3)
    return (img, res[1].reshape(*pixels, 3, 6)) if jacobian else img


def call(cfg, directions, normal, mask, inside, table, geo, prm, jacobian: bool = False):
    """The kernel: the ``(*pixels, 3)`` image, and with ``jacobian`` also ``(*pixels, 3, 6)``,
    d image / d ``prm``. ``geo`` is ``()`` for one interface, ``(position, sphere)`` for two."""
    inputs, attrs, pixels = given_inputs(cfg, directions, normal, mask, inside, table, geo, prm)
    return _image_call(cfg, inputs, attrs, pixels, np.dtype(directions.dtype), jacobian)


def call_view(cfg, view, table, prm, jacobian: bool = False):
    """:func:`call` with the rays and first hits computed in the kernel from ``view = (camera,
    geometry)`` (one sample per pixel: :func:`view_rays`)."""
    inputs, attrs, pixels = view_inputs(cfg, view, table, prm)
    return _image_call(cfg, inputs, attrs, pixels, np.dtype(prm.dtype), jacobian)


def view_rays(cfg, view) -> tuple:
    """What the kernel computes from a view, by the reference: ``(directions, normal, mask,
    inside)`` of :func:`diffenv.geometry_pass` and the two-interface ``geo``."""
    from .geometry.hits import first_hits

    directions, h = first_hits(view)
    geo = ()
    if len(cfg) > 4:
        geo = (h.position, sphere_vector(view[1]))
    return (directions, h.normal, h.mask, h.inside), geo


def reference_view(cfg, view, table, prm):
    """:func:`reference` of the rays and hits the view gives (:func:`view_rays`)."""
    rays, geo = view_rays(cfg, view)
    return reference(cfg, *rays, table, geo, prm)


def reference(cfg, directions, normal, mask, inside, table, geo, prm):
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
    tex = Texture(padded_table(table, size), (size,), (0,), filter)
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


def _is_zero(t) -> bool:
    return isinstance(t, SymbolicZero) or getattr(t, "dtype", None) == jax.dtypes.float0


def _instantiate(t, primal):
    if not isinstance(t, SymbolicZero):
        return t
    if not jnp.issubdtype(primal.dtype, jnp.inexact):
        return np.zeros(primal.shape, jax.dtypes.float0)
    return jnp.zeros(primal.shape, primal.dtype)


def differentiable(call, reference):
    """The kernel ``call(cfg, *inputs, prm)`` as two ``jax.custom_jvp`` functions: the image, and
    ``(image, d image / d prm)`` (``jacobian=True``); ``reference(cfg, *inputs, prm)`` is the
    pure-JAX image they equal.

    Where only ``prm`` carries tangents (the fits: a given pass and texture) the image's tangent is
    the kernel's own Jacobian, one pass for the image and all six derivatives. Otherwise (rays,
    normals, texels, a camera or a sphere vary) it is the reference's JVP. The Jacobian's own
    derivatives (second order and beyond, e.g. ``jax.hessian`` in the parameters) are the
    reference's.
    """

    @functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
    def fused(cfg, *args):
        return call(cfg, *args)

    @functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
    def fused_jac(cfg, *args):
        return call(cfg, *args, jacobian=True)

    def fused_jvp(cfg, primals, tangents):
        model = cfg[0]
        *others, t_prm = tangents
        if all(_is_zero(t) for t in jax.tree.leaves(others, is_leaf=_is_zero)):
            if model in ("skybox", "mirror") or isinstance(t_prm, SymbolicZero):
                out = fused(cfg, *primals)
                return out, jnp.zeros_like(out)
            out, jac = fused_jac(cfg, *primals)
            return out, jnp.einsum("...cj,j->...c", jac, t_prm)
        out = fused(cfg, *primals)
        tangents = jax.tree.map(_instantiate, tangents, primals, is_leaf=_is_zero)
        _, tangent = jax.jvp(functools.partial(reference, cfg), primals, tangents)
        return out, tangent

    def fused_jac_jvp(cfg, primals, tangents):
        def reference_pair(*args):
            return reference(cfg, *args), jax.jacfwd(lambda q: reference(cfg, *args[:-1], q))(args[-1])

        _, tangent = jax.jvp(reference_pair, primals, tangents)
        return fused_jac(cfg, *primals), tangent

    fused.defjvp(fused_jvp, symbolic_zeros=True)
    fused_jac.defjvp(fused_jac_jvp)
    return fused, fused_jac


# Given rays: fused(cfg, directions, normal, mask, inside, table, geo, prm); from a view:
# fused_view(cfg, (camera, geometry), table, prm).
fused, fused_jac = differentiable(call, reference)
fused_view, fused_view_jac = differentiable(call_view, reference_view)
