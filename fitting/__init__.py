"""fitting: recover material parameters (eta, Fresnel bias/scale/power, ...) from images with optimistix.

The public names are imported on first use, so that ``diffenv --help`` (whose CLI lives in this
package) does not pay for importing JAX.
"""

import importlib

_EXPORTS = {
    "BOUNDS": ".params",
    "PLAUSIBLE": ".params",
    "ParamSpace": ".params",
    "Problem": ".problem",
    "FitResult": ".report",
    "SOLVERS": ".solve",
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
