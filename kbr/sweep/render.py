"""A Rank/Δ :class:`~kbr.sweep.table.Table` as CSV, markdown, plain text and LaTeX."""
from __future__ import annotations

import csv
import io

import numpy as np

from kbr.sweep.table import DATASET_ABBREV, OUTLIER_Z, Table, short_name


def _col_name(d: str, m: str) -> str:
    return f"{d}/{m}"


def _num(x: float, fmt: str) -> str:
    return "" if not np.isfinite(x) else format(x, fmt)


def to_csv(t: Table) -> str:
    """``variant,Rank,Delta,<dataset>/<metric>...`` (means), then per column its std and seed count
    (``... std``, ``... n``), z-scores (``... z``) when published rows are included, and ``source``."""
    buf = io.StringIO()
    w = csv.writer(buf)
    cols = [_col_name(d, m) for d, m in t.columns]
    has_z = t.z is not None
    w.writerow(["variant", "Rank", "Delta"] + cols + [f"{c} std" for c in cols] + [f"{c} n" for c in cols]
               + ([f"{c} z" for c in cols] if has_z else []) + ["source"])
    for i, v in enumerate(t.variants):
        w.writerow([v, _num(t.rank[i], ".4f"), _num(t.delta[i], ".4f")] + [_num(x, ".6f") for x in t.mean[i]]
                   + [_num(x, ".6f") for x in t.std[i]] + [str(int(n)) for n in t.n_seeds[i]]
                   + ([_num(x, ".4f") for x in t.z[i]] if has_z else [])
                   + ["published" if t.published[i] else "ours"])
    return buf.getvalue()


def _seeds(t: Table, i: int) -> str:
    n = [int(x) for x in t.n_seeds[i] if x]
    if not n:
        return "0"
    return str(n[0]) if min(n) == max(n) else f"{min(n)}–{max(n)}"


def _outlier(t: Table, i: int, c: int) -> bool:
    return t.z is not None and np.isfinite(t.z[i, c]) and abs(t.z[i, c]) > OUTLIER_Z


def _rank_cells(t: Table, i: int, best: dict[int, int], bold) -> list[str]:
    r, d = _num(t.rank[i], ".2f") or "—", _num(t.delta[i], ".2f") or "—"
    if t.published[i]:
        return [f"({r})" if r != "—" else r, f"({d})" if d != "—" else d]
    return [bold(r) if best.get(-1) == i else r, bold(d) if best.get(-2) == i else d]


def _footer(t: Table) -> list[str]:
    own = t.own
    seeds = sorted({int(n) for i in own for n in t.n_seeds[i] if n})
    lines = [f"Seeds per cell: {seeds}; Δ relative to `{t.baseline}`; bold = best."]
    lines += t.notes
    return lines


def missing_markdown(missing: list[str]) -> str:
    if not missing:
        return ""
    return f"\n**Missing ({len(missing)}):**\n\n" + "\n".join(f"- `{m.split(': ', 1)[0]}`: {m.split(': ', 1)[-1]}"
                                                                for m in missing) + "\n"


def to_markdown(t: Table) -> str:
    best = t.best()
    bold = lambda s: f"**{s}**"
    head = ["variant", "seeds", "Rank", "Δ (%)"] + [short_name(d, m) + (" ↓" if low else " ↑") + ("" if rk else " (not ranked)")
                                                   for (d, m), low, rk in zip(t.columns, t.lower_is_better, t.ranked)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, v in enumerate(t.variants):
        cells = [v, _seeds(t, i)] + _rank_cells(t, i, best, bold)
        for c in range(len(t.columns)):
            if not np.isfinite(t.mean[i, c]):
                cells.append("—")
                continue
            s = f"{t.mean[i, c]:.2f}"
            if t.n_seeds[i, c] > 1:
                s += f" ± {t.std[i, c]:.2f}"
            if _outlier(t, i, c):
                s += " †"
            cells.append(bold(s) if best.get(c) == i else s)
        lines.append("| " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n\n" + "\n\n".join(_footer(t)) + "\n"
    return text + missing_markdown(t.missing)


def to_text(t: Table) -> str:
    best = t.best()
    star = lambda s: s + "*"
    head = ["variant", "seeds", "Rank", "Delta"] + [short_name(d, m) for d, m in t.columns]
    rows = []
    for i, v in enumerate(t.variants):
        r = [v, _seeds(t, i)] + _rank_cells(t, i, best, star)
        for c in range(len(t.columns)):
            s = _num(t.mean[i, c], ".2f") or "—"
            s += "†" if _outlier(t, i, c) else ""
            r.append(star(s) if best.get(c) == i else s)
        rows.append(r)
    widths = [max(len(x) for x in col) for col in zip(head, *rows)]
    fmt = lambda r: "  ".join(x.rjust(w) if j else x.ljust(w) for j, (x, w) in enumerate(zip(r, widths)))
    out = [fmt(head), "-" * len(fmt(head))] + [fmt(r) for r in rows]
    foot = _footer(t)
    foot[0] = foot[0].replace("bold = best", "* = best per column")
    return "\n".join(out + foot) + "\n"


def to_latex(t: Table) -> str:
    best = t.best()
    esc = lambda s: s.replace("_", r"\_").replace("%", r"\%")
    bold = lambda s: rf"\textbf{{{s}}}"
    cols = "l" + "r" * (2 + len(t.columns))
    lines = [rf"\begin{{tabular}}{{{cols}}}", r"\toprule",
             " & ".join(["Variant", "Rank", r"$\Delta$ (\%)"] +
                        [f"{esc(DATASET_ABBREV.get(d, d))} {m if m.startswith('$') else esc(m)}" for d, m in t.columns]) + r" \\",
             r"\midrule"]
    for i, v in enumerate(t.variants):
        if t.published[i] and (i == 0 or not t.published[i - 1]):
            lines.append(r"\midrule")
        cells = [esc(v)] + [c.replace("—", "--") for c in _rank_cells(t, i, best, bold)]
        for c in range(len(t.columns)):
            s = _num(t.mean[i, c], ".2f") or "--"
            s += r"$^\dagger$" if _outlier(t, i, c) else ""
            cells.append(bold(s) if best.get(c) == i else s)
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"
