"""GLSL text from numbers: float, vector and typed literals, the version headers, material declarations.

Two dialects are written: ``"glsl300es"`` (GLSL ES 3.00: WebGL2, GLES 3) and ``"glsl330"``
(GLSL 3.30 core: desktop GL). Material values are written in: in 3.30 as uniform initializers
(``uniform float eta_ratio = 0.66;``), in ES 3.00 (which forbids uniform initializers) as
constants, switched to plain uniforms by ``#define DIFFENV_UNIFORMS`` after the ``#version`` line.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError

__all__ = ["VERSIONS", "declarations", "dialect_name", "float_literal", "header", "literal", "vec3_literal"]

VERSIONS = ("glsl300es", "glsl330")


def float_literal(x) -> str:
    """A GLSL float literal of ``x``: always with a decimal point, 9 significant digits (float32 round-trips).

    ``2 -> "2.0"``, ``-1e-7 -> "-1.0e-7"``, ``1.5e12 -> "1.5e12"``. Raises :class:`InputError` for
    a non-finite value (GLSL has no literal for it).
    """
    x = float(x)
    if not math.isfinite(x):
        raise InputError(f"cannot write a non-finite value ({x}) into a shader")
    s = f"{x:.9g}"
    if "e" in s:
        mant, exp = s.split("e")
        if "." not in mant:
            mant += ".0"
        return f"{mant}e{int(exp)}"
    return s if "." in s else s + ".0"


def vec3_literal(v) -> str:
    """``vec3(x, y, z)`` of a 3-vector (a scalar is repeated in all three components)."""
    v = np.broadcast_to(np.asarray(v, dtype=np.float64), (3,))
    return f"vec3({float_literal(v[0])}, {float_literal(v[1])}, {float_literal(v[2])})"


def literal(kind: str, value) -> str:
    """A literal of GLSL type ``kind`` (``float``, ``vec3``, ``int``, ``bool``)."""
    if kind == "float":
        return float_literal(value)
    if kind == "vec3":
        return vec3_literal(value)
    if kind == "int":
        return str(int(value))
    if kind == "bool":
        return "true" if value else "false"
    raise AssertionError(kind)


def header(version: str, stage: str) -> str:
    """The ``#version`` line (and ES precisions) for ``stage`` ``"vert"`` or ``"frag"``; ``ValueError`` for another version."""
    if version == "glsl300es":
        head = "#version 300 es\n"
        if stage == "frag":
            head += "precision highp float;\nprecision highp int;\nprecision highp samplerCube;\n"
        else:
            head += "precision highp float;\n"
        return head
    if version == "glsl330":
        return "#version 330 core\n"
    raise ValueError(f"version must be one of {VERSIONS}, got {version!r}")


def dialect_name(version: str) -> str:
    """The dialect as written in the programs' title comments."""
    return "GLSL ES 3.00" if version == "glsl300es" else "GLSL 3.30"


def declarations(version: str, decls, *, uniforms: bool = False) -> str:
    """Material declarations ``(type, name, value, comment)`` with the values written in (see the module docstring).

    ``uniforms=True`` (the viewer) makes ES 3.00 declare plain uniforms (the page sets them). No
    declarations give ``""``; otherwise the text ends with a newline.
    """
    if not decls:
        return ""
    width = max(len(f"{t} {n}") for t, n, _, _ in decls)

    def line(prefix, t, n, v, c, init):
        body = f"{prefix}{t} {n}" + (f" = {literal(t, v)}" if init else "") + ";"
        return f"{body:<{width + 30}} // {c}" if c else body

    if version == "glsl330":
        return "\n".join(line("uniform ", t, n, v, c, True) for t, n, v, c in decls) + "\n"
    uni = "\n".join(line("uniform ", t, n, v, "", False) for t, n, v, c in decls)
    const = "\n".join(line("const ", t, n, v, c, True) for t, n, v, c in decls)
    if uniforms:
        return uni + "\n"
    return (
        "// The fitted values are written in as constants (GLSL ES forbids uniform initializers);\n"
        "// add `#define DIFFENV_UNIFORMS` after the #version line to make them uniforms instead.\n"
        f"#ifdef DIFFENV_UNIFORMS\n{uni}\n#else\n{const}\n#endif\n"
    )
