"""Material parameter pytrees, one per shading model: each holds exactly what its model uses."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .errors import InputError

__all__ = ["MODELS", "Dielectric", "Dispersion", "Fresnel", "Glass", "Glossy", "Mirror", "Skybox", "make_params", "params_to_dict"]


def _arr(x):
    return x if isinstance(x, jnp.ndarray) and not isinstance(x, np.ndarray) else jnp.asarray(x, dtype=float)


class Skybox(eqx.Module):
    """Background only: no parameters."""

    model: ClassVar[str] = "skybox"
    names: ClassVar[tuple[str, ...]] = ()


class Mirror(eqx.Module):
    """A perfect mirror: the cube-map lookup along ``reflect(I, N)``; no parameters."""

    model: ClassVar[str] = "mirror"
    names: ClassVar[tuple[str, ...]] = ()


class Glossy(eqx.Module):
    """``w*mirror + (1 - w)*phong``.

    Attributes: ``w`` in [0, 1] (mirror weight); ``ambient``, ``diffuse``, ``specular`` RGB
    ``(3,)``; ``shininess`` (> 0, the Phong exponent).
    """

    w: Float[Array, ""]
    ambient: Float[Array, "3"]
    diffuse: Float[Array, "3"]
    specular: Float[Array, "3"]
    shininess: Float[Array, ""]
    model: ClassVar[str] = "glossy"
    names: ClassVar[tuple[str, ...]] = ("w", "ambient", "diffuse", "specular", "shininess")

    def __init__(self, w=0.5, ambient=0.05, diffuse=0.6, specular=0.4, shininess=32.0):
        self.w = _arr(w)
        self.ambient = jnp.broadcast_to(_arr(ambient), (3,))
        self.diffuse = jnp.broadcast_to(_arr(diffuse), (3,))
        self.specular = jnp.broadcast_to(_arr(specular), (3,))
        self.shininess = _arr(shininess)


class Glass(eqx.Module):
    """Refraction lookup along ``refract(I, N, eta)``; ``eta`` scalar or RGB ``(3,)``.

    ``eta`` is n_incident / n_transmitted (air to glass about 1/1.5 = 0.667).
    """

    eta: Float[Array, "*c"]
    model: ClassVar[str] = "glass"
    names: ClassVar[tuple[str, ...]] = ("eta",)

    def __init__(self, eta=0.667):
        self.eta = _arr(eta)


class Fresnel(eqx.Module):
    """Fresnel blend ``w*reflection + (1 - w)*refraction`` with the lecture's empirical ``w``.

    ``eta`` scalar (or RGB), ``bias``, ``scale``, ``power`` (> 0).
    """

    eta: Float[Array, "*c"]
    bias: Float[Array, ""]
    scale: Float[Array, ""]
    power: Float[Array, ""]
    model: ClassVar[str] = "fresnel"
    names: ClassVar[tuple[str, ...]] = ("eta", "bias", "scale", "power")

    def __init__(self, eta=0.667, bias=0.1, scale=0.9, power=2.0):
        self.eta = _arr(eta)
        self.bias = _arr(bias)
        self.scale = _arr(scale)
        self.power = _arr(power)


class Dispersion(Fresnel):
    """Fresnel blend with chromatic dispersion: ``eta`` is RGB ``(3,)``, one ratio per channel."""

    model: ClassVar[str] = "dispersion"

    def __init__(self, eta=(0.65, 0.66, 0.67), bias=0.1, scale=0.9, power=2.0):
        super().__init__(jnp.broadcast_to(_arr(eta), (3,)), bias, scale, power)


class Dielectric(eqx.Module):
    """A smooth closed dielectric object: exact Fresnel weights at every interface (docs/conventions.md §4.4).

    ``eta`` (its only parameter) is n_outside / n_inside, scalar or RGB ``(3,)`` (then each
    channel follows its own path, as dispersion does); air to glass about 1/1.5 = 0.667. With
    ``interfaces=2`` the light inside is followed as a chain of internal reflections.
    """

    eta: Float[Array, "*c"]
    model: ClassVar[str] = "dielectric"
    names: ClassVar[tuple[str, ...]] = ("eta",)

    def __init__(self, eta=0.667):
        self.eta = _arr(eta)


MODELS: dict[str, type] = {c.model: c for c in (Skybox, Mirror, Glossy, Glass, Fresnel, Dispersion, Dielectric)}

_SHAPES = {"eta": ((), (3,)), "bias": ((),), "scale": ((),), "power": ((),), "w": ((),), "shininess": ((),)}


def _is_number(x) -> bool:
    """A real number given as a Python or numpy scalar (or a 0-d numeric array); booleans are not numbers."""
    if isinstance(x, (bool, np.bool_)):
        return False
    if isinstance(x, (int, float, np.integer, np.floating)):
        return True
    return isinstance(x, np.ndarray) and x.shape == () and (np.issubdtype(x.dtype, np.integer) or np.issubdtype(x.dtype, np.floating))


def _describe(v) -> str:
    """A short, user-facing rendering of a bad parameter value (no reprs of internal objects)."""
    if isinstance(v, (str, int, float, type(None))):
        return repr(v)
    if isinstance(v, (list, tuple)):
        simple = len(v) <= 6 and all(_is_number(x) or isinstance(x, (str, type(None))) for x in v)
        return repr(list(v)) if simple else f"a list of {len(v)} values, not all numbers"
    return f"a {type(v).__name__}"


def _shape_words(shape: tuple) -> str:
    return "a number" if shape == () else f"{shape[0]} numbers" if len(shape) == 1 else f"shape {shape}"


def _param_value(v, field: str, source):
    """One parameter value and its shape; a list or tuple holding JAX arrays (tracers too) is stacked.

    Accepted: a number, a list or tuple of numbers, a numeric numpy array, a JAX array or tracer
    (only its shape can be checked), or a list of those scalars, e.g. ``[e, e, e]`` with ``e`` a
    tracer under ``jax.grad``. Strings (``"0.6"``), booleans and ``None`` are rejected, and
    concrete values must be finite.
    """
    if isinstance(v, jax.Array):
        return v, tuple(v.shape)
    if isinstance(v, (list, tuple)) and any(isinstance(x, jax.Array) for x in v):
        if not all(_is_number(x) or (isinstance(x, jax.Array) and x.shape == ()) for x in v):
            raise InputError(f"expected a number or a list of numbers, got a list of {len(v)} arrays or values", path=source, field=field)
        arr = jnp.stack([jnp.asarray(x) for x in v])
        return arr, tuple(arr.shape)
    if isinstance(v, np.ndarray) and (np.issubdtype(v.dtype, np.integer) or np.issubdtype(v.dtype, np.floating)):
        a = v.astype(np.float64)
    elif _is_number(v) or (isinstance(v, (list, tuple)) and all(_is_number(x) for x in v)):
        a = np.asarray(v, dtype=np.float64)
    else:
        raise InputError(f"expected a number or a list of numbers, got {_describe(v)}", path=source, field=field)
    if not np.all(np.isfinite(a)):
        raise InputError(f"must be finite, got {a.tolist() if a.size <= 6 else f'an array of shape {a.shape}'}", path=source, field=field)
    return v, tuple(a.shape)


def make_params(model: str, params=None, *, source: object = None):
    """The parameter pytree of ``model`` from a dict of the same names (or a material instance).

    Values: numbers, lists of numbers, numpy or JAX arrays, or lists of JAX scalars (tracers
    too: ``{"eta": [e, e, e]}`` under ``jax.grad`` is stacked with ``jnp.stack``). Missing names
    take the class defaults here (a scene file's ``"params"`` must give all of them, see
    :mod:`diffenv.scene`). Raises :class:`InputError` for an unknown model, a name the model
    does not use, a string, boolean or other non-number (``"0.6"`` is not a number), a value of
    the wrong shape, or a non-finite concrete value.
    """
    if model not in MODELS:
        raise InputError(f"unknown model {model!r}; expected one of {sorted(MODELS)}", path=source, field="model")
    cls = MODELS[model]
    if params is None:
        return cls()
    if isinstance(params, eqx.Module):
        if type(params) is not cls:
            raise InputError(f"model {model!r} takes {cls.__name__} parameters, got {type(params).__name__}", path=source, field="params")
        return params
    if not isinstance(params, dict):
        raise InputError(f"expected an object of parameter names, got {type(params).__name__}", path=source, field="params")
    unknown = sorted((k for k in params if k not in cls.names), key=str)
    if unknown:
        raise InputError(f"model {model!r} has no parameter(s) {unknown}; it uses {list(cls.names)}", path=source, field="params")
    values = {}
    for k, v in params.items():
        values[k], shape = _param_value(v, f"params.{k}", source)
        allowed = _SHAPES.get(k, ((), (3,)))
        if shape not in allowed:
            want = " or ".join(_shape_words(s) for s in allowed)
            raise InputError(f"expected {want}, got {_shape_words(shape)}", path=source, field=f"params.{k}")
    return cls(**values)


def params_to_dict(params) -> dict:
    """A material pytree as a plain dict of Python floats / lists (for JSON)."""
    out = {}
    for k in type(params).names:
        v = np.asarray(getattr(params, k))
        out[k] = v.tolist()
    return out
