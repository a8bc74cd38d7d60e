"""The key of a program kept by :mod:`diffenv.exported`: exact text forms of what decides it.

:func:`key` hashes (SHA-256) the function's name, :func:`environment` (the source of the
:data:`PACKAGES`, the versions, every JAX option, the ``JAX_*``/``XLA_*``/``EQX_*`` environment,
``embreex``'s presence, the fused kernel's mode and library hash (:func:`diffenv.kernel.key_part`),
the device) and the arguments: their tree structure (each node type by
module and name, with its auxiliary data), each array leaf's shape, dtype and weak type, every
other leaf by :func:`canon`. A value without an exact, process-independent text form raises
:class:`Uncacheable` (and :func:`key` returns ``None``): the call then runs uncached. The rules
are listed in :mod:`diffenv.exported`.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import importlib.metadata
import importlib.util
import os
import sys
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import numpy as np

from . import kernel

__all__ = ["PACKAGES", "Uncacheable", "canon", "environment", "importable", "key", "singleton", "top"]

PACKAGES = ("diffenv", "fitting", "diffenv_cli")
_VERSIONED = ("jax", "jaxlib", "equinox", "optimistix", "lineax", "numpy")
_NAMED = frozenset({"builtins", "jaxtyping", *_VERSIONED})  # packages whose names may appear in a key
_FORMAT = "diffenv-exported-2"
_MAX_ARRAY_BYTES = 1 << 20


class Uncacheable(Exception):
    """A value whose text form is not known to be exact."""


def top(module: str) -> str:
    return module.partition(".")[0]


def importable(x: Any) -> str | None:
    """``module:qualname`` when ``x`` is reached by that name in a hashed or versioned package."""
    mod, qual = getattr(x, "__module__", None), getattr(x, "__qualname__", None)
    if not isinstance(mod, str) or not isinstance(qual, str) or "<" in qual:
        return None
    if top(mod) not in _NAMED and top(mod) not in PACKAGES:
        return None
    if mod == "builtins" and isinstance(x, type):  # NoneType and the like are not attributes of builtins
        return f"builtins:{qual}"
    obj = sys.modules.get(mod)
    for part in qual.split("."):
        obj = getattr(obj, part, None)
    return f"{mod}:{qual}" if obj is x else None


def singleton(x: Any) -> str | None:
    """``module:name`` of a module-level instance of a hashed or versioned package, else ``None``."""
    modname = type(x).__module__
    if top(modname) not in _NAMED and top(modname) not in PACKAGES:
        return None
    mod = sys.modules.get(modname)
    if mod is None:
        return None
    for name, v in list(vars(mod).items()):
        if v is x:
            return f"{mod.__name__}:{name}"
    return None


_SCALARS = (type(None), bool, int, float, complex, str, bytes)


def canon(x: Any) -> Any:
    """An exact, process-independent text form of ``x`` (nested tuples of strings), or raise
    :class:`Uncacheable`. Each form starts with a tag, so values of different kinds never meet."""
    t = type(x)
    if t in _SCALARS:
        return (t.__name__, repr(x))
    if isinstance(x, enum.Enum):
        name = importable(t)
        if name is None:
            raise Uncacheable(t.__qualname__)
        return ("enum", name, x.name)
    if isinstance(x, np.generic) and t.__module__ == "numpy":
        return ("np", str(x.dtype), x.tobytes().hex())
    if t is np.ndarray:
        if x.nbytes > _MAX_ARRAY_BYTES or x.dtype.hasobject:
            raise Uncacheable("array")
        return ("ndarray", str(x.dtype), x.shape, hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest())
    if t in (tuple, list):
        return (t.__name__, tuple(canon(v) for v in x))
    if t in (set, frozenset):
        if len(x) > 1:
            raise Uncacheable("set")
        return (t.__name__, tuple(canon(v) for v in x))
    if t is dict:
        return ("dict", tuple((canon(k), canon(v)) for k, v in x.items()))
    name = importable(x)
    if name is not None:
        return ("name", name)
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        cls = importable(t)
        fields = dataclasses.fields(x)
        extra = set(getattr(x, "__dict__", {})) - {f.name for f in fields}
        if cls is None or extra:
            raise Uncacheable(t.__qualname__)
        return ("dataclass", cls, tuple((f.name, canon(getattr(x, f.name))) for f in fields))
    name = singleton(x)
    if name is not None:
        return ("singleton", name)
    raise Uncacheable(t.__qualname__)


def _treedef_canon(td) -> Any:
    data = td.node_data()
    if data is None:
        return "*"
    typ, aux = data
    cls = importable(typ)
    if cls is None:
        raise Uncacheable(typ.__qualname__)
    return (cls, canon(aux), tuple(_treedef_canon(c) for c in td.children()))


@functools.cache
def _source_hash(packages: tuple[str, ...]) -> str:
    """SHA-256 over every ``.py`` file of ``packages`` (a module or a package folder), path and
    contents with their lengths; raises :class:`Uncacheable` when one cannot be read."""
    h = hashlib.sha256()
    for pkg in packages:
        spec = importlib.util.find_spec(pkg)
        if spec is None or spec.origin is None:
            raise Uncacheable(pkg)
        origin = Path(spec.origin)
        root = origin.parent if spec.submodule_search_locations else None
        files = sorted(p for p in root.rglob("*.py") if p.is_file() and not p.name.startswith(".")) if root else [origin]
        for f in files:
            name = str(f.relative_to(root) if root else f.name).encode()
            try:
                data = f.read_bytes()
            except OSError as e:
                raise Uncacheable(str(f)) from e
            h.update(b"%d:%s%d:" % (len(name), name, len(data)))
            h.update(data)
    return h.hexdigest()


@functools.cache
def _versions() -> tuple:
    md = importlib.metadata
    out = [sys.version, ("embreex", importlib.util.find_spec("embreex") is not None)]
    for dist in _VERSIONED:
        try:
            out.append((dist, md.version(dist)))
        except md.PackageNotFoundError:
            out.append((dist, None))
    return tuple(out)


def environment() -> tuple:
    options = tuple(sorted((k, repr(v)) for k, v in jax.config.values.items()))
    env = tuple(sorted((k, v) for k, v in os.environ.items() if k.startswith(("JAX_", "XLA_", "EQX_"))))
    dev = jax.devices()[0]
    return (_FORMAT, _source_hash(PACKAGES), _versions(), kernel.key_part(), options, env, dev.platform, dev.device_kind)


def _leaf_canon(x: Any) -> Any:
    if eqx.is_array(x):
        dtype = jax.dtypes.canonicalize_dtype(x.dtype)
        return ("array", tuple(x.shape), str(dtype), bool(getattr(x, "weak_type", False)))
    return ("static", canon(x))


def key(name: str, treedef, leaves: list) -> str | None:
    try:
        form = (environment(), name, _treedef_canon(treedef), tuple(_leaf_canon(x) for x in leaves))
    except Exception:  # Uncacheable, or a value that even refuses to be looked at (a PRNG key's dtype, an unset field)
        return None
    return hashlib.sha256(repr(form).encode()).hexdigest()
