"""The fit sweep: speed against accuracy of :func:`fitting.fit`, one knob at a time.

It fits the dispersion parameters to a synthetic target (rendered in float64 at known truth
with many samples per pixel, so no configuration fits a zero-residual problem) for each solver,
resolution, coarse-to-fine schedule and dtype; it reports the first fit (which includes whatever
compilation that configuration still needed) apart from the steady-state median (through
:func:`diffenv_cli.harness.timing.time_call`), and the largest relative error of any parameter
against the truth. Everything returns values; nothing prints.
"""

from __future__ import annotations

import dataclasses
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import diffenv
import fitting
from diffenv import InputError
from diffenv.presets import cast_floats

from .sweep import TRUTH, box_downsample, camera, one_at_a_time, scaled_sizes
from .tables import mark_front
from .timing import block, time_call

__all__ = ["TARGET_SEED", "FitConfig", "FitSetup", "fit_configs", "fit_sweep"]

# Seed of the target's jitter: different from the configurations' seed 0, so a many-spp fit does
# not see its own sample positions in the target.
TARGET_SEED = 7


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
        return cls(size=s, repeats=repeats or 2, resolutions=scaled_sizes(s, (0.5, 1, 2)))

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
    return [base] + one_at_a_time(
        base,
        [
            ("solver", "solver", setup.solvers, "solver {}"),
            ("resolution", "size", setup.resolutions, "{0}x{0}"),
            ("spp", "spp", setup.spps, "spp {}"),
            ("schedule", "schedule", schedules, None),
            ("dtype", "dtype", setup.dtypes, "{}"),
        ],
    )


def _max_rel_error(params: dict, truth: dict) -> float:
    return max(float(np.max(np.abs(np.asarray(params[k], np.float64) - np.asarray(v)) / np.abs(np.asarray(v)))) for k, v in truth.items())


def _fit_levels(levels, setup, cfg):
    """One coarse-to-fine fit: the setup's strategy on the first level, local solves after it."""
    init = {k: list(v) if isinstance(v, tuple) else v for k, v in setup.init}
    res = fitting.fit(levels[0][0], levels[0][1], init=init, solver=cfg.solver, strategy=setup.strategy)
    for scene, target in levels[1:]:
        res = fitting.fit(scene, target, init=res.params_dict, solver=cfg.solver, strategy="local")
    return res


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
            s = diffenv.Scene(camera(cfg.size, setup.target_spp, TARGET_SEED), diffenv.Sphere(), env, "dispersion", edges="seamless")
            targets[cfg.size] = np.asarray(block(render(s, params)), np.float64)
        target = targets[cfg.size]
        levels = []
        for f in cfg.schedule:
            n = cfg.size // f
            s = diffenv.Scene(camera(n, cfg.spp), diffenv.Sphere(), env, "dispersion", edges="seamless")
            levels.append((cast_floats(s, cfg.dtype), box_downsample(target, n)))
        old = jax.config.jax_enable_x64
        jax.config.update("jax_enable_x64", cfg.dtype == "float64")
        try:
            with warnings.catch_warnings():
                # x64 off: jax warns each time an int64/float64 request is truncated; that is the point.
                warnings.filterwarnings("ignore", message="Explicitly requested dtype", category=UserWarning)
                timing = time_call(_fit_levels, levels, setup, cfg, repeats=setup.repeats)
        finally:
            jax.config.update("jax_enable_x64", old)
        res = timing.result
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
                "first_s": timing.first_s,
                **timing.stats(),
                "error": _max_rel_error(pd, TRUTH),
                "rmse": float(res.rmse),
                "steps": int(res.steps),
                "result": res.result,
                "params": pd,
            }
        )
    base = rows[0]["median_s"]
    for r in rows:
        r["ratio"] = r["median_s"] / base
    mark_front(rows, "median_s", "error")
    return rows
