"""The README's fit command as a user meets it: a whole process, cold and warm compilation cache.

    python benchmarks/cli_latency.py [--repeats 3] [--dataset data/synthetic/sphere_dispersion]

Runs ``diffenv fit DATASET --force --out TMP`` (the set-up command's fit, through the installed
``diffenv`` script of this interpreter's environment) in fresh processes, timed from launch to
exit: "cold" with an empty persistent compilation cache (a new ``DIFFENV_CACHE_DIR`` per run),
"warm" with the cache the previous cold run filled, and "no cache" (``--no-cache``). Also times
``python -c "import diffenv, fitting.solve, diffenv_cli.fit"`` (what every command imports) and
an empty interpreter. Rounds are interleaved (cold, warm, no cache, imports, ...) so that
background load hits every row alike; prints medians and spreads (max - min) as a markdown table,
with the issue-13 targets (warm <= 4 s, cold <= 8 s). Take it with nothing else running.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from diffenv_cli.harness.tables import markdown_table

ROOT = Path(__file__).resolve().parents[1]


def timed(cmd: list[str], env: dict) -> float:
    """Seconds from launch to exit of ``cmd``; exits with its output when it fails."""
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
    dt = time.perf_counter() - t0
    if out.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({out.returncode}):\n{out.stderr[-2000:]}")
    return dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="rounds (each: cold, warm, no cache, imports)")
    ap.add_argument("--dataset", default="data/synthetic/sphere_dispersion", help="a fit folder (relative to the repository)")
    args = ap.parse_args()
    exe = shutil.which("diffenv", path=str(Path(sys.executable).parent))
    if exe is None:
        sys.exit(f"no `diffenv` command beside {sys.executable}: pip install -e . in this environment first")
    # The command's own settings only: no cache, cache folder or JAX/XLA options from this shell.
    dropped = ("DIFFENV_CACHE_DIR", "DIFFENV_NO_CACHE")
    base = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_")) and k not in dropped}
    rows: dict[str, list[float]] = {k: [] for k in ("cold", "warm", "no cache", "imports", "python")}
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "out")
        fit = [exe, "fit", args.dataset, "--force", "--out", out]
        for i in range(args.repeats):
            cache = str(Path(tmp) / f"cache{i}")
            env = {**base, "DIFFENV_CACHE_DIR": cache}
            rows["cold"].append(timed(fit, env))
            rows["warm"].append(timed(fit, env))
            rows["no cache"].append(timed([*fit, "--no-cache"], base))
            rows["imports"].append(timed([sys.executable, "-c", "import diffenv, fitting.solve, diffenv_cli.fit"], base))
            rows["python"].append(timed([sys.executable, "-c", "pass"], base))
            print(f"round {i + 1}/{args.repeats} done", file=sys.stderr, flush=True)
    targets = {"cold": 8.0, "warm": 4.0}
    body = []
    for name, ts in rows.items():
        med = statistics.median(ts)
        bar = targets.get(name)
        met = "-" if bar is None else ("yes" if med <= bar else "no")
        body.append([name, f"{med:.2f}", f"{max(ts) - min(ts):.2f}", "-" if bar is None else f"<= {bar:g}", met])
    print(f"`diffenv fit {args.dataset} --force` ({exe}), whole process, {args.repeats} rounds, {os.cpu_count()} CPU cores\n")
    print(markdown_table(["run", "median s", "spread s", "target", "met"], body))


if __name__ == "__main__":
    main()
