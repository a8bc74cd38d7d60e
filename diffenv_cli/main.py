"""The ``diffenv`` entry point: the argument parser and the one-line error handling.

The subcommands are the modules of :data:`SUBCOMMANDS`, each with a ``register(subparsers)``
function that adds its parser and sets ``func`` (the command, ``args -> exit status``). They
import JAX and the libraries only inside their command functions, so that ``diffenv --help``
and ``diffenv SUBCOMMAND --help`` stay fast.

Every error is one line on stderr, never a traceback: usage errors (exit 2) through
:class:`OneLineParser`, bad input and file-system refusals (exit 2), other failures of the
operating system such as a full disk, and running out of memory (exit 1), and an interrupt
(exit 130). Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from typing import NoReturn

__all__ = ["SUBCOMMANDS", "OneLineParser", "build_parser", "main"]

# In the order ``diffenv --help`` lists them. Every module must import: a missing or broken one
# is an error of the installation, not a subcommand to leave out quietly.
SUBCOMMANDS = ("diffenv_cli.render", "diffenv_cli.fit", "diffenv_cli.glsl", "diffenv_cli.bench")

# argparse words its messages "argument -o/--output: ..."; the option alone reads better.
_ARGUMENT_PREFIX = re.compile(r"^argument ([^:]+): ")


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line: ``PROG: error: MESSAGE (see PROG --help)``.

    argparse prints the usage and then the error (two lines or more); the project prints every
    error on one line. ``--help`` is unchanged. Exits with status 2, as argparse does.
    """

    def error(self, message: str) -> NoReturn:
        msg = " ".join(_ARGUMENT_PREFIX.sub(r"\1: ", message).split())  # one line, whatever argparse put in it
        self.exit(2, f"{self.prog}: error: {msg} (see {self.prog} --help)\n")


def build_parser() -> OneLineParser:
    """The parser with every subcommand of :data:`SUBCOMMANDS` (all of them :class:`OneLineParser`).

    Its ``subcommands`` attribute maps each subcommand's name to its parser.

    Raises:
        ImportError: a subcommand module is missing or fails to import (propagated as is).
    """
    p = OneLineParser(prog="diffenv", description="Differentiable environment-map rendering and material fitting.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    for name in SUBCOMMANDS:
        importlib.import_module(name).register(sub)
    for sp in sub.choices.values():
        sp.add_argument(
            "--no-cache",
            action="store_true",
            help="do not use the persistent compilation cache (also: DIFFENV_NO_CACHE=1; folder: DIFFENV_CACHE_DIR)",
        )
    p.subcommands = dict(sub.choices)  # name -> its parser (main reports unknown options through it)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point. Every error is one line on stderr (no traceback); returns the exit status.

    0 on success; 2 on bad input (``diffenv.InputError``, an output that exists without
    ``--force``, a missing file or folder, a folder where a file belongs or the reverse, no
    permission); 1 when the operating system fails otherwise (e.g. no space left on the disk)
    or the memory runs out (host or device); 130 when interrupted (Ctrl-C: ``diffenv CMD:
    interrupted``; outputs are written atomically, so none is left half-written). Usage errors
    exit 2 through :class:`OneLineParser` (``SystemExit``); ``--help`` exits 0 the same way.
    """
    command = "diffenv"
    try:
        parser = build_parser()
        args, extra = parser.parse_known_args(argv)
        command = f"diffenv {args.command}"
        if extra:
            # Reported by the subcommand's parser, whose --help lists the options that do exist.
            parser.subcommands[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
        from .cache import enable

        enable(no_cache=args.no_cache)
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"{command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        status = _status(e)
        if status is None:
            raise
        print(f"{command}: error: {_message(e)}", file=sys.stderr)
        return status


# The file-system refusals that are the user's input (exit 2), not a failure of the machine (exit 1).
_INPUT_OS_ERRORS = (FileExistsError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError)


def _out_of_memory(e: BaseException) -> bool:
    """Whether ``e`` is the host or an accelerator running out of memory (a fault of the size asked for)."""
    if isinstance(e, MemoryError):
        return True
    jax_errors = sys.modules.get("jax.errors")  # only once JAX is imported can one of its errors arise
    return jax_errors is not None and isinstance(e, jax_errors.JaxRuntimeError) and "RESOURCE_EXHAUSTED" in str(e)


def _status(e: BaseException) -> int | None:
    """The exit status for ``e``, or ``None`` for a bug (re-raised, with its traceback)."""
    # Looked up, not imported: an interrupt or failure during `import diffenv` leaves a half-built
    # module, and importing it again here would raise from inside the error handler.
    input_error = getattr(sys.modules.get("diffenv.errors"), "InputError", None)
    if isinstance(e, _INPUT_OS_ERRORS) or (input_error is not None and isinstance(e, input_error)):
        return 2
    if isinstance(e, OSError) or _out_of_memory(e):
        return 1
    return None


def _message(e: BaseException) -> str:
    """``e`` as one line (messages are written as one line; this guards against one that is not)."""
    if _out_of_memory(e):
        where = "the host" if isinstance(e, MemoryError) else "the device"
        return f"out of memory on {where}: try a smaller --size, --spp or cube map"
    return " ".join(str(e).split()) or type(e).__name__


if __name__ == "__main__":
    sys.exit(main())
