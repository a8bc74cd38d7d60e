"""Typed access to parsed JSON objects: one-line errors naming the file and the field, strict file reading.

:class:`FieldReader` wraps one JSON object of a file and reads its fields by kind (``number``,
``point``, ``size``, ``file``, ...), raising :class:`~diffenv.InputError` as ``file: field: what
was expected, got <the value as written in JSON>``. :func:`read_json` parses a file, rejecting
a key given twice in one object. Ranges come from :mod:`diffenv.limits`.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from .errors import InputError
from .limits import check_coords, check_size

__all__ = ["FieldReader", "is_json_number", "json_kind", "read_json", "relabelled", "show_json"]

_NUMBER = (int, float)


def show_json(v) -> str:
    """A JSON value as the user wrote it (``[0, 1]``, ``true``, ``"0.6"``), shortened to one short line."""
    try:
        text = json.dumps(v)
    except (TypeError, ValueError):
        text = type(v).__name__
    return text if len(text) <= 60 else text[:57] + "..."


def is_json_number(x) -> bool:
    """A JSON number (``true`` and ``false`` are not numbers, though Python's bool is an int)."""
    return isinstance(x, _NUMBER) and not isinstance(x, bool)


class FieldReader:
    """Typed access to the JSON object ``obj`` of file ``path``, whose fields are named ``prefix.<name>``."""

    def __init__(self, obj, path, prefix):
        self.path, self.prefix = path, prefix
        if not isinstance(obj, dict):
            raise InputError(f"expected an object, got {json_kind(obj)}", path=path, field=prefix or "(top level)")
        self.obj = obj

    def field(self, name):
        return f"{self.prefix}.{name}" if self.prefix else name

    def check_keys(self, allowed):
        unknown = sorted(set(self.obj) - set(allowed))
        if unknown:
            raise InputError(f"unknown field(s) {unknown}; allowed: {sorted(allowed)}", path=self.path, field=self.prefix or "(top level)")

    def err(self, name, msg):
        return InputError(msg, path=self.path, field=self.field(name))

    def get(self, name, kind, default=dataclasses.MISSING, *, nullable=False):
        """The field ``name`` checked as ``kind``; ``default`` where absent (required without one).

        Kinds: ``number`` (finite), ``size`` (in [1e-6, 1e6]), ``int``, ``vec3`` (3 finite
        numbers), ``point`` (also ``|x| <= 1e6``), ``direction`` (a bounded point, not zero),
        ``color`` (3 numbers >= 0), ``str``, ``bool``, ``path`` (relative to the file),
        ``file`` / ``folder`` (a path that must exist as one), ``object`` (a nested
        :class:`FieldReader`) and ``list``. ``null`` gives ``None`` only where ``nullable`` (as
        docs/scene.schema.json allows it); NaN and Infinity literals are not finite numbers.
        """
        if name not in self.obj:
            if default is dataclasses.MISSING:
                raise self.err(name, "missing required field")
            return default
        v = self.obj[name]
        if v is None and nullable:
            return None
        if kind in ("number", "size"):
            if not is_json_number(v) or not np.isfinite(v):
                raise self.err(name, f"expected a finite number, got {show_json(v)}")
            if kind == "size":
                check_size(v, self.field(name), path=self.path)
            return float(v)
        if kind == "int":
            if not isinstance(v, int) or isinstance(v, bool):
                raise self.err(name, f"expected an integer, got {show_json(v)}")
            return v
        if kind in ("vec3", "point", "direction", "color"):
            if not (isinstance(v, list) and len(v) == 3 and all(is_json_number(x) and np.isfinite(x) for x in v)):
                raise self.err(name, f"expected a list of 3 finite numbers, got {show_json(v)}")
            if kind in ("point", "direction"):
                check_coords(v, self.field(name), path=self.path)
            if kind == "direction" and not any(v):
                raise self.err(name, "expected a direction, got the zero vector [0, 0, 0]")
            if kind == "color" and min(v) < 0:
                raise self.err(name, f"expected 3 numbers >= 0, got {show_json(v)}")
            return [float(x) for x in v]
        if kind == "str":
            if not isinstance(v, str):
                raise self.err(name, f"expected a string, got {show_json(v)}")
            return v
        if kind == "bool":
            if not isinstance(v, bool):
                raise self.err(name, f"expected true or false, got {show_json(v)}")
            return v
        if kind in ("path", "file", "folder"):
            if not isinstance(v, str) or not v:
                raise self.err(name, f"expected a file path string, got {show_json(v)}")
            p = (Path(self.path).parent / v) if self.path is not None else Path(v)
            # "file" and "folder" must exist now (read at once); a "path" may be checked later.
            if kind == "file" and not p.is_file():
                raise self.err(name, f"is a folder, not a file: {p}" if p.is_dir() else f"file not found: {p}")
            if kind == "folder" and not p.is_dir():
                raise self.err(name, f"is a file, not a folder: {p}" if p.exists() else f"folder not found: {p}")
            return p
        if kind == "object":
            return FieldReader(v, self.path, self.field(name))
        if kind == "list":
            if not isinstance(v, list):
                raise self.err(name, f"expected a list, got {json_kind(v)}")
            return v
        raise AssertionError(kind)


def json_kind(v) -> str:
    """The JSON type of a value, as a user knows it."""
    if v is None:
        return "null"
    names = {bool: "true/false", int: "a number", float: "a number", str: "a string", list: "a list", dict: "an object"}
    return names.get(type(v), type(v).__name__)


def relabelled(fn, path, renames: dict[str, str]):
    """Call ``fn``; an :class:`InputError` that names no file is re-raised naming ``path``, with its
    field renamed to the scene file's (``camera.up`` -> ``cameras[1].up``, ``sphere.radius`` ->
    ``geometry.radius``). ``renames`` maps a field or a field prefix (before a dot) to its new name.
    Errors that already name a file (an image, a mesh) are about that file and pass unchanged.
    """
    try:
        return fn()
    except InputError as e:
        if e.path is not None:
            raise
        field = e.field
        message = e.message
        for old, new in renames.items():
            if field is not None and (field == old or field.startswith(old + ".")):
                field = new + field[len(old) :]
                break
        raise InputError(message, path=path, field=field) from None


def _unique_keys(pairs):
    """``object_pairs_hook`` for :func:`json.loads`: a key given twice in one object is an error, not silently the last."""
    seen = {}
    for k, v in pairs:
        if k in seen:
            raise _DuplicateKey(k)
        seen[k] = v
    return seen


class _DuplicateKey(ValueError):
    pass


def read_json(path: str | os.PathLike, what: str = "file"):
    """Parse a JSON file; a missing file, invalid JSON or a key given twice is an :class:`InputError` naming the file."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"is a folder, not a {what}", path=path)
    if not path.is_file():
        raise InputError(f"{what} not found", path=path)
    try:
        text = path.read_text(encoding="utf-8")
        if not text.strip():
            raise InputError(f"is empty (expected a {what}: a JSON object)", path=path)
        return json.loads(text, object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as e:
        raise InputError(f"invalid JSON at line {e.lineno} column {e.colno}: {e.msg}", path=path) from None
    except _DuplicateKey as e:
        raise InputError(f"invalid JSON: the key {show_json(e.args[0])} appears twice in one object", path=path) from None
    except UnicodeDecodeError:
        raise InputError(f"not a text file (not UTF-8): cannot be a {what}", path=path) from None
    except OSError as e:
        raise InputError(f"cannot read ({e.strerror or e})", path=path) from None
    except RecursionError:
        raise InputError("invalid JSON: nested too deeply", path=path) from None
