"""The render sweep: speed against accuracy of :func:`diffenv.render`, one knob at a time.

The sweep varies one knob at a time from a base configuration (a dispersion sphere in the
procedural ``"studio"`` cube map) and adds the three presets (:data:`diffenv.PRESETS`). For each
configuration it measures (through :func:`diffenv_cli.harness.timing.time_call`)

* ``compile_s``: the first call of a fresh ``eqx.filter_jit`` function (trace, compile, one run;
  not the geometry pass and the padded cube map, which cached configurations compute beforehand);
* the steady state over ``repeats`` further calls: median, min, max and quartiles (seconds), and
  the ratio of the median to the base configuration's;
* ``peak_mib``: XLA's compiled memory analysis, temporary plus output buffers (MiB; ``None`` where
  the backend does not report it);
* ``rmse`` and ``max_err`` of the image against a high-accuracy reference of the same physics:
  float64, many samples per pixel, the analytic sphere, a higher-resolution procedural cube map,
  bilinear seamless lookups. The reference is the pixel-*area* average (not the pixel centre), so
  1-spp configurations carry their aliasing error.

It renders only: nothing here imports :mod:`fitting`. Everything returns values; nothing prints.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import diffenv
from diffenv import InputError
from diffenv.presets import cast_floats, downsample_cubemap

from .sweep import TRUTH, box_downsample, camera, one_at_a_time, scaled_sizes
from .tables import mark_front
from .timing import block, peak_mib, time_call

__all__ = ["REF_SEED", "RenderConfig", "RenderSetup", "render_configs", "render_sweep"]

# Seed of the reference's jitter: different from the configurations' seed 0, so a many-spp
# configuration is not compared against its own sample positions.
REF_SEED = 1000
# Rays per reference pass (spp x H x W); larger references are averaged over several passes.
_REF_RAYS = 1 << 20


# -- configurations -----------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """One point of the render sweep.

    Attributes:
        name: row label (``"base"``, ``"spp 4"``, ``"preset fast"``, ...).
        knob: which knob differs from the base (``"base"``, ``"resolution"``, ``"spp"``, ``"cube"``,
            ``"filter"``, ``"edges"``, ``"dtype"``, ``"geometry"``, ``"interfaces"``,
            ``"geometry pass"``, ``"preset"``, ``"reference-like"``).
        size: image width = height. spp: samples per pixel.
        cube: cube-map face size (box-filtered down from the setup's source map), or ``None`` for
            the source map itself.
        filter: ``"nearest" | "bilinear" | "trilinear"``. edges: ``"clamp" | "seamless"``.
        dtype: ``"float32" | "float64"``.
        geometry: ``"sphere"`` or an icosphere's subdivision count (``diffenv.Mesh``).
        interfaces: 1 or 2. cached: render with a precomputed geometry pass.
        preset: a preset name applied last (it sets filter, edges, spp, cube and dtype).
    """

    name: str
    knob: str
    size: int
    spp: int = 1
    cube: int | None = None
    filter: str = "bilinear"
    edges: str = "seamless"
    dtype: str = "float32"
    geometry: str | int = "sphere"
    interfaces: int = 1
    cached: bool = True
    preset: str | None = None


@dataclasses.dataclass(frozen=True)
class RenderSetup:
    """Sizes of the render sweep. :meth:`default` gives the full or the quick one.

    Attributes:
        size, cube: the base configuration's image size and cube-map face.
        source_cube: face size of the map the presets (and ``cube=None``) see "as given".
        ref_cube, ref_spp: the reference's procedural map face and samples per pixel (at the
            largest resolution; smaller ones are box-downsampled from it when sizes divide).
            Every other map, the source included, is this one box-filtered down
            (:func:`diffenv.presets.downsample_cubemap`), so map size changes the resolution
            of one environment and nothing else.
        repeats: steady-state calls per configuration.
        resolutions, spps, cubes, filters, edges, dtypes, subdivisions, interfaces, cached:
            the values each knob takes (the base value is skipped: the base row stands for it).
        presets: preset names to add. env, model: the scene.
    """

    size: int = 256
    cube: int = 256
    source_cube: int = 512
    ref_cube: int = 1024
    ref_spp: int = 16
    repeats: int = 7
    resolutions: tuple = (64, 128, 256, 512)
    spps: tuple = (1, 4, 16)
    cubes: tuple = (64, 128, 256, 512)
    filters: tuple = ("nearest", "bilinear", "trilinear")
    edges: tuple = ("clamp", "seamless")
    dtypes: tuple = ("float32", "float64")
    subdivisions: tuple = (1, 2, 3, 4)
    interfaces: tuple = (1, 2)
    cached: tuple = (True, False)
    presets: tuple = tuple(diffenv.PRESETS)
    env: str = "studio"
    model: str = "dispersion"

    @classmethod
    def default(cls, quick: bool = False, size: int | None = None, repeats: int | None = None) -> "RenderSetup":
        """The full sweep (base 256x256, cube 256^2) or the quick one (32x32, 32^2, 2 repeats).

        ``size`` moves the base image size; the resolution knob then spans ``size/4 .. 2*size``.
        The quick sweep keeps a subset of the knobs (resolution ``size/2``, spp 4, cube 16,
        nearest, clamp, float64, an 80-triangle icosphere, the presets, reference-like) so that
        it finishes in about half a minute on two cores.
        """
        if quick:
            s = size or 32
            return cls(
                size=s,
                cube=32,
                source_cube=64,
                ref_cube=256,
                ref_spp=16,
                repeats=repeats or 2,
                resolutions=scaled_sizes(s, (0.5, 1)),
                spps=(1, 4),
                cubes=(16, 32),
                filters=("nearest", "bilinear"),
                subdivisions=(1,),
                interfaces=(1,),
                cached=(True,),
            )
        s = size or 256
        return cls(size=s, repeats=repeats or 7, resolutions=scaled_sizes(s, (0.25, 0.5, 1, 2)))

    def describe(self) -> str:
        return (
            f"{self.model} sphere in the procedural {self.env!r} map; base {self.size}x{self.size}, 1 spp, cube "
            f"{self.cube}^2 (presets: {self.source_cube}^2; all box-filtered from the reference map), bilinear, seamless, "
            f"float32, geometry pass cached; "
            f"{self.repeats} steady repeats. Reference: float64, {self.ref_spp} spp at {max(self.resolutions + (self.size,))}^2 "
            f"(box-downsampled to smaller sizes), analytic sphere, {self.ref_cube}^2 procedural map, bilinear seamless, same "
            f"interfaces. Peak = XLA temp + output buffers."
        )


def render_configs(setup: RenderSetup) -> list[RenderConfig]:
    """The base configuration first, then one knob at a time, the presets, and a reference-like point."""
    base = RenderConfig("base", "base", setup.size, cube=setup.cube)
    out = [base] + one_at_a_time(
        base,
        [
            ("resolution", "size", setup.resolutions, "{0}x{0}"),
            ("spp", "spp", setup.spps, "spp {}"),
            ("cube", "cube", setup.cubes, "cube {}"),
            ("filter", "filter", setup.filters, "filter {}"),
            ("edges", "edges", setup.edges, "edges {}"),
            ("dtype", "dtype", setup.dtypes, "{}"),
        ],
    )

    def add(knob, name, **over):
        out.append(dataclasses.replace(base, name=name, knob=knob, **over))

    for k in setup.subdivisions:
        add("geometry", f"icosphere {20 * 4**k} tri", geometry=k)
    for v in setup.interfaces:
        if v != base.interfaces:
            add("interfaces", f"interfaces {v}", interfaces=v)
    for v in setup.cached:
        if v != base.cached:
            add("geometry pass", "cached" if v else "traced per call", cached=v)
    for p in setup.presets:
        add("preset", f"preset {p}", cube=None, preset=p)
    add("reference-like", "reference-like", spp=16, cube=None, dtype="float64")
    return out


# -- render sweep ------------------------------------------------------------------------------
class _RenderWorld:
    """The maps, meshes and references of one sweep (built once, shared by the configurations)."""

    def __init__(self, setup: RenderSetup):
        self.setup = setup
        for name in ("source_cube", "cube"):
            if getattr(setup, name) > setup.ref_cube:
                raise InputError(f"{getattr(setup, name)} exceeds the reference map ({setup.ref_cube})", field=name)
        self.ref_map = diffenv.procedural_envmap(setup.ref_cube, setup.env, dtype=jnp.float64)
        self.source = downsample_cubemap(self.ref_map, setup.source_cube)
        self._cubes: dict = {}
        self._meshes: dict = {}
        self._refs: dict = {}
        self.params = diffenv.make_params(setup.model, TRUTH)

    def cubemap(self, size):
        if size is None:
            return self.source
        if size not in self._cubes:
            if size > self.setup.ref_cube:
                raise InputError(f"cube size {size} exceeds the reference map ({self.setup.ref_cube})", field="cube")
            self._cubes[size] = downsample_cubemap(self.ref_map, size)
        return self._cubes[size]

    def geometry(self, g):
        if g == "sphere":
            return diffenv.Sphere()
        if g not in self._meshes:
            import trimesh

            self._meshes[g] = diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=int(g), radius=1.0))
        return self._meshes[g]

    def scene(self, cfg: RenderConfig):
        s = diffenv.Scene(
            camera(cfg.size, cfg.spp),
            self.geometry(cfg.geometry),
            self.cubemap(cfg.cube),
            self.setup.model,
            filter=cfg.filter,
            edges=cfg.edges,
            interfaces=cfg.interfaces,
        )
        if cfg.preset is not None:
            s = diffenv.apply_preset(s, cfg.preset)  # sets filter, edges, spp, cube, dtype
            return s, cast_floats(self.params, s.envmap.faces.dtype)
        return cast_floats(s, cfg.dtype), cast_floats(self.params, cfg.dtype)

    def references(self, needed: set[tuple[int, int]]):
        """Render the references for each ``(interfaces, size)`` in ``needed`` (float64 numpy)."""
        env = self.ref_map
        render = eqx.filter_jit(diffenv.render)
        for itf in sorted({i for i, _ in needed}):
            sizes = sorted({s for i, s in needed if i == itf and (i, s) not in self._refs}, reverse=True)
            while sizes:
                top = sizes.pop(0)
                img = self._render_ref(render, env, itf, top)
                self._refs[(itf, top)] = img
                for s in list(sizes):
                    if top % s == 0:
                        self._refs[(itf, s)] = box_downsample(img, s)
                        sizes.remove(s)

    def _render_ref(self, render, env, interfaces, size):
        spp = self.setup.ref_spp
        # Split big references into passes of fewer samples (different seeds) to bound memory;
        # the mean of equal-size passes is the mean over all their samples.
        passes = 1
        while spp % (passes * 2) == 0 and spp // passes * size * size > _REF_RAYS:
            passes *= 2
        acc = np.zeros((size, size, 3))
        for k in range(passes):
            cam = camera(size, spp // passes, seed=REF_SEED + k)
            s = diffenv.Scene(cam, diffenv.Sphere(), env, self.setup.model, filter="bilinear", edges="seamless", interfaces=interfaces)
            acc += np.asarray(block(render(s, self.params)), dtype=np.float64)
        return acc / passes

    def reference(self, interfaces, size):
        return self._refs[(interfaces, size)]


def _time_render(scene, params, cached: bool, repeats: int):
    """``(Timing, peak MiB)`` of one configuration's render; the Timing's ``result`` is the image."""
    # A fresh function object per configuration: its XLA compilation is never reused. (JAX may
    # reuse jaxprs of inner helpers traced for an earlier configuration, so the first one pays a
    # little more tracing.)
    if cached:
        # Cached: the geometry pass and the prepared (padded) cube map are computed once, as the
        # fits do; the timed call is the shading only.
        gp = block(eqx.filter_jit(diffenv.geometry_pass)(scene))
        tex = block(eqx.filter_jit(diffenv.prepare_texture)(scene))

        def fn(s, p, g, t):
            return diffenv.render(s, p, g, t)

        args = (scene, params, gp, tex)
    else:

        def fn(s, p):
            return diffenv.render(s, p)

        args = (scene, params)
    f = eqx.filter_jit(fn)
    t = time_call(f, *args, repeats=repeats)
    return t, peak_mib(f, *args)


def render_sweep(setup: RenderSetup | None = None, configs: list[RenderConfig] | None = None, progress=None) -> list[dict]:
    """Measure every configuration; returns one row (a plain dict, JSON-ready) per configuration.

    Args:
        setup: sizes (default: :meth:`RenderSetup.default`, the full sweep).
        configs: the configurations (default :func:`render_configs`); the first is the base that
            ``ratio`` divides by.
        progress: ``callable(i, n, name)`` before each configuration.

    Row keys: ``name knob size spp cube filter edges dtype geometry triangles interfaces cached
    preset compile_s median_s min_s max_s q1_s q3_s times_s ratio peak_mib rmse max_err front``
    (the settings as read back from the scene actually rendered; ``front``: on the Pareto front
    of ``median_s`` against ``rmse``).

    Enables ``jax_enable_x64`` (the reference and the float64 points need it); float32 points
    cast every floating array of the scene and the parameters explicitly.
    """
    jax.config.update("jax_enable_x64", True)
    setup = setup or RenderSetup.default()
    configs = render_configs(setup) if configs is None else list(configs)
    if not configs:
        raise InputError("no configurations to measure", field="configs")
    world = _RenderWorld(setup)
    world.references({(c.interfaces, c.size) for c in configs})
    rows = []
    for i, cfg in enumerate(configs):
        if progress is not None:
            progress(i, len(configs), cfg.name)
        scene, params = world.scene(cfg)
        timing, peak = _time_render(scene, params, cfg.cached, setup.repeats)
        img = timing.result
        err = np.asarray(img, dtype=np.float64) - world.reference(cfg.interfaces, cfg.size)
        geom = scene.geometry
        rows.append(
            {
                "name": cfg.name,
                "knob": cfg.knob,
                "size": scene.camera.width,
                "spp": scene.camera.spp,
                "cube": int(scene.envmap.faces.shape[1]),
                "filter": scene.filter,
                "edges": scene.edges,
                "dtype": str(img.dtype),
                "geometry": "sphere" if isinstance(geom, diffenv.Sphere) else "mesh",
                "triangles": int(geom.faces.shape[0]) if isinstance(geom, diffenv.Mesh) else None,
                "interfaces": scene.interfaces,
                "cached": cfg.cached,
                "preset": cfg.preset,
                "compile_s": timing.first_s,
                **timing.stats(),
                "peak_mib": peak,
                "rmse": float(np.sqrt(np.mean(err * err))),
                "max_err": float(np.max(np.abs(err))),
            }
        )
    base = rows[0]["median_s"]
    for r in rows:
        r["ratio"] = r["median_s"] / base
    mark_front(rows, "median_s", "rmse")
    return rows
