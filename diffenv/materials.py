"""Material parameter pytrees, one per shading model: each holds exactly what its model uses."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .errors import InputError

__all__ = ["MODELS", "Dispersion", "Fresnel", "Glass", "Glossy", "Mirror", "Skybox", "make_params", "params_to_dict"]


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


MODELS: dict[str, type] = {c.model: c for c in (Skybox, Mirror, Glossy, Glass, Fresnel, Dispersion)}

_SHAPES = {"eta": ((), (3,)), "bias": ((),), "scale": ((),), "power": ((),), "w": ((),), "shininess": ((),)}


def make_params(model: str, params=None, *, source: object = None):
    """The parameter pytree of ``model`` from a dict of the same names (or a material instance).

    Missing names take the class defaults. Raises :class:`InputError` for an unknown model, a
    name the model does not use, or a value of the wrong shape.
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
    unknown = sorted(set(params) - set(cls.names))
    if unknown:
        raise InputError(f"model {model!r} has no parameter(s) {unknown}; it uses {list(cls.names)}", path=source, field="params")
    for k, v in params.items():
        if isinstance(v, jax.Array):
            # Possibly a tracer inside jit: only the shape can be checked here.
            shape, ok = tuple(v.shape), True
        else:
            try:
                shape = np.shape(v)
                ok = bool(np.all(np.isfinite(np.asarray(v, dtype=float))))
            except (TypeError, ValueError):
                raise InputError(f"expected a number or a list of numbers, got {v!r}", path=source, field=f"params.{k}") from None
        allowed = _SHAPES.get(k, ((), (3,)))
        if model == "dispersion" and k == "eta":
            allowed = ((), (3,))
        if shape not in allowed:
            want = " or ".join("a number" if s == () else "3 numbers" for s in allowed)
            raise InputError(f"expected {want}, got shape {shape}", path=source, field=f"params.{k}")
        if not ok:
            raise InputError(f"must be finite, got {v!r}", path=source, field=f"params.{k}")
    return cls(**params)


def params_to_dict(params) -> dict:
    """A material pytree as a plain dict of Python floats / lists (for JSON)."""
    out = {}
    for k in type(params).names:
        v = np.asarray(getattr(params, k))
        out[k] = v.tolist()
    return out
