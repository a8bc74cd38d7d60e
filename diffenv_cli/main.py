"""The ``diffenv`` entry point: the argument parser and the one-line error handling.

The subcommands are the modules of :data:`SUBCOMMANDS`, each with a ``register(subparsers)``
function that adds its parser and sets ``func`` (the command, ``args -> exit status``). They
import JAX and the libraries only inside their command functions, so that ``diffenv --help``
and ``diffenv SUBCOMMAND --help`` stay fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

__all__ = ["SUBCOMMANDS", "build_parser", "main"]

# In the order ``diffenv --help`` lists them. Every module must import: a missing or broken one
# is an error of the installation, not a subcommand to leave out quietly.
SUBCOMMANDS = ("diffenv_cli.render", "diffenv_cli.fit", "diffenv_cli.glsl", "diffenv_cli.bench")


def build_parser() -> argparse.ArgumentParser:
    """The parser with every subcommand of :data:`SUBCOMMANDS`.

    Raises:
        ImportError: a subcommand module is missing or fails to import (propagated as is).
    """
    p = argparse.ArgumentParser(prog="diffenv", description="Differentiable environment-map rendering and material fitting.")
    sub = p.add_subparsers(dest="command", required=True)
    for name in SUBCOMMANDS:
        importlib.import_module(name).register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point. Exits non-zero with a one-line message (no traceback) on bad input.

    Returns the command's exit status: 0 on success, 2 on bad input (``diffenv.InputError``, an
    output that exists without ``--force``, a missing file or folder, no permission), 130 when
    interrupted. Usage errors exit 2 through argparse (``SystemExit``).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    from diffenv import InputError

    try:
        return int(args.func(args) or 0)
    except (InputError, FileExistsError, FileNotFoundError, NotADirectoryError, PermissionError) as e:
        print(f"diffenv {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"diffenv {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
