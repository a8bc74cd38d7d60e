"""Typed argparse values and input-file checks shared by the CLI subcommands.

The ``type=`` functions raise ``argparse.ArgumentTypeError`` with a message that says what was
expected and what was given; the parser (:class:`diffenv_cli.main.OneLineParser`) prefixes the
option, e.g. ``--size: expected WIDTHxHEIGHT with positive integers, got '0x5'``.
:func:`check_input_file` is the check a command makes on a file argument before reading it.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

__all__ = ["check_input_file", "name_list", "name_value", "nonnegative_int", "positive_float", "positive_int", "size_arg"]


def size_arg(text: str) -> tuple[int, int]:
    """``"WIDTHxHEIGHT"`` (case-insensitive ``x``) as ``(width, height)``, both >= 1.

    Upper limits are the camera's (:mod:`diffenv.camera`): the command reports them.
    """
    try:
        w, h = text.lower().split("x")
        w, h = int(w), int(h)
        if w < 1 or h < 1:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT with positive integers (e.g. 64x48), got {text!r}") from None
    return w, h


def _number(text: str, convert, ok, expected: str):
    """``convert(text)`` if it parses and ``ok`` holds, else the one-line ``expected ..., got ...`` error."""
    try:
        v = convert(text)
    except ValueError:
        v = None
    if v is None or not ok(v):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
    return v


def positive_int(text: str) -> int:
    """An integer >= 1."""
    return _number(text, int, lambda v: v >= 1, "a positive integer")


def nonnegative_int(text: str) -> int:
    """An integer >= 0 (an index such as ``--camera``)."""
    return _number(text, int, lambda v: v >= 0, "an index 0, 1, 2, ...")


def positive_float(text: str) -> float:
    """A finite number > 0 (e.g. a time-out in seconds)."""
    return _number(text, float, lambda v: math.isfinite(v) and v > 0, "a positive number")


def nonnegative_float(text: str) -> float:
    """A finite number >= 0 (e.g. a tolerance, where 0 turns it off)."""
    return _number(text, float, lambda v: math.isfinite(v) and v >= 0, "a number >= 0")


def name_value(text: str) -> tuple[str, object]:
    """``"NAME=V"`` or ``"NAME=V1,V2,..."`` as ``(name, float)`` or ``(name, [floats])``; the values are finite."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE (e.g. eta=0.66,0.67,0.68), got {text!r}")
    name, value = text.split("=", 1)
    name = name.strip()
    if not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with a name before '=', got {text!r}")
    try:
        vals = [float(v) for v in value.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers after '{name}=', got {value!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"expected finite numbers after '{name}=', got {value!r}")
    return name, vals[0] if len(vals) == 1 else vals


def name_list(text: str) -> list[str]:
    """``"a,b,c"`` as ``["a", "b", "c"]``: non-empty names, none repeated."""
    names = [n.strip() for n in text.split(",")]
    if not all(names):
        raise argparse.ArgumentTypeError(f"expected comma-separated names (e.g. eta,exposure), got {text!r}")
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"a name is repeated in {text!r}")
    return names


def check_input_file(path: str | os.PathLike, what: str = "file") -> Path:
    """``path`` as a ``Path`` if it is a non-empty file; the command calls it before reading the file.

    Raises:
        diffenv.InputError: ``path`` does not exist, is a folder, or is empty (message names ``path``
            and says that ``what``, e.g. ``"a scene JSON file"``, was expected).
    """
    from diffenv import InputError

    path = Path(path)
    if path.is_dir():
        raise InputError(f"is a folder, expected {what}", path=path)
    if not path.is_file():
        raise InputError(f"not found (expected {what})" if not os.path.lexists(path) else f"not a regular file, expected {what}", path=path)
    if path.stat().st_size == 0:
        raise InputError(f"empty file, expected {what}", path=path)
    return path
