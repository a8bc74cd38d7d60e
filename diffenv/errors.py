"""The one exception type for bad user input (files, fields, values)."""

from __future__ import annotations

__all__ = ["InputError"]


class InputError(ValueError):
    """Bad user input: a file that cannot be read, a field with the wrong type or value.

    The message is one line naming the file (when there is one), the field and what was expected.
    It subclasses ``ValueError`` so callers that catch ``ValueError`` also catch it.
    """

    def __init__(self, message: str, *, path: object | None = None, field: str | None = None):
        parts = [str(p) for p in (path, field) if p is not None]
        super().__init__(": ".join(parts + [message]))
        self.message = message  # without the path and field (for callers that re-label them)
        self.path = path
        self.field = field
