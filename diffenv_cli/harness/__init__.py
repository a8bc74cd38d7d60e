"""The benchmark harness: one timing loop, markdown tables, the render and fit sweeps, their plot.

``diffenv bench`` and every ``benchmarks/*.py`` script time through :mod:`.timing`
(:func:`time_call`, :func:`time_calls`, :func:`timed`, :class:`Timing`: the first call,
with compilation, apart from the steady-state median and spread); :mod:`.tables` makes the
markdown tables and the Pareto front; :mod:`.renders` (:func:`render_sweep`) and :mod:`.fits`
(:func:`fit_sweep`) measure speed against accuracy one knob at a time (:mod:`.sweep` holds what
the two share); :mod:`.figure` (:func:`plot`) draws them; :mod:`.physical` times the two-interface
dispersion and dielectric fits (:func:`physical_fit_rows`) and their forward renders. The render half imports :mod:`diffenv`
only; :mod:`.fits` also imports :mod:`fitting`. (No module is named like a function it exports:
importing the module would replace the function on the package.)

The names below are imported on first use, so that importing one module (the tables, say) does
not import the others, nor JAX where it is not needed.
"""

import importlib

_EXPORTS = {
    "Timing": ".timing",
    "block": ".timing",
    "machine_note": ".timing",
    "peak_mib": ".timing",
    "peak_rss_mib": ".timing",
    "time_call": ".timing",
    "time_calls": ".timing",
    "timed": ".timing",
    "fmt": ".tables",
    "format_table": ".tables",
    "mark_front": ".tables",
    "markdown_table": ".tables",
    "pareto_front": ".tables",
    "EYE": ".sweep",
    "FOV": ".sweep",
    "TRUTH": ".sweep",
    "box_downsample": ".sweep",
    "camera": ".sweep",
    "one_at_a_time": ".sweep",
    "scaled_sizes": ".sweep",
    "REF_SEED": ".renders",
    "RenderConfig": ".renders",
    "RenderSetup": ".renders",
    "render_configs": ".renders",
    "render_sweep": ".renders",
    "TARGET_SEED": ".fits",
    "FitConfig": ".fits",
    "FitSetup": ".fits",
    "fit_configs": ".fits",
    "fit_sweep": ".fits",
    "plot": ".figure",
    "PHYSICAL_TRUTH": ".physical",
    "PhysicalSetup": ".physical",
    "format_physical": ".physical",
    "physical_fit_rows": ".physical",
    "physical_render_rows": ".physical",
    "physical_scenes": ".physical",
    "physical_targets": ".physical",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'diffenv_cli.harness' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
