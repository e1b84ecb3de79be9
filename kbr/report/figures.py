"""The report's figures, drawn with matplotlib into SVG (inlined in the page: static, readable without
JavaScript, a few tens of kB each) and PNG (for W&B and slides).

matplotlib, not plotly: a plotly page carries its 4.8 MB JavaScript library (plotly 7.2's plotly.min.js) inline to work offline and
shows nothing without JavaScript; matplotlib's SVG is plain markup. The cost is no hover values;
the numbers behind every figure are in the CSV files beside it.
"""
from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#7f7f7f",
           "#bcbd22", "#17becf"]
_RC = {"svg.fonttype": "none", "font.size": 8, "axes.titlesize": 9, "axes.spines.top": False,
       "axes.spines.right": False, "svg.hashsalt": "kbr-report"}   # fixed ids: the same sweep, the same file


def _figure(w: float, h: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), layout="constrained")


def _panel_grid(n: int, ncols: int, panel_w: float, panel_h: float):
    """A figure of ``n`` panels, ``ncols`` to a row; returns it and the ``n`` axes in order (the
    grid's spare axes are hidden)."""
    ncols = max(1, min(ncols, n))
    nrows = math.ceil(n / ncols)
    fig = _figure(panel_w * ncols, panel_h * nrows)
    axes = list(fig.subplots(nrows, ncols, squeeze=False).ravel())
    for ax in axes[n:]:
        ax.set_axis_off()
    return fig, axes[:n]


def save(fig, path_stem: Path) -> str:
    """Write ``<stem>.svg`` and ``<stem>.png``; returns the SVG markup (without the XML prolog)."""
    import matplotlib

    path_stem.parent.mkdir(parents=True, exist_ok=True)
    with matplotlib.rc_context(_RC):
        buf = io.StringIO()
        fig.savefig(buf, format="svg", metadata={"Date": None})
        fig.savefig(path_stem.with_suffix(".png"), format="png", dpi=110)
    svg = buf.getvalue()
    path_stem.with_suffix(".svg").write_text(svg)
    return svg[svg.index("<svg"):]


def colour(i: int) -> str:
    return COLOURS[i % len(COLOURS)]


def seed_spread(rows: list[str], columns: list[str], lower: list[bool], seeds: list[list[np.ndarray]],
                ci: list[list[tuple[float, float]]], baseline: int | None, ncols: int = 3):
    """One panel per column: each row's seeds as dots, its mean as a bar, its 95 % interval as a line;
    the baseline's interval as a band across the panel. ``seeds[r][c]``, ``ci[r][c]``."""
    import matplotlib

    with matplotlib.rc_context(_RC):
        fig, axes = _panel_grid(len(columns), ncols, 3.0, 0.45 * max(len(rows), 3) + 0.6)
        for c, ax in enumerate(axes):
            if baseline is not None:
                lo, hi = ci[baseline][c]
                xs = seeds[baseline][c]
                if math.isfinite(lo):
                    ax.axvspan(lo, hi, color=colour(0), alpha=0.12, lw=0)
                elif xs.size:
                    ax.axvline(float(xs.mean()), color=colour(0), alpha=0.4, lw=1)
            for r, _ in enumerate(rows):
                y = len(rows) - 1 - r
                xs = seeds[r][c]
                if xs.size == 0:
                    continue
                jitter = np.linspace(-0.12, 0.12, xs.size) if xs.size > 1 else np.zeros(1)
                ax.scatter(xs, y + jitter, s=10, color=colour(r), alpha=0.75, lw=0, zorder=3)
                ax.plot([xs.mean()] * 2, [y - 0.3, y + 0.3], color=colour(r), lw=2, zorder=4)
                lo, hi = ci[r][c]
                if math.isfinite(lo):
                    ax.plot([lo, hi], [y, y], color=colour(r), lw=1, zorder=2)
            ax.set_yticks(range(len(rows)), rows[::-1])
            ax.set_ylim(-0.6, len(rows) - 0.4)
            ax.set_title(f"{columns[c]} ({'lower' if lower[c] else 'higher'} is better)")
            ax.tick_params(axis="y", length=0)
            ax.grid(axis="x", alpha=0.3)
    return fig


def improvement(names: list[str], point: list[float], seeds_ci: list[tuple[float, float]],
                tasks_ci: list[tuple[float, float]], reference: str):
    """P(variant better than the reference) with its intervals (thick: resampling seeds; thin: seeds
    and tasks); 0.5 = no difference."""
    import matplotlib

    with matplotlib.rc_context(_RC):
        fig = _figure(5.5, 0.4 * max(len(names), 2) + 0.8)
        ax = fig.subplots()
        ax.axvline(0.5, color="#888", lw=1, ls="--")
        for i, n in enumerate(names):
            y = len(names) - 1 - i
            if math.isfinite(tasks_ci[i][0]):
                ax.plot(tasks_ci[i], [y, y], color=colour(i + 1), lw=1, alpha=0.7)
            if math.isfinite(seeds_ci[i][0]):
                ax.plot(seeds_ci[i], [y, y], color=colour(i + 1), lw=4, solid_capstyle="butt")
            if math.isfinite(point[i]):
                ax.scatter([point[i]], [y], color=colour(i + 1), s=25, zorder=3)
        ax.set_yticks(range(len(names)), names[::-1])
        ax.set_xlim(0, 1)
        ax.set_ylim(-0.6, len(names) - 0.4)
        ax.set_xlabel(f"P(variant better than {reference}) over seeds x tasks")
        ax.grid(axis="x", alpha=0.3)
    return fig


def critical_difference(names: list[str], avg_rank: np.ndarray, cd: float, cliques: list[tuple[int, int]],
                        title: str):
    """Demšar's diagram: the rank axis (1 = best, left), each variant pointing to its average rank,
    bars joining variants within one critical difference, the CD drawn to scale above the axis."""
    import matplotlib

    k = len(names)
    order = np.argsort(avg_rank, kind="stable")
    with matplotlib.rc_context(_RC):
        fig = _figure(6.0, 1.2 + 0.22 * k)
        ax = fig.subplots()
        ax.set_axis_off()
        lo, hi = 1, max(k, 2)
        ax.set_xlim(lo - 1.6, hi + 1.6)
        depth = 0.5 + 0.28 * math.ceil(k / 2)
        ax.set_ylim(-depth - 0.3, 0.8)
        ax.plot([lo, hi], [0, 0], color="k", lw=1)
        for t in range(lo, hi + 1):
            ax.plot([t, t], [0, 0.08], color="k", lw=1)
            ax.text(t, 0.14, str(t), ha="center", va="bottom")
        if math.isfinite(cd):
            ax.plot([lo, lo + cd], [0.55, 0.55], color="k", lw=1.5)
            ax.text(lo + cd / 2, 0.6, f"CD = {cd:.2f}", ha="center", va="bottom")
        half = math.ceil(k / 2)
        for pos, idx in enumerate(order):
            r = float(avg_rank[idx])
            left = pos < half
            y = -0.3 - 0.28 * (pos if left else k - 1 - pos)
            x_text = lo - 0.3 if left else hi + 0.3
            ax.plot([r, r, x_text], [0, y, y], color=colour(int(idx)), lw=1)
            ax.text(x_text - 0.05 if left else x_text + 0.05, y, f"{names[idx]} ({r:.2f})",
                    ha="right" if left else "left", va="center")
        for j, (a, b) in enumerate(cliques):
            y = -0.12 - 0.06 * j
            ax.plot([avg_rank[order[a]] - 0.03, avg_rank[order[b]] + 0.03], [y, y], color="k", lw=3,
                    solid_capstyle="round")
        ax.set_title(title)
    return fig


def curves(panels: list[tuple[str, dict[str, list[tuple[np.ndarray, np.ndarray]]]]], rows: list[str],
           reference_lines: dict[str, dict[str, float]] | None = None, ncols: int = 3):
    """One panel per key: for each row the mean over its seeds (interpolated onto the union of steps
    within the range every seed covers) and the seeds' min-max band. ``panels``: (title,
    row -> [(steps, values) per seed]); ``reference_lines``: title -> row -> value, drawn dashed."""
    import matplotlib

    with matplotlib.rc_context(_RC):
        fig, axes = _panel_grid(len(panels), ncols, 3.2, 2.3)
        for p, ax in enumerate(axes):
            title, per_row = panels[p]
            for r, row in enumerate(rows):
                runs = [(s, v) for s, v in per_row.get(row, []) if len(s)]
                if not runs:
                    continue
                steps, band = seed_band(runs)
                if len(steps) == 1:
                    ax.scatter(steps, band[1], color=colour(r), s=12, label=row)
                else:
                    ax.plot(steps, band[1], color=colour(r), lw=1.2, label=row)
                if len(runs) > 1:
                    ax.fill_between(steps, band[0], band[2], color=colour(r), alpha=0.18, lw=0)
            for r, row in enumerate(rows):
                ref = (reference_lines or {}).get(title, {}).get(row)
                if ref is not None and math.isfinite(ref):
                    ax.axhline(ref, color=colour(r), ls="--", lw=1, label=f"{row}: fixed")
            ax.set_title(title)
            ax.set_xlabel("step")
            ax.grid(alpha=0.3)
            if p == 0:
                ax.legend(fontsize=7, frameon=False)
    return fig


def seed_band(runs: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """(steps, [min, mean, max]) over seeds on the union of their steps, clipped to the steps every seed
    covers (so a seed that stopped early does not drag the mean)."""
    start = max(float(s[0]) for s, _ in runs)
    stop = min(float(s[-1]) for s, _ in runs)
    steps = np.unique(np.concatenate([s for s, _ in runs]))
    steps = steps[(steps >= start) & (steps <= stop)]
    if steps.size == 0:   # disjoint seeds: show the first one alone
        steps, v = runs[0]
        return steps, np.vstack([v, v, v])
    ys = np.vstack([np.interp(steps, s, v) for s, v in runs])
    return steps, np.vstack([ys.min(0), ys.mean(0), ys.max(0)])
