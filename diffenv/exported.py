"""Compiled programs kept across processes: ``jax.export`` of jitted functions, under a safe key.

JAX's persistent compilation cache keys on the *lowered* program, so every process still traces
a function and lowers it to StableHLO before it can look the compiled program up: for a fit's
normal-equations step that is most of a warm ``diffenv fit`` (about 1.2 s of tracing and
lowering against 0.3 s to load the compiled program). :func:`filter_jit` wraps a function like
``equinox.filter_jit``; while :func:`enable` has set a folder (the command line does, beside
JAX's cache), the first call of each argument structure exports the function
(:func:`jax.export.export`) and writes the serialized StableHLO to the folder, and a later
process that meets the same key loads it and calls it without tracing the Python function
(compiling it goes through JAX's persistent cache as usual). With no folder set (the library's
default) a wrapped function is exactly ``equinox.filter_jit`` of it.

The key (a SHA-256) is built from what decides the program, and only from values whose text
form is known to be exact:

* the function's module and qualified name, the source of the ``diffenv``, ``fitting`` and
  ``diffenv_cli`` packages (a hash of every ``.py`` file), the versions of Python, jax, jaxlib,
  equinox, optimistix, lineax and numpy, the JAX options that change programs (x64, matmul
  precision, rank promotion, debug NaNs/Infs), ``XLA_FLAGS`` and the device;
* the arguments' tree structure, with every node type by module and name and its auxiliary
  data; for each array leaf its shape, dtype and weak type; every other leaf by value.

Values are written out by :func:`_canon`, which accepts ``None``, booleans, numbers, strings,
bytes, tuples, lists, dicts, sets, enums, numpy scalars and arrays (by their bytes), dataclass
instances (field by field), and objects importable by module and name (classes, module-level
functions, module-level singletons such as equinox's ``Missing``). Anything else (a lambda, a
closure, an object with only a default ``repr``) makes the call *uncacheable*: it runs through
``equinox.filter_jit`` as if no folder were set, so a key never stands for two programs.
A program that cannot be exported (a host callback, say) is remembered as uncacheable for the
process and run the same way. A file that cannot be read or deserialised is a miss (exported
again and rewritten). Files are written to a temporary name and renamed, so concurrent
processes never read half a file.

The folder holds, per key, ``KEY.jaxexport`` (``Exported.serialize()``) and ``KEY.out`` (a
pickle of the outputs' tree structure and their non-array leaves). Reading a pickle runs code
named in it: the folder must be as private as the compilation cache beside it (whose compiled
programs run as native code anyway). Old keys are never deleted; removing the folder is safe.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import importlib
import io
import os
import pickle
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any, Callable

import equinox as eqx
import jax
import numpy as np

__all__ = ["enable", "filter_jit", "folder"]

_FOLDER: Path | None = None
_LOCK = threading.Lock()
_VERSION = "diffenv-exported-1"
_PACKAGES = ("diffenv", "fitting", "diffenv_cli")
_MAX_ARRAY_BYTES = 1 << 20
# CPU linear algebra targets (LAPACK through jaxlib) that jax.export does not list as stable
# across jaxlib versions; the key holds jaxlib's version, so a file is only read by the jaxlib
# that wrote it.
_LAPACK = tuple(
    f"lapack_{p}{op}_ffi"
    for p in "sdcz"
    for op in (
        *("getrf", "geqrf", "geqp3", "orgqr", "ungqr", "ormqr", "unmqr", "potrf", "gesdd", "gesvd", "syevd", "heevd"),
        *("geev", "gees", "gehrd", "sytrd", "hetrd", "gtsv", "trsm", "trtri", "tridiagonal", "tridiagonal_solve"),
    )
)


class _Uncacheable(Exception):
    """A value whose text form is not known to be exact."""


def enable(path: str | os.PathLike | None) -> Path | None:
    """Keep exported programs in ``path`` (created if needed); ``None`` turns it off.

    Returns the folder, or ``None`` when off or when the folder cannot be created (the wrapped
    functions then behave as ``equinox.filter_jit``).
    """
    global _FOLDER
    if path is None:
        _FOLDER = None
        return None
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError:
        _FOLDER = None
        return None
    _FOLDER = p
    return p


def folder() -> Path | None:
    """The folder set by :func:`enable`, or ``None``."""
    return _FOLDER


# --- the key -------------------------------------------------------------------------------


def _importable(x: Any) -> str | None:
    """``module:qualname`` when importing it gives ``x`` itself, else ``None``."""
    mod, qual = getattr(x, "__module__", None), getattr(x, "__qualname__", None)
    if not isinstance(mod, str) or not isinstance(qual, str) or "<" in qual:
        return None
    if mod == "builtins" and isinstance(x, type):  # NoneType and the like are not attributes of builtins
        return f"builtins:{qual}"
    obj = sys.modules.get(mod)
    for part in qual.split("."):
        obj = getattr(obj, part, None)
    return f"{mod}:{qual}" if obj is x else None


def _singleton(x: Any) -> str | None:
    """``module:name`` of a module-level instance (``Missing``, a lineax tag), else ``None``."""
    mod = sys.modules.get(type(x).__module__)
    if mod is None:
        return None
    for name, v in vars(mod).items():
        if v is x:
            return f"{mod.__name__}:{name}"
    return None


def _canon(x: Any) -> Any:
    """An exact, process-independent text form of ``x`` (nested tuples of strings), or raise
    :class:`_Uncacheable`. Each form starts with a tag, so values of different kinds never meet."""
    if x is None or isinstance(x, (bool, int, float, complex, str, bytes)):
        return (type(x).__name__, repr(x))
    if isinstance(x, enum.Enum):
        return ("enum", _canon(type(x)), x.name)
    if isinstance(x, np.generic):
        return ("np", str(x.dtype), x.tobytes().hex())
    if isinstance(x, np.ndarray):
        if x.nbytes > _MAX_ARRAY_BYTES or x.dtype == object:
            raise _Uncacheable("array")
        return ("ndarray", str(x.dtype), x.shape, hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest())
    if isinstance(x, (tuple, list)):
        return (type(x).__name__, tuple(_canon(v) for v in x))
    if isinstance(x, (set, frozenset)):
        return (type(x).__name__, tuple(sorted((_canon(v) for v in x), key=repr)))
    if isinstance(x, dict):
        return ("dict", tuple(sorted(((_canon(k), _canon(v)) for k, v in x.items()), key=repr)))
    name = _importable(x)
    if name is not None:
        return ("name", name)
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        cls = _importable(type(x))
        if cls is None:
            raise _Uncacheable(type(x).__qualname__)
        return ("dataclass", cls, tuple((f.name, _canon(getattr(x, f.name))) for f in dataclasses.fields(x)))
    name = _singleton(x)
    if name is not None:
        return ("singleton", name)
    raise _Uncacheable(type(x).__qualname__)


def _treedef_canon(td) -> Any:
    data = td.node_data()
    if data is None:
        return "*"
    typ, aux = data
    cls = _importable(typ)
    if cls is None:
        raise _Uncacheable(typ.__qualname__)
    return (cls, _canon(aux), tuple(_treedef_canon(c) for c in td.children()))


@functools.cache
def _source_hash() -> str:
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for pkg in _PACKAGES:  # installed side by side (one distribution)
        root = here.parent / pkg
        for f in sorted(root.rglob("*.py")):
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def _versions() -> tuple:
    import importlib.metadata as md

    out = [sys.version]
    for dist in ("jax", "jaxlib", "equinox", "optimistix", "lineax", "numpy"):
        try:
            out.append((dist, md.version(dist)))
        except md.PackageNotFoundError:
            out.append((dist, None))
    return tuple(out)


_STATIC_VERSIONS: tuple | None = None


def _environment() -> tuple:
    global _STATIC_VERSIONS
    if _STATIC_VERSIONS is None:
        _STATIC_VERSIONS = _versions()
    cfg = jax.config
    dev = jax.devices()[0]
    names = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion", "jax_numpy_dtype_promotion")
    options = tuple((k, str(getattr(cfg, k, None))) for k in (*names, "jax_debug_nans", "jax_debug_infs"))
    return (
        _VERSION,
        _source_hash(),
        _STATIC_VERSIONS,
        options,
        os.environ.get("XLA_FLAGS", ""),
        dev.platform,
        dev.device_kind,
        jax.device_count(),
    )


def _leaf_canon(x: Any) -> Any:
    if eqx.is_array(x):
        dtype = jax.dtypes.canonicalize_dtype(x.dtype)
        return ("array", tuple(x.shape), str(dtype), bool(getattr(x, "weak_type", False)))
    return ("static", _canon(x))


def _key(name: str, treedef, leaves: list) -> str | None:
    try:
        form = (_environment(), name, _treedef_canon(treedef), tuple(_leaf_canon(x) for x in leaves))
    except _Uncacheable:
        return None
    return hashlib.sha256(repr(form).encode()).hexdigest()


# --- the wrapper ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Program:
    call: Callable  # jax.jit(Exported.call): the array leaves in, the output's array leaves out
    out_tree: Any
    out_static: tuple  # the output leaves: None where an array goes, else the value

    checked: list = dataclasses.field(default_factory=lambda: [False])  # set after a first call that worked

    def __call__(self, dyn: list):
        arrays = iter(self.call(*dyn))
        leaves = [next(arrays) if s is None else s[0] for s in self.out_static]
        out = jax.tree.unflatten(self.out_tree, leaves)
        self.checked[0] = True
        return out


_PLAIN = (type(None), bool, int, float, complex, str, bytes, tuple, list, dict, set, frozenset, type)


class _Pickler(pickle.Pickler):
    """Pickles module-level instances (equinox's ``Missing``, lineax tags) by name, so that loading
    gives the same object back: tree nodes compare their auxiliary data by identity."""

    def persistent_id(self, obj):
        if isinstance(obj, _PLAIN) or callable(obj):
            return None
        return _singleton(obj)


class _Unpickler(pickle.Unpickler):
    def persistent_load(self, pid):
        mod, name = pid.split(":", 1)
        return getattr(importlib.import_module(mod), name)


def _dumps(x) -> bytes:
    buf = io.BytesIO()
    _Pickler(buf, protocol=pickle.HIGHEST_PROTOCOL).dump(x)
    return buf.getvalue()


def _loads(b: bytes):
    return _Unpickler(io.BytesIO(b)).load()


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


class _ExportedJit:
    def __init__(self, fn: Callable):
        self._fn = fn
        self._jit = eqx.filter_jit(fn)
        self._name = f"{fn.__module__}:{fn.__qualname__}"
        self._programs: dict[str, _Program | None] = {}
        functools.update_wrapper(self, fn)

    def __call__(self, *args, **kwargs):
        root = _FOLDER
        # One device only: an exported program's outputs are committed to their device, which a
        # later program sharded over several devices (shard_map) refuses as an input.
        if root is None or jax.config.jax_disable_jit or jax.device_count() != 1:
            return self._jit(*args, **kwargs)
        leaves, treedef = jax.tree.flatten((args, kwargs))
        if any(isinstance(x, jax.core.Tracer) for x in leaves):  # inside another transformation
            return self._jit(*args, **kwargs)
        key = _key(self._name, treedef, leaves)
        if key is None:
            return self._jit(*args, **kwargs)
        with _LOCK:
            if key not in self._programs:
                self._programs[key] = self._load(root, key) or self._export(root, key, treedef, leaves)
            program = self._programs[key]
        if program is None:
            return self._jit(*args, **kwargs)
        try:
            return program([x for x in leaves if eqx.is_array(x)])
        except Exception:
            if program.checked[0]:
                raise
            # The first call of a loaded or exported program failed (a call JAX's export rules
            # reject): this key runs uncached from now on; a genuine error is raised again below.
            with _LOCK:
                self._programs[key] = None
            return self._jit(*args, **kwargs)

    def _load(self, root: Path, key: str) -> _Program | None:
        try:
            blob = (root / f"{key}.jaxexport").read_bytes()
            out_tree, out_static = _loads((root / f"{key}.out").read_bytes())
            exp = jax.export.deserialize(bytearray(blob))
        except Exception:  # missing, half-written by an older run, or from another format: a miss
            return None
        if exp.nr_devices != 1:
            return None
        return _Program(self._jit_call(exp), out_tree, out_static)

    def _export(self, root: Path, key: str, treedef, leaves: list) -> _Program | None:
        is_array = [eqx.is_array(x) for x in leaves]
        box: dict = {}

        def flat(*dyn):
            it = iter(dyn)
            full = [next(it) if a else x for x, a in zip(leaves, is_array, strict=True)]
            args, kwargs = jax.tree.unflatten(treedef, full)
            out_leaves, out_tree = jax.tree.flatten(self._fn(*args, **kwargs))
            box["out"] = (out_tree, tuple(None if eqx.is_array(v) else (v,) for v in out_leaves))
            return [v for v in out_leaves if eqx.is_array(v)]

        flat.__name__ = flat.__qualname__ = getattr(self._fn, "__name__", "fn")  # JAX's logs and program names

        specs = [
            jax.ShapeDtypeStruct(x.shape, jax.dtypes.canonicalize_dtype(x.dtype), weak_type=bool(getattr(x, "weak_type", False)))
            for x, a in zip(leaves, is_array, strict=True)
            if a
        ]
        checks = [jax.export.DisabledSafetyCheck.custom_call(t) for t in _LAPACK]
        try:
            exp = jax.export.export(jax.jit(flat), disabled_checks=checks)(*specs)
            blob = exp.serialize()
            meta = _dumps(box["out"])
            # Run what a later process will load (the round trip drops what the module carries
            # beyond its text, e.g. locations), so that both compile the same program and JAX's
            # persistent cache serves the later one.
            exp = jax.export.deserialize(blob)
        except Exception:  # not exportable (a host callback, an unknown custom call, an unpicklable output)
            return None
        if exp.nr_devices != 1:  # a program over several devices (shard_map): JAX calls it only in that context
            return None
        try:
            _atomic_write(root / f"{key}.jaxexport", bytes(blob))
            _atomic_write(root / f"{key}.out", meta)
        except OSError:  # a read-only or full folder: this process still uses what it exported
            pass
        return _Program(self._jit_call(exp), *box["out"])

    def _jit_call(self, exp) -> Callable:
        """``jax.jit(exp.call)``, named ``NAME_exported`` after the function (JAX's logs, its cache's file names)."""

        def call(*dyn):
            return exp.call(*dyn)

        call.__name__ = call.__qualname__ = getattr(self._fn, "__name__", "fn") + "_exported"
        return jax.jit(call)


def filter_jit(fn: Callable) -> Callable:
    """``equinox.filter_jit(fn)``, whose programs are kept in :func:`folder` when one is set.

    Same calling convention as ``equinox.filter_jit``: array leaves of the arguments are traced,
    every other leaf is static, and non-array outputs come back as they were. Called inside
    another JAX transformation (a tracer among the arguments), or with ``jax.disable_jit``, it is
    plain ``equinox.filter_jit``.
    """
    return _ExportedJit(fn)
