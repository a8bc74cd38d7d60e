"""fitting: recover material parameters (eta, Fresnel bias/scale/power, ...) from images with optimistix."""

from .params import BOUNDS as BOUNDS
from .params import PLAUSIBLE as PLAUSIBLE
from .params import ParamSpace as ParamSpace
from .problem import Problem as Problem
from .report import FitResult as FitResult
from .solve import SOLVERS as SOLVERS
from .solve import fit as fit

__all__ = ["BOUNDS", "PLAUSIBLE", "FitResult", "ParamSpace", "Problem", "SOLVERS", "fit"]
