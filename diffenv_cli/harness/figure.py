"""The speed/accuracy figure of the sweeps: error against steady time, log-log, with the Pareto front."""

from __future__ import annotations

import io

from diffenv import InputError

from .tables import pareto_front

__all__ = ["plot"]


def _panel(ax, rows, ekey, title, ylabel):
    times = [1e3 * r["median_s"] for r in rows]
    # log axes: an exact 0 error is drawn at 1e-16 (below any float64 round-off a render can reach)
    errs = [float("nan") if r[ekey] is None else max(r[ekey], 1e-16) for r in rows]
    knobs = list(dict.fromkeys(r["knob"] for r in rows))
    cmap = __import__("matplotlib").colormaps["tab10"]
    special = {"base": dict(s=60, color="k", marker="X"), "preset": dict(s=130, color="gold", marker="*", edgecolors="k", linewidths=0.6)}
    others = [k for k in knobs if k not in special]
    for knob in knobs:
        idx = [i for i, r in enumerate(rows) if r["knob"] == knob]
        k = others.index(knob) if knob in others else 0
        style = special.get(knob, dict(s=28, color=cmap(k % 10), marker="os^Dv"[k // 10 % 5]))
        ax.scatter([times[i] for i in idx], [errs[i] for i in idx], label=knob, zorder=3, **style)
    front = pareto_front(times, errs)
    ax.plot([times[i] for i in front], [errs[i] for i in front], "-", color="k", lw=1.0, zorder=2, label="Pareto front")
    ax.scatter([times[i] for i in front], [errs[i] for i in front], s=90, facecolors="none", edgecolors="k", zorder=4)
    on = set(front)
    for i, r in enumerate(rows):
        if r["knob"] in ("preset", "base") or i in on or ekey == "error":
            # presets above right, the base below right, so that the two rarely overlap
            dy, weight = {"preset": (5, "bold"), "base": (-10, "normal")}.get(r["knob"], (4, "normal"))
            ax.annotate(r["name"], (times[i], errs[i]), textcoords="offset points", xytext=(5, dy), fontsize=7, fontweight=weight)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ticker = __import__("matplotlib.ticker").ticker
    for axis in (ax.xaxis, ax.yaxis):  # plain numbers at 1, 2, 5 x 10^k; no crowded minor labels
        axis.set_major_locator(ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
        axis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
        axis.set_minor_formatter(ticker.NullFormatter())
    ax.set_xlabel("steady-state median time (ms)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=6, loc="best")


def plot(render_rows: list[dict] | None, fit_rows: list[dict] | None = None, title: str = "") -> bytes:
    """The speed/accuracy figure as PNG bytes (write them with ``diffenv.images.write_bytes_atomic``).

    Left: image RMSE against the steady median render time, log-log, every configuration coloured
    by its knob, the Pareto front marked and connected, presets and the base annotated. Right
    (when ``fit_rows`` are given): max relative parameter error against the steady fit time.

    Raises:
        InputError: matplotlib is not installed (``pip install 'diffenv[plot]'``), or no rows.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise InputError("plotting needs matplotlib: pip install 'diffenv[plot]'", field="--plot") from None
    panels = [
        (r, k, t, y)
        for r, k, t, y in (
            (render_rows, "rmse", "render: image error vs time", "image RMSE vs reference"),
            (fit_rows, "error", "fit: parameter error vs time", "max relative parameter error"),
        )
        if r
    ]
    if not panels:
        raise InputError("nothing to plot (no rows)", field="--plot")
    fig, axes = plt.subplots(1, len(panels), figsize=(6.4 * len(panels), 4.8), dpi=110, squeeze=False)
    for ax, (rows, ekey, t, ylabel) in zip(axes[0], panels, strict=True):
        _panel(ax, rows, ekey, t, ylabel)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
