"""The output folder of ``diffenv fit``: checked before the fit, written atomically, cleaned after a kill.

* :func:`check_out_folder`: before anything is loaded, the folder can be created and written in
  (a probe file), so that a bad ``--out`` fails at once rather than after the fit.
* :func:`write_staged`: the files are written into a temporary folder
  ``OUT/.fit-tmp-<pid>-XXXX`` and moved into place with ``os.replace``, ``result.json`` last, so a
  kill at any moment leaves the previous or the new valid ``result.json``; the temporary folder
  is removed whatever happens (except SIGKILL, which no process survives).
* :func:`remove_stale_tmp`: a temporary folder whose writer's pid is no longer alive is what a
  SIGKILL left; the next run on the folder removes it.
* :func:`sigterm_interrupts`: SIGTERM stops the fit as Ctrl-C does; :func:`signals_deferred`:
  SIGINT and SIGTERM during the write wait for it to finish (a second one abandons it).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

__all__ = ["TMP_PREFIX", "check_out_folder", "remove_stale_tmp", "sigterm_interrupts", "signals_deferred", "write_staged"]

# Temporary output folders (and probe files) are named TMP_PREFIX + "<pid>-..." (the writer's pid).
TMP_PREFIX = ".fit-tmp-"


def check_out_folder(out: Path) -> None:
    """Check that the output folder ``out`` can be written, before any work; leave nothing behind.

    ``out`` must not be a file, the folders missing on its path must be creatable, and a probe
    file must be creatable (and is removed) in it. The folders created for the probe are removed
    again (the write creates them for real). A probe, not ``os.access``: root passes ``os.access``
    whatever the permission bits, some file systems refuse what it allows (sysfs), and a probe is
    what the write will do.

    Raises :class:`diffenv.InputError` (field ``--out``) for a file in the way or another failure
    of the file system (a read-only one), ``PermissionError`` naming the folder when writing is
    not permitted.
    """
    from diffenv import InputError

    if out.exists() and not out.is_dir():
        raise InputError("is a file, expected the output folder", path=out, field="--out")
    missing, p = [], out
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    if not p.is_dir():
        raise InputError(f"cannot create the output folder: {p} is a file", path=out, field="--out")
    created = []
    try:
        for d in reversed(missing):
            d.mkdir()
            created.append(d)
        fd, probe = tempfile.mkstemp(prefix=f"{TMP_PREFIX}{os.getpid()}-probe-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except PermissionError:
        raise PermissionError(f"{out}: --out: cannot write in this folder (permission denied)") from None
    except OSError as e:
        raise InputError(f"cannot write in this folder ({e.strerror or type(e).__name__})", path=out, field="--out") from None
    finally:
        for d in reversed(created):
            with contextlib.suppress(OSError):
                d.rmdir()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def remove_stale_tmp(out: Path) -> list[Path]:
    """Remove the temporary folders (and probe files) in ``out`` whose writer, the pid in the
    name, is not alive.

    A run killed during its write (SIGKILL: no clean-up possible) leaves one; a live writer's
    is left alone. (Pids are of this machine: an output folder shared between machines could
    hold a live writer's folder whose pid is free here.) Returns the paths removed.
    """
    removed = []
    for p in sorted(out.glob(TMP_PREFIX + "*")) if out.is_dir() else []:
        pid = p.name[len(TMP_PREFIX) :].split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                with contextlib.suppress(OSError):
                    p.unlink()
            removed.append(p)
    return removed


@contextlib.contextmanager
def signals_deferred() -> Iterator[list[int]]:
    """SIGINT and SIGTERM wait until the block ends (yields the list of those received); a second
    one raises ``KeyboardInterrupt`` at once. Outside the main thread (no signal handlers): nothing."""
    got: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield got
        return

    def handler(signum, frame):
        if got:
            raise KeyboardInterrupt
        got.append(signum)
        print("diffenv fit: writing the result first (interrupt again to abandon it)", file=sys.stderr, flush=True)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield got
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """SIGTERM raises ``KeyboardInterrupt`` in the block (the fit stops as on Ctrl-C and keeps its
    best parameters); the previous handler afterwards. Outside the main thread: nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def write_staged(out: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` fills a new temporary folder in ``out``; its files are then moved into ``out``
    (``os.replace``), ``result.json`` last. The temporary folder is removed whatever happens."""
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{os.getpid()}-", dir=out))
    try:
        write(tmp)
        for f in sorted(tmp.iterdir(), key=lambda p: p.name == "result.json"):  # result.json last
            os.replace(f, out / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
