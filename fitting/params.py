"""Which parameters a model frees, their bounds, and the unconstrained reparametrisation.

The solver works on an unconstrained vector ``z``; the natural parameters ``theta`` (the
material's own values, or for ordered dispersion a base ratio and a spread) are bijective
functions of it:

======================  ====================  =========================================
parameter               range                 map from unconstrained z
======================  ====================  =========================================
``eta`` (each channel)  (0, inf)              ``exp(z)``
``power``               (0, inf)              ``exp(z)``
``shininess``           (0, inf)              ``exp(z)``
``bias``                (-1, 1)               ``-1 + 2 sigmoid(z)``
``scale``               (-1, 4)               ``-1 + 5 sigmoid(z)``
``w``                   (-0.5, 1.5)           ``-0.5 + 2 sigmoid(z)``
Phong colours           unbounded             ``z``
ordered: ``eta_base``   (0, inf)              ``exp(z)``; eta_g = eta_base
ordered: ``eta_spread`` (0, inf)              ``exp(z)``; eta_r = base*exp(spread),
                                              eta_b = base*exp(-spread)
======================  ====================  =========================================

The ranges are wide enough to contain every physically sensible value, and the clamp of the
Fresnel weight makes values beyond them indistinguishable anyway.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

import diffenv
from diffenv import InputError, exported

from .nuisance import NUISANCE_BOUNDS, is_nuisance

__all__ = [
    "BOUNDS",
    "DEFAULT_INIT",
    "PLAUSIBLE",
    "ParamSpace",
    "as_value",
    "check_in_bounds",
    "flat_indices",
    "material_shapes",
    "ordered_eta_theta",
    "theta_at",
]

BOUNDS = {
    "eta": (0.0, np.inf),
    "power": (0.0, np.inf),
    "shininess": (0.0, np.inf),
    "bias": (-1.0, 1.0),
    "scale": (-1.0, 4.0),
    "w": (-0.5, 1.5),
    "ambient": (-np.inf, np.inf),
    "diffuse": (-np.inf, np.inf),
    "specular": (-np.inf, np.inf),
    "eta_base": (0.0, np.inf),
    "eta_spread": (0.0, np.inf),
    **NUISANCE_BOUNDS,  # exposure and pose (fitting.nuisance)
}

# The box random starts are drawn from (and the default eta scan range).
PLAUSIBLE = {"eta": (0.5, 0.95), "bias": (0.0, 0.5), "scale": (0.0, 2.0), "power": (0.5, 8.0)}

DEFAULT_INIT = {
    "eta": 0.72,
    "bias": 0.1,
    "scale": 1.0,
    "power": 2.0,
    "w": 0.5,
    "ambient": 0.05,
    "diffuse": 0.5,
    "specular": 0.3,
    "shininess": 16.0,
}


def _to_theta(name: str, z: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
    lo, hi = BOUNDS[name]
    if lo == 0.0 and hi == np.inf:
        return jnp.exp(z)
    if np.isinf(lo):
        return z
    return lo + (hi - lo) * jax.nn.sigmoid(z)


def _to_z(name: str, theta: Float[ArrayLike, "*s"]) -> Float[np.ndarray, "*s"]:
    lo, hi = BOUNDS[name]
    theta = np.asarray(theta, dtype=np.float64)
    if lo == 0.0 and hi == np.inf:
        return np.log(theta)
    if np.isinf(lo):
        return theta
    u = (theta - lo) / (hi - lo)
    return np.log(u) - np.log1p(-u)


def ordered_eta_theta(eta: Float[ArrayLike, "*c"]) -> dict[str, float]:
    """Ordered-dispersion natural parameters ``{eta_base, eta_spread}`` closest to an RGB eta.

    ``eta_base = eta_g`` and ``eta_spread = log(eta_r / eta_b) / 2``, floored at 1e-3 so the
    ``exp`` reparametrisation stays finite (ratios below 1e-6 are clamped for the same reason).
    """
    eta = np.broadcast_to(np.asarray(eta, dtype=float), (3,))
    spread = 0.5 * float(np.log(max(eta[0], 1e-6) / max(eta[2], 1e-6)))
    return {"eta_base": float(eta[1]), "eta_spread": max(spread, 1e-3)}


def flat_indices(z: dict, names) -> np.ndarray:
    """The entries of ``jax.flatten_util.ravel_pytree(z)`` that the keys ``names`` of the dict
    ``z`` hold, in that vector's order (its keys sorted, each entry raveled); empty where ``z``
    has none of them."""
    out, at = [], 0
    for n in sorted(z):
        size = int(np.prod(np.shape(z[n])))
        if n in names:
            out.extend(range(at, at + size))
        at += size
    return np.asarray(out, dtype=np.int64)


def material_shapes(name: str) -> tuple[tuple[int, ...], ...]:
    """The shapes a material parameter's value may take: ``()`` or ``(3,)`` (one per channel) for
    ``eta`` and the Phong colours, ``()`` for the rest (:func:`diffenv.make_params` accepts the same)."""
    return ((), (3,)) if name in ("eta", "ambient", "diffuse", "specular") else ((),)


def as_value(name: str, value, shapes: tuple[tuple[int, ...], ...], what: str) -> np.ndarray:
    """``value`` (a number or a list of numbers) as a float64 array of one of ``shapes``.

    A single number (or a one-element list) broadcasts to the first shape; a list must have as
    many entries as a shape of ``shapes``. Raises :class:`InputError` (field ``{what}.{name}``)
    for anything else: not numbers (a string, ``None``, a nested list), or the wrong count, e.g.
    ``expected 1 or 3 values, got 2``. Finiteness and bounds are :func:`check_in_bounds`'s.
    """
    field = f"{what}.{name}"
    try:
        raw = np.asarray(value) if not isinstance(value, (str, bytes, dict)) else np.asarray(None)
    except ValueError:  # a ragged nested list
        raw = np.asarray(None)
    if raw.dtype.kind not in "biuf":
        shown = value if isinstance(value, (str, int, float, list, tuple, type(None))) else type(value).__name__
        raise InputError(f"expected a number or a list of numbers, got {shown!r}", field=field)
    v = raw.astype(np.float64)
    if v.ndim > 1:
        raise InputError(f"expected a number or a flat list of numbers, got an array of shape {v.shape}", field=field)
    if v.size == 1:
        return np.array(np.broadcast_to(v.reshape(()), shapes[0]))
    if v.shape in shapes:
        return np.array(v)
    counts = " or ".join(str(n) for n in sorted({1} | {int(np.prod(s)) for s in shapes}))
    raise InputError(f"expected {counts} {'value' if counts == '1' else 'values'}, got {v.size}", field=field)


def check_in_bounds(name: str, value: Float[ArrayLike, "*s"], what: str, closed: bool = False) -> None:
    """Raise :class:`InputError` (field ``{what}.{name}``) unless ``value`` lies in ``BOUNDS[name]``.

    Every entry must be finite and inside the open range, or the closed range with ``closed``.
    """
    lo, hi = BOUNDS[name]
    v = np.asarray(value, dtype=np.float64)
    # Fix (fitting tests): a *fixed* value never goes through the z <-> theta map, so it only needs
    # to lie in the closed range (bias = 1 fixed, i.e. w = 1 everywhere, is a legitimate choice);
    # start values of free parameters must lie strictly inside (the map's image is the open range).
    outside = (np.any(v < lo) or np.any(v > hi)) if closed else (np.any(v <= lo) or np.any(v >= hi))
    if not np.all(np.isfinite(v)) or outside:
        rng = f"[{lo:g}, {hi:g}]" if closed else f"({lo:g}, {hi:g})"
        raise InputError(f"{v.tolist()} is outside the {'closed' if closed else 'open'} range {rng}", field=f"{what}.{name}")


@dataclasses.dataclass(frozen=True, eq=False)
class ParamSpace:
    """The free parameters of one fit and how they map to a material.

    Attributes:
        model: the shading model.
        free: names of the natural parameters the solver moves (in order).
        fixed: values of the material parameters held fixed (material names).
        shapes: shape of each free natural parameter.
        ordered: ``True`` when ``eta`` is parametrised as ordered dispersion
            (``eta_r >= eta_g >= eta_b`` via ``eta_base``, ``eta_spread``).
        starts: the default start of each nuisance parameter the scene has
            (:func:`fitting.nuisance.nuisance_spec`; not part of the structure).
    """

    model: str
    free: tuple[str, ...]
    fixed: dict
    shapes: dict
    ordered: bool = False
    starts: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def build(
        cls, model: str, free=None, fixed=None, ordered: bool = False, rgb: bool = False, nuisance: dict | None = None
    ) -> "ParamSpace":
        """Free = the model's parameters minus ``fixed`` (or exactly ``free`` when given).

        A free ``eta`` is per channel ``(3,)`` for ``dispersion``, and for ``dielectric`` with
        ``rgb`` (one chain per channel, conventions.md §4.4); a scalar otherwise.
        ``nuisance``: the nuisance parameters the scene has, ``{name: (shape, start)}``
        (:mod:`fitting.nuisance`); they are free only where ``free`` names them, and may be fixed.
        Raises :class:`InputError` for a name the model does not use (a mirror has no eta) and
        the scene has no nuisance parameter of.
        """
        cls_ = diffenv.MODELS.get(model)
        if cls_ is None:
            raise InputError(f"unknown model {model!r}; expected one of {sorted(diffenv.MODELS)}", field="model")
        nuisance = dict(nuisance or {})
        names = cls_.names
        fixed = dict(fixed or {})
        for k in list(fixed) + list(free or []):
            if k not in names and k not in nuisance:
                extra = f" (nuisance parameters here: {sorted(nuisance)})" if nuisance and not is_nuisance(k) else ""
                what = "the scene has no nuisance parameter" if is_nuisance(k) else f"model {model!r} has no parameter"
                raise InputError(
                    f"{what} {k!r}; the model uses {list(names) or 'none'}{extra}", field=f"fixed.{k}" if k in fixed else "free"
                )
        chosen = [n for n in (free if free is not None else names) if n not in fixed]
        for k, v in fixed.items():
            # A single number stays a scalar (a per-channel eta may be fixed at one value).
            v = as_value(k, v, (nuisance[k][0],) if k in nuisance else material_shapes(k), "fixed")
            # A fixed nuisance size or exposure must still be > 0 (a zero radius is no object).
            check_in_bounds(k, v, "fixed", closed=not is_nuisance(k))
            fixed[k] = v
        shapes = {}
        for n in chosen:
            if n in nuisance:
                shapes[n] = nuisance[n][0]
            elif n == "eta":
                shapes[n] = (3,) if model == "dispersion" or (rgb and model == "dielectric") else ()
            elif n in ("ambient", "diffuse", "specular"):
                shapes[n] = (3,)
            else:
                shapes[n] = ()
        if ordered:
            if model != "dispersion" or "eta" not in chosen:
                raise InputError("ordered dispersion needs model 'dispersion' with eta free", field="ordered")
            i = chosen.index("eta")
            chosen[i : i + 1] = ["eta_base", "eta_spread"]
            shapes.pop("eta")
            shapes["eta_base"] = ()
            shapes["eta_spread"] = ()
        return cls(model, tuple(chosen), fixed, shapes, ordered, {k: np.asarray(st, np.float64) for k, (_, st) in nuisance.items()})

    def _key(self):
        return (self.model, self.free, tuple(sorted(self.fixed)), tuple(sorted(self.shapes.items())), self.ordered)

    # Hash and equality by structure only: the fixed *values* reach jitted code as dynamic
    # arguments (see ``fixed_arrays``), so one compiled solve serves every value.
    def __hash__(self):
        return hash(self._key())

    def __eq__(self, other):
        return isinstance(other, ParamSpace) and self._key() == other._key()

    def fixed_arrays(self) -> dict[str, Array]:
        """The fixed values as arrays of the default float type (dynamic arguments of jitted code)."""
        return {k: jnp.asarray(v, dtype=float) for k, v in self.fixed.items()}

    @property
    def size(self) -> int:
        return int(sum(int(np.prod(self.shapes[n])) for n in self.free))

    def labels(self) -> list[str]:
        """One label per entry of the flat natural-parameter vector, e.g. ``eta[0]``."""
        out = []
        for n in self.free:
            k = int(np.prod(self.shapes[n]))
            out += [n] if self.shapes[n] == () else [f"{n}[{i}]" for i in range(k)]
        return out

    # -- conversions ---------------------------------------------------------------------------
    def theta_to_flat(self, theta: dict) -> Float[Array, " p"]:
        """The natural parameters as one flat vector ``(size,)``, in ``free`` order (see :meth:`labels`)."""
        return jnp.concatenate([jnp.ravel(jnp.asarray(theta[n], dtype=float)) for n in self.free]) if self.free else jnp.zeros((0,))

    def flat_to_theta(self, flat: Float[ArrayLike, " p"]) -> dict:
        """The inverse of :meth:`theta_to_flat`: ``{name: array of shapes[name]}``."""
        out, i = {}, 0
        for n in self.free:
            k = int(np.prod(self.shapes[n]))
            out[n] = flat[i : i + k].reshape(self.shapes[n])
            i += k
        return out

    def z_to_theta(self, z: dict) -> dict:
        """Natural parameters from the unconstrained ``z`` (the maps of the module docstring; jittable)."""
        return {n: _to_theta(n, z[n]) for n in self.free}

    def theta_to_z(self, theta: dict) -> dict:
        """The unconstrained ``z`` of natural parameters strictly inside their ranges (NaN or inf outside)."""
        # On the host, then one transfer each (eagerly, jnp.asarray and reshape compile a program per shape).
        dt = jax.dtypes.canonicalize_dtype(np.float64)
        return {n: jax.device_put(np.asarray(_to_z(n, theta[n]), dtype=dt).reshape(self.shapes[n])) for n in self.free}

    def material_dict(self, theta: dict, fixed: dict | None = None) -> dict:
        """Material parameter dict (``eta``, ``bias``, ...) from natural parameters plus the fixed ones.

        ``fixed`` overrides the stored fixed values (jitted code passes them as arrays).
        """
        m = {k: v for k, v in (self.fixed_arrays() if fixed is None else fixed).items() if not is_nuisance(k)}
        for n in self.free:
            if n in ("eta_base", "eta_spread") or is_nuisance(n):
                continue
            m[n] = theta[n]
        if self.ordered:
            b, s = theta["eta_base"], theta["eta_spread"]
            m["eta"] = jnp.stack([b * jnp.exp(s), b, b * jnp.exp(-s)])
        return m

    def material(self, theta: dict, fixed: dict | None = None):
        """The material pytree (:func:`diffenv.make_params`) of :meth:`material_dict`."""
        return diffenv.make_params(self.model, self.material_dict(theta, fixed))

    def nuisance(self, theta: dict, fixed: dict | None = None) -> dict:
        """The nuisance values (exposure, pose) of ``theta`` plus the fixed ones, by name; ``{}`` when none."""
        out = {k: v for k, v in (self.fixed_arrays() if fixed is None else fixed).items() if is_nuisance(k)}
        out.update({n: theta[n] for n in self.free if is_nuisance(n)})
        return out

    def split(self, theta: dict, fixed: dict | None = None) -> tuple:
        """``(material, nuisance)``: what :func:`fitting.nuisance.render_planes` takes."""
        return self.material(theta, fixed), self.nuisance(theta, fixed)

    @property
    def nuisance_free(self) -> tuple[str, ...]:
        """The free nuisance parameters, in ``free`` order."""
        return tuple(n for n in self.free if is_nuisance(n))

    def init_theta(self, init: dict | None) -> dict:
        """Natural-parameter start values from a material-name dict (defaults where absent).

        Every entry of ``init`` must name a parameter of the model; an entry for a parameter that
        is not fixed must have as many values as the parameter (one, or three for an RGB eta; one
        broadcasts), finite and strictly inside :data:`BOUNDS` (a fixed parameter's start is
        ignored: it is held at its fixed value).
        Raises :class:`InputError` with field ``init.NAME`` otherwise.
        """
        init = dict(init or {})
        for k, v in init.items():
            if k not in diffenv.MODELS[self.model].names and k not in self.starts:
                raise InputError(f"model {self.model!r} has no parameter {k!r}", field=f"init.{k}")
            if k in self.fixed:
                continue  # held at its fixed value (checked by build); the start is not used
            shape = self.shapes.get(k, (3,) if k == "eta" and self.ordered else None)
            init[k] = as_value(k, v, (shape,) if shape is not None else material_shapes(k), "init")
            check_in_bounds(k, init[k], "init")
        theta = {}
        for n in self.free:
            if n in ("eta_base", "eta_spread"):
                eta = np.broadcast_to(np.asarray(init.get("eta", DEFAULT_INIT["eta"]), dtype=float), (3,))
                check_in_bounds("eta", eta, "init")
                if not (eta[0] >= eta[1] >= eta[2]):
                    raise InputError(f"ordered dispersion needs eta_r >= eta_g >= eta_b, got {eta.tolist()}", field="init.eta")
                theta.update(ordered_eta_theta(eta))
                continue
            default = self.starts[n] if n in self.starts else DEFAULT_INIT[n]
            v = np.broadcast_to(np.asarray(init.get(n, default), dtype=float), self.shapes[n])
            check_in_bounds(n, v, "init")
            theta[n] = np.array(v)
        return theta


def theta_at(space: ParamSpace, z: dict) -> dict:
    """``space.z_to_theta(z)`` as numpy arrays, computed by one compiled program (eagerly, the
    reparametrisation's few operations compile a small program each)."""
    return {k: np.asarray(v) for k, v in _z_to_theta(space, z).items()}


@exported.filter_jit
def _z_to_theta(space: ParamSpace, z: dict) -> dict:
    return space.z_to_theta(z)
