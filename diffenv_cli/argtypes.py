"""Typed argparse values shared by the CLI subcommands (each raises ``argparse.ArgumentTypeError``)."""

from __future__ import annotations

import argparse

__all__ = ["name_value", "positive_int", "size_arg"]


def size_arg(text: str) -> tuple[int, int]:
    """``"WIDTHxHEIGHT"`` (case-insensitive ``x``) as ``(width, height)``, both >= 1."""
    try:
        w, h = text.lower().split("x")
        w, h = int(w), int(h)
        if w < 1 or h < 1:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT with positive integers, got {text!r}") from None
    return w, h


def positive_int(text: str) -> int:
    """An integer >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def name_value(text: str) -> tuple[str, object]:
    """``"NAME=V"`` or ``"NAME=V1,V2,..."`` as ``(name, float)`` or ``(name, [floats])``."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE (e.g. eta=0.66,0.67,0.68), got {text!r}")
    name, value = text.split("=", 1)
    try:
        vals = [float(v) for v in value.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers after '{name}=', got {value!r}") from None
    return name.strip(), vals[0] if len(vals) == 1 else vals
