"""Speed against accuracy: render and fitting sweeps, their Pareto front, a table and a plot.

The render sweep varies one knob at a time from a base configuration (a dispersion sphere in the
procedural ``"studio"`` cube map) and adds the three presets (:data:`diffenv.PRESETS`). For each
configuration it measures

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

The fitting sweep fits the dispersion parameters to a synthetic target (rendered in float64 at
known truth with many samples per pixel, so no configuration fits a zero-residual problem) for
each solver, resolution, coarse-to-fine schedule and dtype; it reports the first fit (which
includes whatever compilation that configuration still needed) apart from the steady-state
median, and the largest relative error of any parameter against the truth.

Everything here returns values or strings; nothing prints. ``diffenv bench`` and
``benchmarks/speed_accuracy.py`` are thin layers over :func:`render_sweep`, :func:`fit_sweep`,
:func:`format_table` and :func:`plot`.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import statistics
import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import diffenv
from diffenv import InputError
from diffenv.presets import cast_floats, downsample_cubemap

__all__ = [
    "FitConfig",
    "FitSetup",
    "RenderConfig",
    "RenderSetup",
    "fit_configs",
    "fit_sweep",
    "format_table",
    "machine_note",
    "pareto_front",
    "plot",
    "render_configs",
    "render_sweep",
]

TRUTH = {"eta": [0.6613, 0.6718, 0.6839], "bias": 0.1, "scale": 0.9, "power": 2.0}
EYE = (0.0, 0.5, 4.0)
FOV = 40.0
# Seeds of the reference and target jitter: different from the configurations' seed 0, so a
# many-spp configuration is not compared against its own sample positions.
REF_SEED = 1000
TARGET_SEED = 7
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
                resolutions=_sizes(s, (0.5, 1)),
                spps=(1, 4),
                cubes=(16, 32),
                filters=("nearest", "bilinear"),
                subdivisions=(1,),
                interfaces=(1,),
                cached=(True,),
            )
        s = size or 256
        return cls(size=s, repeats=repeats or 7, resolutions=_sizes(s, (0.25, 0.5, 1, 2)))

    def describe(self) -> str:
        return (
            f"{self.model} sphere in the procedural {self.env!r} map; base {self.size}x{self.size}, 1 spp, cube "
            f"{self.cube}^2 (presets: {self.source_cube}^2; all box-filtered from the reference map), bilinear, seamless, "
            f"float32, geometry pass cached; "
            f"{self.repeats} steady repeats. Reference: float64, {self.ref_spp} spp at {max(self.resolutions + (self.size,))}^2 "
            f"(box-downsampled to smaller sizes), analytic sphere, {self.ref_cube}^2 procedural map, bilinear seamless, same "
            f"interfaces. Peak = XLA temp + output buffers."
        )


def _sizes(s: int, factors) -> tuple:
    return tuple(sorted({max(8, int(round(s * f))) for f in factors}))


def render_configs(setup: RenderSetup) -> list[RenderConfig]:
    """The base configuration first, then one knob at a time, the presets, and a reference-like point."""
    base = RenderConfig("base", "base", setup.size, cube=setup.cube)
    out = [base] + _one_at_a_time(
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


# -- helpers -----------------------------------------------------------------------------------
def _box(img: np.ndarray, size: int) -> np.ndarray:
    """Box-downsample a square ``(N, N, C)`` image to ``(size, size, C)`` (``size`` divides ``N``)."""
    f = img.shape[0] // size
    return img.reshape(size, f, size, f, img.shape[-1]).mean(axis=(1, 3))


def _camera(size: int, spp: int = 1, seed: int = 0) -> diffenv.Camera:
    return diffenv.Camera.look_at(EYE, (0, 0, 0), (0, 1, 0), FOV, size, size, spp=spp, seed=seed)


def _stats(times: list[float]) -> dict:
    q = statistics.quantiles(times, n=4, method="inclusive") if len(times) > 1 else [times[0]] * 3
    med = statistics.median(times)
    return {"median_s": med, "min_s": min(times), "max_s": max(times), "q1_s": q[0], "q3_s": q[2], "times_s": list(times)}


def _peak_mib(fn, *args) -> float | None:
    """Temporary + output buffer bytes of ``fn``'s compiled executable, in MiB (None if unknown).

    Called after the first call, so ``lower().compile()`` hits the compilation cache.
    """
    try:
        c = fn.lower(*args).compile()
        ma = getattr(c, "compiled", c).memory_analysis()
        return (ma.temp_size_in_bytes + ma.output_size_in_bytes) / 2**20
    except Exception:  # a backend without memory analysis, or an API change: report unknown
        return None


def _block(x):
    return jax.block_until_ready(x)


def machine_note() -> str:
    """One line: JAX version and backend, CPU count and load (timings depend on all of them)."""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs, load average {load:.2f}"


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
            _camera(cfg.size, cfg.spp),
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
                        self._refs[(itf, s)] = _box(img, s)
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
            cam = _camera(size, spp // passes, seed=REF_SEED + k)
            s = diffenv.Scene(cam, diffenv.Sphere(), env, self.setup.model, filter="bilinear", edges="seamless", interfaces=interfaces)
            acc += np.asarray(_block(render(s, self.params)), dtype=np.float64)
        return acc / passes

    def reference(self, interfaces, size):
        return self._refs[(interfaces, size)]


def _time_render(scene, params, cached: bool, repeats: int):
    # A fresh function object per configuration: its XLA compilation is never reused. (JAX may
    # reuse jaxprs of inner helpers traced for an earlier configuration, so the first one pays a
    # little more tracing.)
    if cached:
        # Cached: the geometry pass and the prepared (padded) cube map are computed once, as the
        # fits do; the timed call is the shading only.
        gp = _block(eqx.filter_jit(diffenv.trace)(scene))
        tex = _block(eqx.filter_jit(diffenv.prepare_texture)(scene))

        def fn(s, p, g, t):
            return diffenv.render(s, p, g, t)

        args = (scene, params, gp, tex)
    else:

        def fn(s, p):
            return diffenv.render(s, p)

        args = (scene, params)
    f = eqx.filter_jit(fn)
    t = time.perf_counter()
    img = _block(f(*args))
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        _block(f(*args))
        times.append(time.perf_counter() - t)
    return img, compile_s, times, _peak_mib(f, *args)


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
        img, compile_s, times, peak = _time_render(scene, params, cfg.cached, setup.repeats)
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
                "compile_s": compile_s,
                **_stats(times),
                "peak_mib": peak,
                "rmse": float(np.sqrt(np.mean(err * err))),
                "max_err": float(np.max(np.abs(err))),
            }
        )
    base = rows[0]["median_s"]
    for r in rows:
        r["ratio"] = r["median_s"] / base
    _mark_front(rows, "median_s", "rmse")
    return rows


# -- fitting sweep -----------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class FitConfig:
    """One point of the fitting sweep.

    Attributes:
        name, knob: row label and the knob that differs from the base (``"base"``, ``"solver"``,
            ``"resolution"``, ``"spp"``, ``"schedule"``, ``"dtype"``).
        size: full-resolution view width = height. solver: ``"lm" | "gn" | "dogleg"``.
        spp: samples per pixel of the fitted renders (the target is an area average; more
            samples match its silhouette pixels better).
        dtype: ``"float32"`` (the whole fit with x64 off, like ``diffenv fit --f32``) or ``"float64"``.
        schedule: downsampling factors, coarse to fine, ending in 1; the first level runs the
            setup's strategy, later levels ``strategy="local"`` from the previous level's result
            (each level's target is the full-resolution target box-filtered down).
    """

    name: str
    knob: str
    size: int
    solver: str = "lm"
    spp: int = 1
    dtype: str = "float64"
    schedule: tuple = (1,)


@dataclasses.dataclass(frozen=True)
class FitSetup:
    """Sizes of the fitting sweep (:meth:`default`: full or quick).

    Attributes:
        size: base view size; cube: procedural map face; target_spp: samples per pixel of the
            target (its pixel-area average: the fits at 1 spp do not match it exactly).
        repeats: steady-state fits per configuration (after the first).
        solvers, resolutions, spps, schedules, dtypes: the knob values.
        strategy: of the first (coarsest) level: ``"scan"`` (fitting's default global strategy)
            or ``"local"`` (compiles in about half the time; the quick sweep's choice).
        init: the start of every fit (inside fitting.PLAUSIBLE).
    """

    size: int = 64
    cube: int = 64
    target_spp: int = 16
    repeats: int = 2
    solvers: tuple = ("lm", "gn", "dogleg")
    resolutions: tuple = (32, 64, 128)
    spps: tuple = (1, 4)
    schedules: tuple = ((1,), (2, 1), (4, 1))
    dtypes: tuple = ("float64", "float32")
    strategy: str = "scan"
    init: tuple = (("eta", (0.75, 0.75, 0.75)), ("bias", 0.2), ("scale", 1.2), ("power", 3.0))

    @classmethod
    def default(cls, quick: bool = False, size: int | None = None, repeats: int | None = None) -> "FitSetup":
        """Full: base 64x64 view, resolutions 32/64/128, global scan. Quick: one 24x24 view,
        solvers lm/gn, schedule (2, 1), float32, local solves from a start near the truth (the
        fit's compilation dominates: about 10-30 s per configuration on two cores)."""
        if quick:
            s = size or 24
            return cls(
                size=s,
                cube=32,
                target_spp=4,
                repeats=repeats or 1,
                solvers=("lm", "gn"),
                resolutions=(s,),
                spps=(1,),
                schedules=((1,), (2, 1)),
                strategy="local",
                init=(("eta", (0.7, 0.68, 0.69)), ("bias", 0.15), ("scale", 1.0), ("power", 2.5)),
            )
        s = size or 64
        return cls(size=s, repeats=repeats or 2, resolutions=_sizes(s, (0.5, 1, 2)))

    def describe(self) -> str:
        return (
            f"dispersion sphere, one view, procedural studio map {self.cube}^2, bilinear seamless; target float64 at "
            f"{self.target_spp} spp (truth eta {TRUTH['eta']}, bias {TRUTH['bias']}, scale {TRUTH['scale']}, power "
            f"{TRUTH['power']}); start {dict(self.init)}, {self.strategy} strategy; base {self.size}x{self.size}, lm, 1 spp, "
            f"float64, full resolution only. First fit includes the compilation it still needed; steady = median of "
            f"{self.repeats}; error = max relative parameter error against the truth."
        )


def fit_configs(setup: FitSetup) -> list[FitConfig]:
    """The base fit first, then one knob at a time."""
    base = FitConfig("base", "base", setup.size)
    schedules = [tuple(v) for v in setup.schedules]
    return [base] + _one_at_a_time(
        base,
        [
            ("solver", "solver", setup.solvers, "solver {}"),
            ("resolution", "size", setup.resolutions, "{0}x{0}"),
            ("spp", "spp", setup.spps, "spp {}"),
            ("schedule", "schedule", schedules, None),
            ("dtype", "dtype", setup.dtypes, "{}"),
        ],
    )


def _one_at_a_time(base, knobs) -> list:
    """Copies of ``base`` with one field changed: ``(knob, field, values, name format)`` per knob,
    skipping the base's own value (a ``None`` format joins tuple values with commas)."""
    out = []
    for knob, field, values, fmt in knobs:
        for v in values:
            if v != getattr(base, field):
                name = f"{knob} " + ",".join(map(str, v)) if fmt is None else fmt.format(v)
                out.append(dataclasses.replace(base, name=name, knob=knob, **{field: v}))
    return out


def _max_rel_error(params: dict, truth: dict) -> float:
    return max(float(np.max(np.abs(np.asarray(params[k], np.float64) - np.asarray(v)) / np.abs(np.asarray(v)))) for k, v in truth.items())


def _plain(d: dict) -> dict:
    return {k: np.asarray(v, np.float64).tolist() for k, v in d.items()}


def _fit_once(levels, setup, cfg):
    import fitting

    t = time.perf_counter()
    init = {k: list(v) if isinstance(v, tuple) else v for k, v in setup.init}
    res = fitting.fit(levels[0][0], levels[0][1], init=init, solver=cfg.solver, strategy=setup.strategy)
    for scene, target in levels[1:]:
        res = fitting.fit(scene, target, init=_plain(res.params_dict), solver=cfg.solver, strategy="local")
    return res, time.perf_counter() - t


def fit_sweep(setup: FitSetup | None = None, configs: list[FitConfig] | None = None, progress=None) -> list[dict]:
    """Fit every configuration; one row (a plain dict) each.

    Row keys: ``name knob size solver spp dtype schedule first_s median_s min_s max_s q1_s q3_s times_s
    ratio error rmse steps result params front`` (``error``: max relative error over the
    parameters against the truth; ``front``: on the Pareto front of ``median_s`` against ``error``).

    float32 configurations switch ``jax_enable_x64`` off for the duration of their fits (a
    process-wide setting: the fit runs in a worker thread, which a thread-local context would not
    reach) and back on afterwards.
    """
    jax.config.update("jax_enable_x64", True)
    setup = setup or FitSetup.default()
    configs = fit_configs(setup) if configs is None else list(configs)
    if not configs:
        raise InputError("no configurations to fit", field="configs")
    env = diffenv.procedural_envmap(setup.cube, "studio", dtype=jnp.float64)
    params = diffenv.make_params("dispersion", TRUTH)
    render = eqx.filter_jit(diffenv.render)
    targets: dict = {}
    rows = []
    for i, cfg in enumerate(configs):
        if progress is not None:
            progress(i, len(configs), cfg.name)
        if not (cfg.schedule and cfg.schedule[-1] == 1) or any(cfg.size % f for f in cfg.schedule):
            raise InputError(f"schedule {cfg.schedule} must end in 1 and divide the size {cfg.size}", field=f"{cfg.name}.schedule")
        if cfg.size not in targets:
            s = diffenv.Scene(_camera(cfg.size, setup.target_spp, TARGET_SEED), diffenv.Sphere(), env, "dispersion", edges="seamless")
            targets[cfg.size] = np.asarray(_block(render(s, params)), np.float64)
        target = targets[cfg.size]
        levels = []
        for f in cfg.schedule:
            n = cfg.size // f
            s = diffenv.Scene(_camera(n, cfg.spp), diffenv.Sphere(), env, "dispersion", edges="seamless")
            levels.append((cast_floats(s, cfg.dtype), _box(target, n)))
        old = jax.config.jax_enable_x64
        jax.config.update("jax_enable_x64", cfg.dtype == "float64")
        try:
            with warnings.catch_warnings():
                # x64 off: jax warns each time an int64/float64 request is truncated; that is the point.
                warnings.filterwarnings("ignore", message="Explicitly requested dtype", category=UserWarning)
                res, first = _fit_once(levels, setup, cfg)
                times = [_fit_once(levels, setup, cfg)[1] for _ in range(setup.repeats)]
        finally:
            jax.config.update("jax_enable_x64", old)
        pd = res.params_dict
        rows.append(
            {
                "name": cfg.name,
                "knob": cfg.knob,
                "size": cfg.size,
                "solver": cfg.solver,
                "spp": cfg.spp,
                "dtype": cfg.dtype,
                "schedule": list(cfg.schedule),
                "first_s": first,
                **_stats(times),
                "error": _max_rel_error(pd, TRUTH),
                "rmse": float(res.rmse),
                "steps": int(res.steps),
                "result": res.result,
                "params": _plain(pd),
            }
        )
    base = rows[0]["median_s"]
    for r in rows:
        r["ratio"] = r["median_s"] / base
    _mark_front(rows, "median_s", "error")
    return rows


# -- Pareto front, table, plot -----------------------------------------------------------------
def pareto_front(times, errors) -> list[int]:
    """Indices of the non-dominated points, minimising both ``times`` and ``errors``, by time.

    A point is dominated when another is no worse in both and better in one. Of points equal in
    both, only the first (lowest index) is kept; points with a non-finite (or ``None``) time or
    error are never on the front. The result is sorted by time, then error, then index.
    """
    t = [float("nan") if x is None else float(x) for x in times]
    e = [float("nan") if x is None else float(x) for x in errors]
    if len(t) != len(e):
        raise InputError(f"got {len(t)} times for {len(e)} errors", field="errors")
    ok = [i for i in range(len(t)) if math.isfinite(t[i]) and math.isfinite(e[i])]
    ok.sort(key=lambda i: (t[i], e[i], i))
    front, best = [], math.inf
    for i in ok:  # by time: a point is on the front when its error beats every faster point's
        if e[i] < best:
            front.append(i)
            best = e[i]
    return front


def _mark_front(rows, tkey, ekey):
    on = set(pareto_front([r[tkey] for r in rows], [r[ekey] for r in rows]))
    for i, r in enumerate(rows):
        r["front"] = i in on


def _g(x, fmt):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def format_table(rows: list[dict]) -> str:
    """A markdown table of render rows (:func:`render_sweep`) or fit rows (:func:`fit_sweep`).

    Render columns: config, knob, compile s, median ms, spread ms (min..max), ratio to base,
    peak MiB, RMSE, max err, front (``*`` on the Pareto front). Fit columns: config, knob, first s
    (with compile), steady s, spread s, ratio to base, param err, rmse, steps, front.
    """
    if not rows:
        return "(no rows)"
    if "rmse" in rows[0] and "compile_s" in rows[0]:
        head = ["config", "knob", "compile s", "median ms", "spread ms", "ratio to base", "peak MiB", "RMSE", "max err", "front"]
        body = [
            [
                r["name"],
                r["knob"],
                _g(r["compile_s"], ".2f"),
                _g(1e3 * r["median_s"], ".2f"),
                f"{1e3 * r['min_s']:.2f}..{1e3 * r['max_s']:.2f}",
                _g(r["ratio"], ".2f"),
                _g(r["peak_mib"], ".1f"),
                _g(r["rmse"], ".2e"),
                _g(r["max_err"], ".2e"),
                "*" if r.get("front") else "",
            ]
            for r in rows
        ]
    else:
        head = ["config", "knob", "first s (compile)", "steady s", "spread s", "ratio to base", "param err", "rmse", "steps", "front"]
        body = [
            [
                r["name"],
                r["knob"],
                _g(r["first_s"], ".2f"),
                _g(r["median_s"], ".3f"),
                f"{r['min_s']:.3f}..{r['max_s']:.3f}",
                _g(r["ratio"], ".2f"),
                _g(r["error"], ".2e"),
                _g(r["rmse"], ".2e"),
                str(r["steps"]),
                "*" if r.get("front") else "",
            ]
            for r in rows
        ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(str(c) for c in b) + " |" for b in body]
    return "\n".join(lines)


def _panel(ax, rows, ekey, title, ylabel):
    times = [1e3 * r["median_s"] for r in rows]
    # log axes: an exact 0 error is drawn at 1e-16 (below any float64 round-off a render can reach)
    errs = [float("nan") if r[ekey] is None else max(r[ekey], 1e-16) for r in rows]
    knobs = list(dict.fromkeys(r["knob"] for r in rows))
    cmap = __import__("matplotlib").colormaps["tab10"]
    special = {"base": dict(s=60, color="k", marker="X"), "preset": dict(s=130, color="gold", marker="*", edgecolors="k", linewidths=0.6)}
    others = [k for k in knobs if k not in special]
    for knob in knobs:
        idx = [i for i, r in enumerate(rows) if r["knob"] == knob]
        k = others.index(knob) if knob in others else 0
        style = special.get(knob, dict(s=28, color=cmap(k % 10), marker="os^Dv"[k // 10 % 5]))
        ax.scatter([times[i] for i in idx], [errs[i] for i in idx], label=knob, zorder=3, **style)
    front = pareto_front(times, errs)
    ax.plot([times[i] for i in front], [errs[i] for i in front], "-", color="k", lw=1.0, zorder=2, label="Pareto front")
    ax.scatter([times[i] for i in front], [errs[i] for i in front], s=90, facecolors="none", edgecolors="k", zorder=4)
    on = set(front)
    for i, r in enumerate(rows):
        if r["knob"] in ("preset", "base") or i in on or ekey == "error":
            # presets above right, the base below right, so that the two rarely overlap
            dy, weight = {"preset": (5, "bold"), "base": (-10, "normal")}.get(r["knob"], (4, "normal"))
            ax.annotate(r["name"], (times[i], errs[i]), textcoords="offset points", xytext=(5, dy), fontsize=7, fontweight=weight)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ticker = __import__("matplotlib.ticker").ticker
    for axis in (ax.xaxis, ax.yaxis):  # plain numbers at 1, 2, 5 x 10^k; no crowded minor labels
        axis.set_major_locator(ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
        axis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
        axis.set_minor_formatter(ticker.NullFormatter())
    ax.set_xlabel("steady-state median time (ms)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=6, loc="best")


def plot(render_rows: list[dict] | None, fit_rows: list[dict] | None = None, title: str = "") -> bytes:
    """The speed/accuracy figure as PNG bytes (write them with ``diffenv.images.write_bytes_atomic``).

    Left: image RMSE against the steady median render time, log-log, every configuration coloured
    by its knob, the Pareto front marked and connected, presets and the base annotated. Right
    (when ``fit_rows`` are given): max relative parameter error against the steady fit time.

    Raises:
        InputError: matplotlib is not installed (``pip install 'diffenv[plot]'``), or no rows.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise InputError("plotting needs matplotlib: pip install 'diffenv[plot]'", field="--plot") from None
    panels = [
        (r, k, t, y)
        for r, k, t, y in (
            (render_rows, "rmse", "render: image error vs time", "image RMSE vs reference"),
            (fit_rows, "error", "fit: parameter error vs time", "max relative parameter error"),
        )
        if r
    ]
    if not panels:
        raise InputError("nothing to plot (no rows)", field="--plot")
    fig, axes = plt.subplots(1, len(panels), figsize=(6.4 * len(panels), 4.8), dpi=110, squeeze=False)
    for ax, (rows, ekey, t, ylabel) in zip(axes[0], panels, strict=True):
        _panel(ax, rows, ekey, t, ylabel)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
