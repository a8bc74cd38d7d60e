"""fitting: recover material parameters (eta, Fresnel bias/scale/power, ...) from images with optimistix.

The public names are imported on first use, so that ``import fitting`` (and the command line
built on it) does not pay for importing JAX.

Modules:

* :mod:`fitting.solve`: :func:`fit`, the entry point; it resolves a :class:`fitting.options.FitOptions`;
  :func:`check_start` validates the parameter options alone (no images).
* :mod:`fitting.options`: the frozen options of one fit, the solver, loss and strategy names.
* :mod:`fitting.single`: one model fitted, at one resolution or coarse to fine.
* :mod:`fitting.scan`: the global eta scan (why and how: its docstring).
* :mod:`fitting.local`: local solves (optimistix, or Levenberg-Marquardt on normal equations).
* :mod:`fitting.normal`: normal equations accumulated view by view, and their minimiser.
* :mod:`fitting.selection`: ``model="auto"`` (the lowest BIC).
* :mod:`fitting.progress`: the cost recorder, Ctrl-C, the quiet stop.
* :mod:`fitting.problem`: :class:`Problem` (targets, masks, geometry passes, residuals).
* :mod:`fitting.nuisance`: exposure and pose, fitted only when ``free`` names them.
* :mod:`fitting.masks`: :func:`object_mask` (``masks="object"``, for photographs).
* :mod:`fitting.params`: :class:`ParamSpace`, :data:`BOUNDS`, :data:`PLAUSIBLE`.
* :mod:`fitting.report`: :class:`FitResult` and the uncertainty analysis.
* :mod:`fitting.verdict`: the images' noise (:func:`estimate_noise`) and whether the residual exceeds it.
"""

import importlib

_EXPORTS = {
    "BOUNDS": ".params",
    "PLAUSIBLE": ".params",
    "ParamSpace": ".params",
    "Problem": ".problem",
    "FitResult": ".report",
    "SOLVERS": ".options",
    "check_start": ".solve",
    "estimate_noise": ".verdict",
    "object_mask": ".masks",
    "fit": ".solve",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'fitting' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
