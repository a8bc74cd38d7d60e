"""Scenes and rendering: the cached geometry pass, then shading."""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import kernel
from .camera import Camera
from .cubemap import CubeMap
from .errors import InputError
from .geometry import Hits
from .geometry.hits import first_hits
from .limits import BOUNCES_MAX
from .materials import MODELS, make_params
from .optics import Light
from .sampling import EDGES, FILTERS, Texture, prepare
from .shading import EXIT_MODES, TIR_POLICIES, has_fast_path, shade, shade_channel, shade_mean_image

__all__ = ["GeometryPass", "Scene", "geometry_pass", "prepare_texture", "render", "render_planes", "trace"]


class Scene(eqx.Module):
    """Everything but the material parameters: camera, one object, environment, model and options.

    Attributes:
        camera: :class:`Camera` (its ``spp`` sets the supersampling).
        geometry: ``Sphere``, ``Torus``, ``Plane``, ``Mesh`` or ``None`` (environment only).
        envmap: :class:`CubeMap`.
        model: ``"skybox" | "mirror" | "glossy" | "glass" | "fresnel" | "dispersion" | "dielectric"``
            (static; ``dielectric`` needs a closed object).
        filter: ``"nearest" | "bilinear" | "trilinear"`` (static, default bilinear).
        edges: ``"clamp" | "seamless"`` (static, default clamp, the lecture's GL_CLAMP).
        tir: ``"reflect"`` (default: a TIR ray takes the reflected colour) or ``"black"``.
        interfaces: 1 (the lecture's single refraction) or 2 (enter and leave the closed object;
            for ``dielectric`` the chain of internal reflections, conventions.md §4.4).
        max_bounces: internal reflections followed with ``interfaces=2`` (default 4): the TIR ones, or
            for ``dielectric`` every one (its chain).
        exit: ``"transmit"`` (no weight at the exit) or ``"fresnel"`` (``1 - w`` at the exit).
        lod: fixed trilinear level of detail, or ``None`` for the ray footprint (static).
        lights: lights for the ``glossy`` model's Phong term.
    """

    camera: Camera
    geometry: object
    envmap: CubeMap
    model: str = eqx.field(static=True, default="mirror")
    filter: str = eqx.field(static=True, default="bilinear")
    edges: str = eqx.field(static=True, default="clamp")
    tir: str = eqx.field(static=True, default="reflect")
    interfaces: int = eqx.field(static=True, default=1)
    max_bounces: int = eqx.field(static=True, default=4)
    exit: str = eqx.field(static=True, default="transmit")
    lod: float | None = eqx.field(static=True, default=None)
    lights: tuple = ()

    def __check_init__(self):
        def bad(field, value, allowed):
            raise InputError(f"expected one of {list(allowed)}, got {value!r}", field=f"scene.{field}")

        if self.model not in MODELS:
            bad("model", self.model, MODELS)
        if self.filter not in FILTERS:
            bad("filter", self.filter, FILTERS)
        if self.edges not in EDGES:
            bad("edges", self.edges, EDGES)
        if self.tir not in TIR_POLICIES:
            bad("tir", self.tir, TIR_POLICIES)
        if self.exit not in EXIT_MODES:
            bad("exit", self.exit, EXIT_MODES)
        if self.interfaces not in (1, 2):
            bad("interfaces", self.interfaces, (1, 2))
        # Each internal bounce costs compile time and derivative memory: cap them (diffenv.limits).
        if isinstance(self.max_bounces, bool) or not isinstance(self.max_bounces, int) or not 0 <= self.max_bounces <= BOUNCES_MAX:
            raise InputError(f"must be an integer in [0, {BOUNCES_MAX}], got {self.max_bounces!r}", field="scene.max_bounces")
        if self.exit == "fresnel" and self.model not in ("fresnel", "dispersion"):
            raise InputError(f"exit='fresnel' needs a Fresnel model (fresnel or dispersion), got {self.model!r}", field="scene.exit")
        if self.geometry is None and self.model != "skybox":
            raise InputError(f"model {self.model!r} needs a geometry", field="scene.geometry")
        if self.model == "dielectric" and self.geometry is not None and not getattr(self.geometry, "closed", False):
            raise InputError(
                f"model 'dielectric' needs a closed object (sphere, torus or watertight mesh), got {type(self.geometry).__name__}"
                + (" that is not watertight" if hasattr(self.geometry, "watertight") else ""),
                field="scene.geometry",
            )
        if self.interfaces == 2 and self.model in ("glass", "fresnel", "dispersion") and not getattr(self.geometry, "closed", False):
            raise InputError(
                f"interfaces=2 needs a closed (watertight) object, got {type(self.geometry).__name__}"
                + (" that is not watertight" if hasattr(self.geometry, "watertight") else ""),
                field="scene.interfaces",
            )
        if not isinstance(self.camera, Camera):
            raise InputError(f"expected a Camera, got {type(self.camera).__name__}", field="scene.camera")
        if not isinstance(self.envmap, CubeMap):
            raise InputError(f"expected a CubeMap, got {type(self.envmap).__name__}", field="scene.envmap")
        if not all(isinstance(x, Light) for x in self.lights):
            raise InputError("expected a sequence of Light", field="scene.lights")


class GeometryPass(eqx.Module):
    """The primary rays of a camera and their hits; independent of the material parameters."""

    directions: Float[Array, "spp H W 3"]
    hits: Hits


def geometry_pass(scene: Scene) -> GeometryPass:
    """Primary rays and first hits ``(spp, H, W)`` for ``scene`` (compute once, reuse across parameters).

    Pass the result to :func:`render` as ``geometry_pass`` to skip the hit search when the same
    scene is shaded with many parameter sets (the fits do this). Compiled
    (:func:`pass_of`, ``equinox.filter_jit``), and keyed on the camera and geometry alone (the
    model, filter and cube map do not enter it): called outside a ``jit`` it runs one program
    instead of dispatching every operation alone, which compiled each one (a 96x96 view at 16
    spp: 1.5 s against 6.0 s on its first call); inside a ``jit`` it is inlined.
    """
    return _pass_jit((scene.camera, scene.geometry))


def pass_of(camera_geometry: tuple) -> GeometryPass:
    """The geometry pass of a ``(camera, geometry)`` pair, uncompiled: what :func:`geometry_pass`
    compiles (and :mod:`diffenv.exported` can keep across processes, as the fits do)."""
    return GeometryPass(*first_hits(camera_geometry))


_pass_jit = eqx.filter_jit(pass_of)


def prepare_texture(scene: Scene) -> Texture:
    """The scene's cube map padded (and mip-mapped) for lookups: pass it to :func:`render` to
    skip that work when rendering the same environment many times (fits, benchmarks)."""
    return prepare(scene.envmap, scene.filter, scene.edges)


def trace(scene: Scene) -> GeometryPass:
    """Deprecated alias of :func:`geometry_pass` (the name collided with JAX's "tracing"); removed in 0.3."""
    warnings.warn("diffenv.trace is deprecated; use diffenv.geometry_pass", DeprecationWarning, stacklevel=2)
    return geometry_pass(scene)


def _once(fn, operand, probe):
    """``fn(operand)`` computed once, as its own step, before the shading reads it.

    Inside one program XLA's CPU backend fuses the geometry pass's and the padding's elementwise
    work into the shading's loop over ``(H, W, 3)`` and so computes it again for every channel
    and texel tap (an optimization barrier does not stop it there): the README's
    ``render(scene, params)`` took 77-80 ms against 53 ms with a precomputed pass and texture
    (512x512, 512^2 cube map, float32, 2026-12-18). A conditional is a boundary XLA does not fuse
    across; both branches are ``fn``, so the predicate (whether ``probe``, one value of
    ``operand``, is finite) changes nothing. Each conditional takes only its own operand and
    probes it: under ``vmap`` over cameras the cube map's predicate stays unbatched (a batched one
    turns the conditional into a select and broadcasts its operands, one padded cube map per
    view: ``render_views`` took 4.5x as long).
    """
    return jax.lax.cond(jnp.isfinite(probe), fn, fn, operand)


def _geometry_once(scene: Scene) -> GeometryPass:
    """:func:`geometry_pass` through :func:`_once`, on the camera and the geometry only; probed on
    the geometry's first array value (the camera's position when it has none)."""
    leaves = [x for x in jax.tree.leaves(scene.geometry) if eqx.is_array(x) and x.size]
    probe = leaves[0].reshape(-1)[0] if leaves else scene.camera.eye[0]
    return _once(pass_of, (scene.camera, scene.geometry), probe)


def _texture_once(scene: Scene) -> Texture:
    """:func:`prepare_texture` through :func:`_once`, on the cube map only."""
    env = scene.envmap
    return _once(lambda e: prepare(e, scene.filter, scene.edges), env, env.faces.reshape(-1)[0])


def _shade(scene: Scene, params, given_pass, texture, planes: bool, channels: tuple[int, ...] = (0, 1, 2)):
    """The one implementation behind :func:`render` and :func:`render_planes`.

    Returns ``(H, W, 3)`` or, with ``planes``, three ``(H, W)`` planes (``None`` for a channel
    not in ``channels``). Where the fused CPU kernel covers the case (:func:`diffenv.kernel.case`)
    it computes the image; otherwise, where the component-wise fast path applies (one interface,
    nearest or bilinear, no Phong lights), every channel is computed without interleaving; else
    the general ``(..., 3)`` shading runs.
    """
    params = make_params(scene.model, params)
    if texture is not None and texture.filter != scene.filter:
        raise InputError(f"texture was prepared for filter {texture.filter!r}, the scene uses {scene.filter!r}", field="texture")
    # Without a given pass the kernel computes the primary hits itself where it can; without a
    # texture it reads the cube map unpadded (kernel.case).
    gp = given_pass
    kc = kernel.case(scene, params, gp, texture)
    if kc is None and gp is None:
        gp = _geometry_once(scene)
        kc = kernel.case(scene, params, gp, texture)
    if kc is not None:
        fused = kernel.image(kc)
        return tuple(fused[..., c] if c in channels else None for c in range(3)) if planes else fused
    tex = _texture_once(scene) if texture is None else texture
    if not has_fast_path(params, tex, scene.interfaces, tuple(scene.lights)):
        img = jnp.mean(
            shade(
                params,
                tex,
                gp.directions,
                gp.hits,
                tir=scene.tir,
                lights=tuple(scene.lights),
                interfaces=scene.interfaces,
                geometry=scene.geometry,
                max_bounces=scene.max_bounces,
                exit_mode=scene.exit,
                lod=scene.lod,
            ),
            axis=0,
        )
        return tuple(img[..., c] if c in channels else None for c in range(3)) if planes else img
    if planes:
        return tuple(
            jnp.mean(shade_channel(params, tex, gp.directions, gp.hits, c, tir=scene.tir), axis=0) if c in channels else None
            for c in range(3)
        )
    return shade_mean_image(params, tex, gp.directions, gp.hits, tir=scene.tir)


def render(scene: Scene, params=None, geometry_pass: GeometryPass | None = None, texture: Texture | None = None) -> Float[Array, "H W 3"]:
    """Render ``scene`` with material ``params`` into an ``(H, W, 3)`` float image.

    Args:
        scene: the :class:`Scene`.
        params: the model's parameter pytree (e.g. :class:`diffenv.Fresnel`) or a dict of the same
            names (``eta``, ``bias``, ``scale``, ``power``, ``w``, ...); ``None`` uses defaults.
        geometry_pass: a precomputed :func:`diffenv.geometry_pass` of the same scene, to skip the
            hit search.
        texture: a precomputed :func:`prepare_texture` of the same scene, to skip padding the
            cube map (derivatives then flow to ``texture.table`` instead of the cube map).

    The result is the mean over the camera's samples per pixel. Differentiable (forward and
    reverse mode) with respect to the parameters, the cube-map texels and the analytic geometry
    parameters; jit it with ``equinox.filter_jit``. Values are as stored in the cube map.
    :func:`render_planes` gives the same image as three ``(H, W)`` channel planes, which is
    faster under XLA (no interleaving of the channels).
    """
    return _shade(scene, params, geometry_pass, texture, planes=False)


def render_planes(
    scene: Scene,
    params=None,
    geometry_pass: GeometryPass | None = None,
    texture: Texture | None = None,
    *,
    channels: tuple[int, ...] = (0, 1, 2),
) -> tuple[Float[Array, "H W"] | None, Float[Array, "H W"] | None, Float[Array, "H W"] | None]:
    """:func:`render` as three channel planes ``(R, G, B)``, each ``(H, W)``; same arguments.

    Equal to ``render(...)[..., c]`` up to float rounding. For one interface with the nearest or
    bilinear filter (and no Phong lights) each plane is computed on vector components without
    ever interleaving channels, which XLA runs several times faster than the ``(H, W, 3)`` image;
    the fits use it for their residuals. ``channels`` (static) names the planes wanted; the others
    are ``None``, and on that component-wise path they are not computed (nor traced), which a
    derivative of one channel's plane uses.
    """
    channels = tuple(channels)
    if not channels or any(c not in (0, 1, 2) for c in channels):
        raise InputError(f"channels must name planes among 0, 1, 2, got {channels!r}", field="channels")
    return _shade(scene, params, geometry_pass, texture, planes=True, channels=channels)
