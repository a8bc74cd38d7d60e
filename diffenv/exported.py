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
default) a wrapped function is exactly ``equinox.filter_jit`` of it. Here and below,
``equinox.filter_jit`` stands for :func:`diffenv.compileopts.filter_jit`: every program, loaded
or traced, compiles with :data:`diffenv.compileopts.COMPILER_OPTIONS` where
:func:`diffenv.compileopts.applied` says so.

Only what can be keyed exactly is cached; everything else runs through ``equinox.filter_jit``
as if no folder were set, so that a key never stands for two programs:

* the function: a module-level function without a closure, of a module in one of the
  :data:`~diffenv.exportkey.PACKAGES` whose source is hashed (``diffenv``, ``fitting``, ``diffenv_cli``); anything
  else (a lambda, a closure, a ``functools.partial``, a user's function) is plain
  ``equinox.filter_jit``;
* the call: one CPU device, no tracer among the arguments (not inside another transformation),
  not under ``jax.disable_jit``, hashable static arguments (else equinox raises its own error);
* the key (a SHA-256): the function's module and name; the source of the packages; the versions
  of Python, jax, jaxlib, equinox, optimistix, lineax and numpy; every JAX option
  (``jax.config.values``); every ``JAX_*``, ``XLA_*`` and ``EQX_*`` environment variable;
  whether ``embreex`` is installed (the mesh search's ``auto`` backend is chosen while tracing);
  the arguments' tree structure, each node type by module and name with its auxiliary data; for
  each array leaf its shape, dtype and weak type; every other leaf by value (:func:`diffenv.exportkey.canon`).

:func:`~diffenv.exportkey.canon` accepts ``None``, ``bool``, ``int``, ``float``, ``complex``, ``str``, ``bytes``
(exact types, no subclasses), tuples, lists and dicts (in order), sets of at most one element
(a larger set's iteration order, which a traced program may follow, depends on the process's hash
seed), enums, numpy scalars and plain ``ndarray``s (by their bytes, up to 1 MiB), dataclass
instances (field by field, no other attributes), and classes, functions and module-level
instances (equinox's ``Missing``, lineax tags) of the hashed or versioned packages, by name.
Anything else makes the call uncacheable.

A program that cannot be exported (a host callback, as in the Embree mesh search), runs on
several devices, or returns a weakly typed array, is recorded as such (``KEY.none``) and runs
through ``equinox.filter_jit``; so does a loaded program whose first call fails. A file that
cannot be read, does not match its recorded SHA-256 or cannot be deserialised is a miss
(exported again and rewritten). Files are written to a temporary name and renamed, so
concurrent processes never read half a file.

The folder (created private, mode 0700) holds, per key, ``KEY.jaxexport``
(``Exported.serialize()``) and ``KEY.out`` (a pickle of the file's SHA-256, the outputs' tree
structure and their non-array leaves). Reading a pickle runs code named in it: the folder must
be as private as the compilation cache beside it (whose compiled programs run as native code
anyway). Nothing is ever deleted: each change of the source or of the versions starts new keys;
removing the folder is always safe.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import importlib.util
import io
import os
import pickle
import tempfile
import threading
import types
from pathlib import Path
from typing import Any, Callable

import equinox as eqx
import jax

from . import compileopts, exportkey, kernel

__all__ = ["enable", "filter_jit", "folder"]

_FOLDER: Path | None = None
_LOCK = threading.RLock()  # re-entrant: an exported function may call another one while it is exported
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


def enable(path: str | os.PathLike | None) -> Path | None:
    """Keep exported programs in ``path`` (created if needed, mode 0700); ``None`` turns it off.

    Returns the folder, or ``None`` when off or when the folder cannot be created (the wrapped
    functions then behave as ``equinox.filter_jit``).
    """
    global _FOLDER
    if path is None:
        _FOLDER = None
        return None
    p = Path(path)
    try:
        p.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError:
        _FOLDER = None
        return None
    _FOLDER = p
    return p


def folder() -> Path | None:
    """The folder set by :func:`enable`, or ``None``."""
    return _FOLDER


# --- files ---------------------------------------------------------------------------------

_PLAIN = (type(None), bool, int, float, complex, str, bytes, tuple, list, dict, set, frozenset, type)


class _Pickler(pickle.Pickler):
    """Pickles module-level instances (equinox's ``Missing``, lineax tags) by name, so that loading
    gives the same object back: tree nodes compare their auxiliary data by identity."""

    def persistent_id(self, obj):
        if isinstance(obj, _PLAIN) or callable(obj):
            return None
        return exportkey.singleton(obj)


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


# --- the wrapper ---------------------------------------------------------------------------


@dataclasses.dataclass
class _Program:
    call: tuple[Callable, Callable]  # jax.jit(Exported.call) with and without COMPILER_OPTIONS: array leaves in, the output's out
    out_tree: Any
    out_static: tuple  # the output leaves: None where an array goes, else (value,)
    checked: bool = False  # a first call worked

    def __call__(self, dyn: list):
        arrays = iter(self.call[0 if compileopts.is_applied() else 1](*dyn))
        leaves = [next(arrays) if s is None else s[0] for s in self.out_static]
        out = jax.tree.unflatten(self.out_tree, leaves)
        self.checked = True
        return out


class _ExportedJit:
    def __init__(self, fn: Callable):
        self._fn = fn
        self._jit = compileopts.filter_jit(fn)
        self._name = f"{fn.__module__}:{fn.__qualname__}"
        self._programs: dict[str, _Program | None] = {}
        functools.update_wrapper(self, fn)

    def __get__(self, instance, owner=None):  # as a method: the instance is the first argument, as in equinox
        return self if instance is None else functools.partial(self, instance)

    def __call__(self, *args, **kwargs):
        root = _FOLDER
        if root is None or jax.config.jax_disable_jit or jax.device_count() != 1 or jax.default_backend() != "cpu":
            return self._jit(*args, **kwargs)
        leaves, treedef = jax.tree.flatten((args, kwargs))
        if compileopts.in_transformation() or any(isinstance(x, jax.core.Tracer) for x in leaves):  # inside another transformation
            return self._jit(*args, **kwargs)
        try:
            for x in leaves:
                if not eqx.is_array(x):
                    hash(x)
        except TypeError:  # equinox refuses unhashable static arguments: let it say so
            return self._jit(*args, **kwargs)
        key = exportkey.key(self._name, treedef, leaves)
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
            if program.checked:
                raise
            # The first call of a loaded or exported program failed (a call JAX's export rules
            # reject): this key runs uncached from now on; a genuine error is raised again below.
            with _LOCK:
                self._programs[key] = None
            return self._jit(*args, **kwargs)

    def _load(self, root: Path, key: str) -> _Program | None:
        """The stored program; ``None`` for a miss or a key recorded as not exportable."""
        if (root / f"{key}.none").exists():
            return None
        try:
            digest, out_tree, out_static = _loads((root / f"{key}.out").read_bytes())
            blob = (root / f"{key}.jaxexport").read_bytes()
            if hashlib.sha256(blob).hexdigest() != digest:
                return None
            exp = jax.export.deserialize(bytearray(blob))
        except Exception:  # missing, half-written by an older run, from another format, damaged: a miss
            return None
        if exp.nr_devices != 1:
            return None
        return _Program(self._jit_call(exp), out_tree, out_static)

    def _export(self, root: Path, key: str, treedef, leaves: list) -> _Program | None:
        if (root / f"{key}.none").exists():
            return None
        is_array = [eqx.is_array(x) for x in leaves]
        box: dict = {}

        def flat(*dyn):
            it = iter(dyn)
            full = [next(it) if a else x for x, a in zip(leaves, is_array, strict=True)]
            args, kwargs = jax.tree.unflatten(treedef, full)
            out_leaves, out_tree = jax.tree.flatten(self._fn(*args, **kwargs))
            box["out"] = (out_tree, tuple(None if eqx.is_array(v) else (v,) for v in out_leaves))
            box["weak"] = any(eqx.is_array(v) and getattr(v, "weak_type", False) for v in out_leaves)
            return [v for v in out_leaves if eqx.is_array(v)]

        flat.__name__ = flat.__qualname__ = self._fn.__name__  # JAX's logs and program names
        try:
            specs = [
                jax.ShapeDtypeStruct(x.shape, jax.dtypes.canonicalize_dtype(x.dtype), weak_type=bool(getattr(x, "weak_type", False)))
                for x, a in zip(leaves, is_array, strict=True)
                if a
            ]
            # diffenv's own kernel (diffenv.kernel): registered on import, in every process that loads the file.
            checks = [jax.export.DisabledSafetyCheck.custom_call(t) for t in (*_LAPACK, *kernel.ALL_TARGETS)]
            exp = jax.export.export(jax.jit(flat), disabled_checks=checks)(*specs)
        except Exception:  # not exportable (a host callback, an unknown custom call) or an error in the function
            if "out" in box:  # traced to the end: the program itself cannot be exported; remember it
                self._mark(root, key)
            return None  # a genuine error is raised again by equinox.filter_jit
        # Several devices (shard_map): JAX calls it only in that context. A weakly typed output
        # would come back strongly typed (and promote differently).
        if exp.nr_devices != 1 or box["weak"]:
            self._mark(root, key)
            return None
        try:
            blob = bytes(exp.serialize())
            meta = _dumps((hashlib.sha256(blob).hexdigest(), *box["out"]))
        except Exception:  # an output leaf that cannot be pickled
            self._mark(root, key)
            return None
        # Run what a later process will load (the round trip drops what the module carries beyond
        # its text, e.g. locations), so that both compile the same program and JAX's persistent
        # cache serves the later one.
        exp = jax.export.deserialize(bytearray(blob))
        try:
            _atomic_write(root / f"{key}.jaxexport", blob)
            _atomic_write(root / f"{key}.out", meta)
        except OSError:  # a read-only or full folder: this process still uses what it exported
            pass
        return _Program(self._jit_call(exp), *box["out"])

    @staticmethod
    def _mark(root: Path, key: str) -> None:
        """Record ``key`` as not exportable, so that later processes trace it once, not twice."""
        try:
            _atomic_write(root / f"{key}.none", b"")
        except OSError:
            pass

    def _jit_call(self, exp) -> tuple[Callable, Callable]:
        """``jax.jit(exp.call)`` with and without :data:`diffenv.compileopts.COMPILER_OPTIONS`,
        named ``NAME_exported`` after the function (JAX's logs, its cache's file names)."""

        def call(*dyn):
            return exp.call(*dyn)

        call.__name__ = call.__qualname__ = self._fn.__name__ + "_exported"
        return jax.jit(call, compiler_options=dict(compileopts.COMPILER_OPTIONS)), jax.jit(call)


def _cacheable(fn: Any) -> bool:
    """A module-level function without a closure, of a module in :data:`diffenv.exportkey.PACKAGES`."""
    in_packages = exportkey.top(fn.__module__ or "") in exportkey.PACKAGES if isinstance(fn, types.FunctionType) else False
    return in_packages and not fn.__closure__ and "<" not in fn.__qualname__


def filter_jit(fn: Callable) -> Callable:
    """``equinox.filter_jit(fn)``, whose programs are kept in :func:`folder` when one is set.

    Same calling convention as ``equinox.filter_jit``: array leaves of the arguments are traced,
    every other leaf is static, and non-array outputs come back as they were. Only a
    module-level function of the :data:`~diffenv.exportkey.PACKAGES` is cached (see the module docstring); anything
    else is returned as ``equinox.filter_jit(fn)``. Called inside another JAX transformation (a
    tracer among the arguments), under ``jax.disable_jit``, or with several devices, it is plain
    ``equinox.filter_jit``.
    """
    if not _cacheable(fn):
        return compileopts.filter_jit(fn)
    return _ExportedJit(fn)
