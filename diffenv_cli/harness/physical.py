"""The physical fits: two-interface dispersion and the dielectric, timed cold and in steady state.

Two views of a sphere (centre 0, radius 1) in the procedural ``"studio"`` map, 96x96 at 4 spp,
float64; the targets are rendered by diffenv itself at a known truth (:data:`PHYSICAL_TRUTH`):

* ``dispersion 2-interface``: ``model="dispersion"``, ``interfaces=2``, fitted with
  ``fitting.fit(scenes, targets)`` (the default options: global eta scan, then the joint solve);
* ``dielectric``: ``model="dielectric"``, ``interfaces=2`` (the scene's default ``max_bounces``),
  eta per channel, fitted from ``init={"eta": [0.6, 0.6, 0.6]}``.

:func:`physical_fit_rows` times each fit's first call (with compilation) apart from its steady
state (the same call again in the same process) and reports the recovered eta error;
:func:`physical_render_rows` times one forward render (channel planes, jit, steady) of
interfaces=1 against interfaces=2 and the dielectric. Everything returns values; nothing prints.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import diffenv

from .tables import fmt, markdown_table
from .timing import block, time_call, time_calls

__all__ = [
    "PHYSICAL_TRUTH",
    "PhysicalSetup",
    "format_physical",
    "physical_fit_rows",
    "physical_render_rows",
    "physical_scenes",
    "physical_targets",
]

# Truth of the physical fits (eta per channel for both models).
PHYSICAL_TRUTH = {
    "dispersion": {"eta": [0.655, 0.658, 0.662], "bias": 0.04, "scale": 0.96, "power": 5.0},
    "dielectric": {"eta": [0.655, 0.658, 0.662]},
}
# Start of each fit: fitting's defaults for dispersion; a per-channel eta start for the dielectric.
PHYSICAL_INIT = {"dispersion": None, "dielectric": {"eta": [0.6, 0.6, 0.6]}}
_EYES = ((0.0, 0.5, 4.0), (3.2, 1.2, 2.2))


@dataclasses.dataclass(frozen=True)
class PhysicalSetup:
    """Sizes of the physical fits (:meth:`default`: the issue's 96x96 at 4 spp, or the quick one).

    Attributes:
        size: view width = height; spp: camera samples per pixel; cube: procedural map face.
        repeats: steady-state fits per model (after the first, cold one).
        render_repeats: steady-state calls of each forward render.
        models: the fits to run (``"dispersion"``, ``"dielectric"``).
    """

    size: int = 96
    spp: int = 4
    cube: int = 128
    repeats: int = 1
    render_repeats: int = 7
    models: tuple = ("dispersion", "dielectric")

    @classmethod
    def default(cls, quick: bool = False, size: int | None = None, repeats: int | None = None) -> "PhysicalSetup":
        """The issue's setup (two 96x96 views at 4 spp, cube 128^2), or the quick one (32x32 at
        1 spp, cube 32^2: the compilations, about a minute per fit on two cores, dominate)."""
        if quick:
            return cls(size=size or 32, spp=1, cube=32, repeats=repeats or 1, render_repeats=repeats or 3)
        return cls(size=size or 96, repeats=repeats or 1, render_repeats=max(repeats or 7, 3))

    def describe(self) -> str:
        return (
            f"two views of a unit sphere in the procedural 'studio' map {self.cube}^2, {self.size}x{self.size} at {self.spp} spp, "
            f"float64, targets rendered at the truth {PHYSICAL_TRUTH}; dispersion fitted with fitting's defaults, the dielectric "
            f"from eta {PHYSICAL_INIT['dielectric']['eta']}. First fit includes compilation; steady = median of {self.repeats} "
            f"more in the same process. Renders: the three channel planes of the first view, geometry pass and texture cached, "
            f"median of {self.render_repeats}."
        )


def physical_scenes(model: str, interfaces: int = 2, size: int = 96, spp: int = 4, cube: int = 128) -> list[diffenv.Scene]:
    """The two views (float64: call with ``jax_enable_x64`` on)."""
    env = diffenv.procedural_envmap(cube, "studio", dtype=jnp.float64)
    out = []
    for k, eye in enumerate(_EYES):
        cam = diffenv.Camera.look_at(eye, (0, 0, 0), (0, 1, 0), 40.0, size, size, spp=spp, seed=k)
        out.append(diffenv.Scene(cam, diffenv.Sphere((0.0, 0.0, 0.0), 1.0), env, model, interfaces=interfaces))
    return out


def physical_targets(scenes, model: str) -> list[np.ndarray]:
    """Each view rendered at :data:`PHYSICAL_TRUTH` (float64 numpy images)."""
    render = eqx.filter_jit(diffenv.render)
    params = diffenv.make_params(model, PHYSICAL_TRUTH[model])
    return [np.asarray(block(render(s, params)), np.float64) for s in scenes]


def _eta_error(res, model: str) -> float:
    return float(np.max(np.abs(np.asarray(res.params_dict["eta"], np.float64) - np.asarray(PHYSICAL_TRUTH[model]["eta"]))))


def physical_fit_rows(setup: PhysicalSetup | None = None, progress=None, on_evaluation=None) -> list[dict]:
    """Fit each model of ``setup`` to its two views; one row each. ``progress(i, n, name)``
    before each model; ``on_evaluation()`` after every residual evaluation (a profiler's counter).

    Row keys: ``name model first_s median_s min_s max_s q1_s q3_s times_s eta_error rmse steps
    evaluations result`` (``first_s`` includes compilation; the steady statistics are over
    ``repeats`` further fits in the same process; ``evaluations``: residual evaluations of the
    first fit, counted by its progress callback).
    """
    import fitting

    jax.config.update("jax_enable_x64", True)
    setup = setup or PhysicalSetup()
    rows = []
    for i, model in enumerate(setup.models):
        if progress is not None:
            progress(i, len(setup.models), f"fit {model}")
        scenes = physical_scenes(model, 2, setup.size, setup.spp, setup.cube)
        targets = physical_targets(scenes, model)
        counts = []  # residual evaluations of each fit call

        def counted(*_, counts=counts):
            counts[-1] += 1
            if on_evaluation is not None:
                on_evaluation()

        def fit(scenes=scenes, targets=targets, model=model, counts=counts, counted=counted):
            counts.append(0)
            return fitting.fit(scenes, targets, init=PHYSICAL_INIT[model], progress=counted)

        timing = time_call(fit, repeats=setup.repeats)
        res = timing.result
        rows.append(
            {
                "name": f"{model} 2-interface fit",
                "model": model,
                "first_s": timing.first_s,
                **timing.stats(),
                "eta_error": _eta_error(res, model),
                "rmse": float(res.rmse),
                "steps": int(res.steps),
                "evaluations": counts[0],
                "result": res.result,
            }
        )
    return rows


def physical_render_rows(setup: PhysicalSetup | None = None) -> list[dict]:
    """One forward render (channel planes, geometry pass and texture cached, jit) of the first view:
    dispersion with interfaces=1 and 2, and the dielectric (interfaces=2); timed round-robin.

    Row keys: ``name compile_s median_s min_s max_s q1_s q3_s times_s ratio`` (``ratio``: the
    median over the interfaces=1 render's).
    """
    jax.config.update("jax_enable_x64", True)
    setup = setup or PhysicalSetup()
    cases = {
        "dispersion interfaces=1": ("dispersion", 1),
        "dispersion interfaces=2": ("dispersion", 2),
        "dielectric interfaces=2": ("dielectric", 2),
    }
    fns = {}
    for name, (model, itf) in cases.items():
        scene = physical_scenes(model, itf, setup.size, setup.spp, setup.cube)[0]
        params = diffenv.make_params(model, PHYSICAL_TRUTH[model])
        gp = block(eqx.filter_jit(diffenv.geometry_pass)(scene))
        tex = block(eqx.filter_jit(diffenv.prepare_texture)(scene))
        f = eqx.filter_jit(diffenv.render_planes)  # one wrapper per case: its first call is that case's compile
        fns[name] = lambda f=f, a=(scene, params, gp, tex): f(*a)
    timings = time_calls(fns, setup.render_repeats)
    base = timings["dispersion interfaces=1"].median_s
    return [{"name": k, "compile_s": t.first_s, **t.stats(), "ratio": t.median_s / base} for k, t in timings.items()]


def format_physical(fit_rows: list[dict] | None, render_rows: list[dict] | None) -> str:
    """Markdown tables of :func:`physical_fit_rows` and :func:`physical_render_rows` (either may be ``None``)."""
    out = []
    if fit_rows:
        head = ["fit", "first s (compile)", "steady s", "spread s", "max eta error", "rmse", "joint steps", "evaluations"]
        body = [
            [
                r["name"],
                fmt(r["first_s"], ".1f"),
                fmt(r["median_s"], ".2f"),
                "-" if math.isnan(r["min_s"]) else f"{r['min_s']:.2f}..{r['max_s']:.2f}",
                fmt(r["eta_error"], ".1e"),
                fmt(r["rmse"], ".1e"),
                r["steps"],
                r["evaluations"],
            ]
            for r in fit_rows
        ]
        out.append(markdown_table(head, body))
    if render_rows:
        head = ["render (3 planes)", "compile s", "median ms", "spread ms", "ratio to interfaces=1"]
        body = [
            [
                r["name"],
                fmt(r["compile_s"], ".2f"),
                fmt(1e3 * r["median_s"], ".1f"),
                f"{1e3 * r['min_s']:.1f}..{1e3 * r['max_s']:.1f}",
                fmt(r["ratio"], ".2f"),
            ]
            for r in render_rows
        ]
        out.append(markdown_table(head, body))
    return "\n\n".join(out)
