"""The package's GLSL, HTML and JavaScript source files (``diffenv/glsl/src/``) and their placeholders.

A source file is valid GLSL, HTML or JavaScript as it stands apart from its ``@@NAME@@``
placeholders (upper-case names). :func:`fill` replaces them:

* a placeholder alone on its line stands for a block of lines: the value replaces the whole line
  (a newline is added if the value lacks one) and an empty value removes the line;
* elsewhere the value is inserted as it is.

Values are inserted in one pass, so a value that itself contains ``@@NAME@@`` (a user's file
name, say) is never substituted again.
"""

from __future__ import annotations

import functools
import importlib.resources
import re

__all__ = ["fill", "source"]

# Group 1: a placeholder alone on its line (with the line's newline); group 2: one inside a line.
_PLACEHOLDER = re.compile(r"(?m)^@@([A-Z][A-Z0-9_]*)@@\n|@@([A-Z][A-Z0-9_]*)@@")


@functools.cache
def source(name: str) -> str:
    """The text of ``src/<name>`` (UTF-8), read once per process; ``FileNotFoundError`` if absent."""
    return (importlib.resources.files("diffenv.glsl") / "src" / name).read_text(encoding="utf-8")


def fill(name: str, **values: str) -> str:
    """``src/<name>`` with every ``@@KEY@@`` replaced by ``values[KEY]`` (see the module docstring).

    Raises ``ValueError`` naming the file when a placeholder of the file has no value or a value
    has no placeholder: either is a mismatch between the code and the source file.
    """
    text = source(name)
    found = {a or b for a, b in _PLACEHOLDER.findall(text)}
    missing, unknown = sorted(found - values.keys()), sorted(values.keys() - found)
    if missing or unknown:
        raise ValueError(f"src/{name}: placeholders without a value {missing}, values without a placeholder {unknown}")

    def sub(m: re.Match) -> str:
        if m.group(1):
            block = values[m.group(1)]
            return block if not block or block.endswith("\n") else block + "\n"
        return values[m.group(2)]

    return _PLACEHOLDER.sub(sub, text)
