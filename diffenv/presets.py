"""Named speed/accuracy presets: ``fast``, ``balanced``, ``accurate``.

Each preset fixes the rendering knobs that trade time for error (filter, edges, samples per
pixel, largest cube-map face, floating-point type) and the fitting knobs (coarse-to-fine
schedule, solver). The values are points on the Pareto front measured by ``diffenv bench``
(``benchmarks/speed_accuracy.py``); the README's table shows where each lies.

Apply one to a scene with :func:`apply_preset`; ``fitting.fit(..., preset=...)`` and the CLI's
``--preset`` use the same table. Knobs that change the physics (model, ``interfaces``, geometry)
are never touched by a preset.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp

from .cubemap import CubeMap
from .errors import InputError
from .sampling import EDGES, FILTERS, mip_chain

__all__ = ["PRESETS", "Preset", "apply_preset", "cast_floats", "downsample_cubemap", "get_preset"]


class Preset(eqx.Module):
    """A named set of speed/accuracy choices.

    Attributes:
        name: the preset's name.
        filter: cube-map filter (``"nearest" | "bilinear" | "trilinear"``).
        edges: ``"clamp" | "seamless"``.
        spp: samples per pixel.
        cube_size: largest face size used; bigger cube maps are box-filtered down by powers of
            two (the mip chain) until they fit; ``None`` keeps the map as given.
        dtype: ``"float32"`` or ``"float64"`` (float64 needs ``jax_enable_x64``).
        schedule: fitting resolution schedule, downsampling factors from coarse to fine
            (``(1,)`` fits at full resolution only).
        solver: fitting solver name (see ``fitting.SOLVERS``).
    """

    name: str = eqx.field(static=True)
    filter: str = eqx.field(static=True, default="bilinear")
    edges: str = eqx.field(static=True, default="seamless")
    spp: int = eqx.field(static=True, default=1)
    cube_size: int | None = eqx.field(static=True, default=None)
    dtype: str = eqx.field(static=True, default="float32")
    schedule: tuple[int, ...] = eqx.field(static=True, default=(1,))
    solver: str = eqx.field(static=True, default="lm")

    def __check_init__(self):
        where = f"preset {self.name!r}"
        if self.filter not in FILTERS:
            raise InputError(f"filter must be one of {list(FILTERS)}, got {self.filter!r}", field=f"{where}.filter")
        if self.edges not in EDGES:
            raise InputError(f"edges must be one of {list(EDGES)}, got {self.edges!r}", field=f"{where}.edges")
        if not (isinstance(self.spp, int) and self.spp >= 1):
            raise InputError(f"spp must be a positive integer, got {self.spp!r}", field=f"{where}.spp")
        if self.cube_size is not None and not (isinstance(self.cube_size, int) and self.cube_size >= 1):
            raise InputError(f"cube_size must be a positive integer or None, got {self.cube_size!r}", field=f"{where}.cube_size")
        if self.dtype not in ("float32", "float64"):
            raise InputError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}", field=f"{where}.dtype")
        if not (self.schedule and all(isinstance(f, int) and f >= 1 for f in self.schedule) and self.schedule[-1] == 1):
            raise InputError(f"schedule must be positive integer factors ending in 1, got {self.schedule!r}", field=f"{where}.schedule")


# Chosen from the measured front (README "Speed and accuracy"; `diffenv bench` on 2 cores, dispersion
# sphere at 256^2): `fast` is the base point (1 spp, clamp edges, faces capped at 256^2, float32);
# `balanced` keeps the full-resolution cube map with seamless edges (1.1-1.4x the time for a
# third less image error: the cheapest step along the front); `accurate` adds 4 spp and float64
# (7-8x; 4 spp is also what cut the fit's parameter error most, 4x, when the target is a
# pixel-area average as a photograph is). The fit sweep found coarse-to-fine schedules off the
# front (same error, 1.2-1.35x the time): every preset fits at full resolution, with lm.
PRESETS: dict[str, Preset] = {
    "fast": Preset("fast", filter="bilinear", edges="clamp", spp=1, cube_size=256, dtype="float32", schedule=(1,), solver="lm"),
    "balanced": Preset("balanced", filter="bilinear", edges="seamless", spp=1, cube_size=None, dtype="float32", schedule=(1,), solver="lm"),
    "accurate": Preset("accurate", filter="bilinear", edges="seamless", spp=4, cube_size=None, dtype="float64", schedule=(1,), solver="lm"),
}


def get_preset(preset: str | Preset) -> Preset:
    """The :class:`Preset` for a name (``fast``, ``balanced``, ``accurate``) or a Preset itself."""
    if isinstance(preset, Preset):
        return preset
    if preset not in PRESETS:
        raise InputError(f"unknown preset {preset!r}; expected one of {list(PRESETS)}", field="preset")
    return PRESETS[preset]


def cast_floats(tree, dtype):
    """Every floating array leaf of ``tree`` as ``dtype`` (integer leaves, e.g. mesh faces, unchanged)."""
    dtype = jnp.dtype(dtype)

    def leaf(x):
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(dtype)
        return x

    return jax.tree.map(leaf, tree)


def downsample_cubemap(cubemap: CubeMap, max_size: int) -> CubeMap:
    """Box-filter a cube map by powers of two (its mip chain) until faces are ``<= max_size``.

    Odd face sizes cannot be halved exactly; the chain stops there (the map may stay larger).
    """
    levels = mip_chain(cubemap.faces)
    for lv in levels:
        if lv.shape[1] <= max_size:
            return CubeMap(lv)
    return CubeMap(levels[-1])


def apply_preset(scene, preset: str | Preset):
    """``scene`` with a preset's filter, edges, samples per pixel, cube-map size and dtype.

    The camera keeps its seed; everything else in the scene (model, interfaces, geometry,
    lights) is unchanged. Raises :class:`InputError` for an unknown name, or for a float64 preset
    while ``jax_enable_x64`` is off (enable it first; the CLI's ``--preset accurate`` does).
    """
    p = get_preset(preset)
    if p.dtype == "float64" and not jax.config.jax_enable_x64:
        raise InputError(f"preset {p.name!r} renders in float64: enable jax_enable_x64 first (CLI: --x64)", field="preset")
    env = scene.envmap if p.cube_size is None else downsample_cubemap(scene.envmap, p.cube_size)
    out = dataclasses.replace(scene, filter=p.filter, edges=p.edges, camera=scene.camera.with_spp(p.spp), envmap=env)
    return cast_floats(out, p.dtype)
