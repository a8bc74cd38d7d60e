"""Markdown tables and the Pareto front of the benchmarks' speed/accuracy rows."""

from __future__ import annotations

import math
from collections.abc import Sequence

__all__ = ["fmt", "format_table", "mark_front", "markdown_table", "pareto_front"]


def markdown_table(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    """A markdown table: ``| a | b |``, a ``|---|---|`` rule, one line per row (cells through ``str``).

    No padding and no escaping: cells must not hold ``|`` or newlines. No rows gives the header
    and the rule only.
    """
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def fmt(x, spec: str) -> str:
    """``format(x, spec)``, or ``"-"`` for ``None`` and non-finite floats (unknown values)."""
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def pareto_front(times, errors) -> list[int]:
    """Indices of the non-dominated points, minimising both ``times`` and ``errors``, by time.

    A point is dominated when another is no worse in both and better in one. Of points equal in
    both, only the first (lowest index) is kept; points with a non-finite (or ``None``) time or
    error are never on the front. The result is sorted by time, then error, then index.

    Raises:
        diffenv.InputError: ``times`` and ``errors`` differ in length.
    """
    t = [float("nan") if x is None else float(x) for x in times]
    e = [float("nan") if x is None else float(x) for x in errors]
    if len(t) != len(e):
        from diffenv import InputError  # here, not at the top: the tables need no JAX

        raise InputError(f"got {len(t)} times for {len(e)} errors", field="errors")
    ok = [i for i in range(len(t)) if math.isfinite(t[i]) and math.isfinite(e[i])]
    ok.sort(key=lambda i: (t[i], e[i], i))
    front, best = [], math.inf
    for i in ok:  # by time: a point is on the front when its error beats every faster point's
        if e[i] < best:
            front.append(i)
            best = e[i]
    return front


def mark_front(rows: list[dict], tkey: str, ekey: str) -> None:
    """Set ``row["front"]`` on every row: on the Pareto front of ``row[tkey]`` against ``row[ekey]``."""
    on = set(pareto_front([r[tkey] for r in rows], [r[ekey] for r in rows]))
    for i, r in enumerate(rows):
        r["front"] = i in on


def format_table(rows: list[dict]) -> str:
    """A markdown table of render-sweep rows (they have ``compile_s``) or fit-sweep rows.

    Render columns: config, knob, compile s, median ms, spread ms (min..max), ratio to base,
    peak MiB, RMSE, max err, front (``*`` on the Pareto front). Fit columns: config, knob, first s
    (with compile), steady s, spread s, ratio to base, param err, rmse, steps, front. Unknown
    values are ``-``; no rows gives ``"(no rows)"``.
    """
    if not rows:
        return "(no rows)"
    if "rmse" in rows[0] and "compile_s" in rows[0]:
        head = ["config", "knob", "compile s", "median ms", "spread ms", "ratio to base", "peak MiB", "RMSE", "max err", "front"]
        body = [
            [
                r["name"],
                r["knob"],
                fmt(r["compile_s"], ".2f"),
                fmt(1e3 * r["median_s"], ".2f"),
                f"{1e3 * r['min_s']:.2f}..{1e3 * r['max_s']:.2f}",
                fmt(r["ratio"], ".2f"),
                fmt(r["peak_mib"], ".1f"),
                fmt(r["rmse"], ".2e"),
                fmt(r["max_err"], ".2e"),
                "*" if r.get("front") else "",
            ]
            for r in rows
        ]
    else:
        head = ["config", "knob", "first s (compile)", "steady s", "spread s", "ratio to base", "param err", "rmse", "steps", "front"]
        body = [
            [
                r["name"],
                r["knob"],
                fmt(r["first_s"], ".2f"),
                fmt(r["median_s"], ".3f"),
                f"{r['min_s']:.3f}..{r['max_s']:.3f}",
                fmt(r["ratio"], ".2f"),
                fmt(r["error"], ".2e"),
                fmt(r["rmse"], ".2e"),
                str(r["steps"]),
                "*" if r.get("front") else "",
            ]
            for r in rows
        ]
    return markdown_table(head, body)
