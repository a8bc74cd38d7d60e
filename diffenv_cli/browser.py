"""The headless-Chromium runner: WebGL2 pages of :mod:`diffenv.glsl` run, and their results read back.

:func:`run_page` opens a page made by :func:`diffenv.glsl.viewer_html` (or
:func:`~diffenv.glsl.compile_check_html`) in a fresh headless Chromium with SwiftShader's WebGL2,
dumps the DOM (``--dump-dom``) and returns the JSON the page wrote into
``<pre id="diffenv-result">`` (``canvas.toDataURL()`` per model in snapshot mode).
``diffenv view --snapshot`` and the GLSL parity tests use it. Chromium is found by
:func:`find_chromium` (``$DIFFENV_CHROMIUM``, else :data:`CHROMIUM_NAMES` on ``PATH``).
"""

from __future__ import annotations

import base64
import html
import json
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

__all__ = [
    "CHROMIUM_NAMES",
    "ChromiumError",
    "decode_png_data_url",
    "find_chromium",
    "require_chromium",
    "run_page",
    "screenshot",
    "snapshot_images",
]

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")
_RESULT = re.compile(r'<pre id="diffenv-result">(.*?)</pre>', re.S)


class ChromiumError(RuntimeError):
    """Chromium is missing, failed, or the page reported an error."""


def find_chromium() -> str | None:
    """The Chromium executable: ``$DIFFENV_CHROMIUM`` if set, else the first of CHROMIUM_NAMES on PATH."""
    env = os.environ.get("DIFFENV_CHROMIUM")
    if env:
        return env if (Path(env).is_file() or shutil.which(env)) else None
    for name in CHROMIUM_NAMES:
        p = shutil.which(name)
        if p:
            return p
    return None


def require_chromium() -> str:
    """The Chromium executable of :func:`find_chromium`.

    Raises:
        ChromiumError: none is found; the one-line message says where it looked and how to install one.
    """
    exe = find_chromium()
    if exe is None:
        env = os.environ.get("DIFFENV_CHROMIUM")
        names = ", ".join(CHROMIUM_NAMES)
        looked = f"$DIFFENV_CHROMIUM={env} is not a program" if env else f"looked for {names} on PATH and $DIFFENV_CHROMIUM"
        raise ChromiumError(f"Chromium not found ({looked}); install it, e.g. apt-get install chromium")
    return exe


def _chromium_args(exe, user_dir):
    return [
        exe,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--disable-background-networking",
        "--no-first-run",
        "--disable-component-update",
        "--disable-sync",
        "--disable-extensions",
        "--disable-dev-shm-usage",
        "--force-color-profile=srgb",
        "--force-device-scale-factor=1",
        "--allow-file-access-from-files",
        f"--user-data-dir={user_dir}",
    ]


def _run(args: list[str], exe: str, timeout: float) -> subprocess.CompletedProcess:
    """Run Chromium; a time-out or a failure to start is a :class:`ChromiumError`."""
    try:
        return subprocess.run(args, capture_output=True, timeout=timeout, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        raise ChromiumError(f"Chromium did not finish within {timeout:g} s") from None
    except OSError as e:
        raise ChromiumError(f"cannot run {exe} ({e})") from None


def run_page(page_html: str, *, timeout: float = 120.0, budget_ms: int = 60000) -> dict:
    """Open ``page_html`` in a fresh headless Chromium and return the JSON the page reported.

    The virtual-time budget lets the page's asynchronous image decoding and rendering finish
    before the DOM is dumped (virtual time runs ahead when nothing is pending, so it costs no
    wall time).

    Raises:
        ChromiumError: no Chromium, it failed or timed out, or the page reported an error.
    """
    exe = require_chromium()
    with tempfile.TemporaryDirectory(prefix="diffenv-chromium-") as tmp:
        page = Path(tmp) / "page.html"
        page.write_text(page_html, encoding="utf-8")
        args = _chromium_args(exe, Path(tmp) / "profile") + [f"--virtual-time-budget={int(budget_ms)}", "--dump-dom", page.as_uri()]
        proc = _run(args, exe, timeout)
    out = proc.stdout.decode("utf-8", "replace")
    m = _RESULT.search(out)
    if m is None:
        err = proc.stderr.decode("utf-8", "replace").strip().splitlines()
        raise ChromiumError(f"Chromium exited with {proc.returncode} and no page result" + (f" ({err[-1][:300]})" if err else ""))
    text = html.unescape(m.group(1))
    if text.strip() == "pending":
        raise ChromiumError("the page did not finish rendering (is WebGL2 available in this Chromium?)")
    try:
        res = json.loads(text)
    except json.JSONDecodeError:
        raise ChromiumError(f"unreadable page result: {text[:200]!r}") from None
    if res.get("status") != "ok":
        raise ChromiumError(f"the page reported: {res.get('error', res)}")
    return res


def decode_png_data_url(url: str):
    """A ``data:image/png;base64,...`` URL as a ``uint8 (H, W, C)`` array."""
    import imageio.v3 as iio

    head, _, data = url.partition(",")
    if not head.startswith("data:image/png;base64"):
        raise ChromiumError(f"not a PNG data URL: {head[:40]!r}")
    return iio.imread(base64.b64decode(data), extension=".png")


def snapshot_images(page_html: str, *, timeout: float = 120.0) -> dict:
    """Run a snapshot page (``viewer_html(..., snapshot=[...])``): ``{model: uint8 (H, W, 3)}``."""
    res = run_page(page_html, timeout=timeout)
    return {m: decode_png_data_url(u)[..., :3] for m, u in res.get("images", {}).items()}


def screenshot(page_html: str, out_png: str | os.PathLike, *, window=(1000, 700), timeout: float = 120.0) -> None:
    """A screenshot of the whole (interactive) page, panel included, written to ``out_png`` (overwritten).

    Raises:
        ChromiumError: no Chromium, it failed or timed out, or it wrote no screenshot.
    """
    exe = require_chromium()
    with tempfile.TemporaryDirectory(prefix="diffenv-chromium-") as tmp:
        page = Path(tmp) / "page.html"
        page.write_text(page_html, encoding="utf-8")
        shot = Path(tmp) / "shot.png"
        args = _chromium_args(exe, Path(tmp) / "profile") + [
            "--hide-scrollbars",
            f"--window-size={int(window[0])},{int(window[1])}",
            "--virtual-time-budget=60000",
            f"--screenshot={shot}",
            page.as_uri(),
        ]
        proc = _run(args, exe, timeout)
        if not shot.is_file():
            raise ChromiumError(f"Chromium exited with {proc.returncode} and wrote no screenshot")
        from diffenv.images import write_bytes_atomic

        write_bytes_atomic(out_png, shot.read_bytes(), force=True)  # whole or not at all
