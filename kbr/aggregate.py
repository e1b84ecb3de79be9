"""Seeds -> mean/std -> Δ and Rank -> tables (text, markdown, CSV, LaTeX), as in the paper.

Reads ``ROOT/<variant>/<seed>/results/<dataset>_<ckpt>_<align>.yaml``. For each variant every
metric is first averaged over its seeds. Δ (%) of a row is the mean over the metric columns of
``100 * s * (x - x_base) / x_base`` with s = -1 for lower-is-better metrics; Rank is the mean over
the metric columns *and the Δ column* of the row's rank in each (1 = best, ties averaged).
"""
from __future__ import annotations

import csv
import io
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from scipy.stats import rankdata

from kbr.eval.metrics import metric_direction

log = logging.getLogger(__name__)

DATASET_ABBREV = {"kitti_eigen_zhou": "KEZ", "kitti_eigen_benchmark": "KEB", "mc": "MC", "syns_val": "SYNS",
                  "syns_test": "SYNS-T", "ddad": "DDAD", "sintel": "Sintel", "diode_indoors": "DIODE-I",
                  "diode_outdoor": "DIODE-O", "nyud": "NYUD", "tum": "TUM"}


@dataclass
class Table:
    variants: list[str]
    columns: list[tuple[str, str]]                 # (dataset, metric)
    mean: np.ndarray                               # (V, C)
    std: np.ndarray
    n_seeds: np.ndarray                            # (V, C)
    delta: np.ndarray                              # (V,)
    rank: np.ndarray                               # (V,)
    lower_is_better: list[bool]
    baseline: str
    missing: list[str] = field(default_factory=list)

    def best(self) -> dict[int, int]:
        """Column index -> row index of the best mean (metrics), plus -1 / -2 for Rank / Δ."""
        out = {}
        for c, low in enumerate(self.lower_is_better):
            out[c] = int(np.nanargmin(self.mean[:, c]) if low else np.nanargmax(self.mean[:, c]))
        out[-1], out[-2] = int(np.argmin(self.rank)), int(np.argmax(self.delta))
        return out


def read_results(path: Path) -> dict[str, float]:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ValueError(f"results file '{path}' is not valid YAML: {e}") from e
    if not isinstance(data, dict):
        raise ValueError(f"results file '{path}' must be a flat mapping of metric name to value")
    return data


def collect(root: str | Path, datasets: list[str], ckpt: str = "last", align: str = "lsqr",
            variants: list[str] | None = None) -> tuple[dict[str, dict[str, dict[str, Path]]], list[str]]:
    """{variant: {seed: {dataset: file}}} and a list of human-readable missing entries."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"results root '{root}' does not exist")
    found: dict[str, dict[str, dict[str, Path]]] = {}
    for d in datasets:
        for f in sorted(root.glob(f"*/*/results/{d}_{ckpt}_{align}.yaml")):
            variant, seed = f.parts[-4], f.parts[-3]
            if variants and variant not in variants:
                continue
            found.setdefault(variant, {}).setdefault(seed, {})[d] = f
    if not found:
        raise FileNotFoundError(f"no results files matching '{root}/<variant>/<seed>/results/"
                                f"<dataset>_{ckpt}_{align}.yaml' for datasets {datasets}")
    missing = []
    for v in (variants or []):
        if v not in found:
            missing.append(f"{v}: no results at all")
    for v, seeds in found.items():
        for s, per in seeds.items():
            for d in datasets:
                if d not in per:
                    missing.append(f"{v}/{s}: missing {root / v / s / 'results' / f'{d}_{ckpt}_{align}.yaml'}")
    return found, missing


def aggregate(root: str | Path, datasets: list[str], metrics: list[str], ckpt: str = "last", align: str = "lsqr",
              baseline: str | None = "base", variants: list[str] | None = None,
              directions: dict[str, bool] | None = None) -> Table:
    """Build the Rank/Δ table. ``directions`` maps metric -> lower_is_better for unknown metrics."""
    directions = dict(directions or {})
    lower = []
    for m in metrics:
        if m in directions:
            lower.append(bool(directions[m]))
        else:
            lower.append(metric_direction(m))
    found, missing = collect(root, datasets, ckpt, align, variants)
    for m in missing:
        log.warning("missing results: %s", m)
    names = [v for v in (variants or sorted(found)) if v in found]
    if baseline and baseline in names:  # baseline first, as in the paper
        names = [baseline] + [v for v in names if v != baseline]
    columns = [(d, m) for d in datasets for m in metrics]
    lower = [lower[metrics.index(m)] for _, m in columns]
    V, C = len(names), len(columns)
    mean, std, count = np.full((V, C), np.nan), np.full((V, C), np.nan), np.zeros((V, C), int)
    for i, v in enumerate(names):
        for c, (d, m) in enumerate(columns):
            vals = []
            for s, per in sorted(found[v].items()):
                if d not in per:
                    continue
                data = read_results(per[d])
                if m not in data:
                    raise KeyError(f"metric '{m}' is absent from '{per[d]}' (it has: {sorted(data)})")
                x = float(data[m])
                if not math.isfinite(x):
                    raise ValueError(f"metric '{m}' in '{per[d]}' is not finite ({x})")
                vals.append(x)
            if not vals:
                raise FileNotFoundError(f"variant '{v}' has no '{d}_{ckpt}_{align}.yaml' for any seed: "
                                        "cannot rank it on that dataset")
            mean[i, c], std[i, c], count[i, c] = np.mean(vals), np.std(vals), len(vals)
    base = baseline if baseline in names else names[0]
    if baseline and baseline not in names:
        log.warning("baseline variant '%s' not found; using '%s'", baseline, base)
    b = mean[names.index(base)]
    sign = np.where(lower, -1.0, 1.0)
    delta = (100 * sign * (mean - b) / b).mean(1)
    ranks = [rankdata(np.where(low, mean[:, c], -mean[:, c]), method="average") for c, low in enumerate(lower)]
    ranks.append(rankdata(-delta, method="average"))
    rank = np.mean(ranks, axis=0)
    return Table(names, columns, mean, std, count, delta, rank, lower, base, missing)


# --- formatting --------------------------------------------------------------------------------
def _col_name(d: str, m: str) -> str:
    return f"{d}/{m}"


def to_csv(t: Table) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["variant", "Rank", "Delta"] + [_col_name(d, m) for d, m in t.columns])
    for i, v in enumerate(t.variants):
        w.writerow([v, f"{t.rank[i]:.4f}", f"{t.delta[i]:.4f}"] + [f"{x:.6f}" for x in t.mean[i]])
    return buf.getvalue()


def _short(d: str, m: str) -> str:
    m = m.replace("$\\delta_{", "δ").replace("}$", "").replace("F-Score (10)", "F").replace("AbsRel", "Rel")
    return f"{DATASET_ABBREV.get(d, d)} {m}"


def to_markdown(t: Table) -> str:
    best = t.best()
    head = ["variant", "Rank", "Δ (%)"] + [_short(d, m) + (" ↓" if low else " ↑")
                                          for (d, m), low in zip(t.columns, t.lower_is_better)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, v in enumerate(t.variants):
        cells = [v, f"{t.rank[i]:.2f}", f"{t.delta[i]:.2f}"]
        cells[1] = f"**{cells[1]}**" if best[-1] == i else cells[1]
        cells[2] = f"**{cells[2]}**" if best[-2] == i else cells[2]
        for c in range(len(t.columns)):
            s = f"{t.mean[i, c]:.2f}"
            if t.n_seeds[i, c] > 1:
                s += f" ± {t.std[i, c]:.2f}"
            cells.append(f"**{s}**" if best[c] == i else s)
        lines.append("| " + " | ".join(cells) + " |")
    seeds = sorted({int(n) for n in t.n_seeds.ravel()})
    lines.append(f"\nSeeds per cell: {seeds}; Δ relative to `{t.baseline}`; bold = best.")
    return "\n".join(lines) + "\n"


def to_text(t: Table) -> str:
    best = t.best()
    head = ["variant", "Rank", "Delta"] + [_short(d, m) for d, m in t.columns]
    rows = []
    for i, v in enumerate(t.variants):
        r = [v, f"{t.rank[i]:.2f}" + ("*" if best[-1] == i else ""), f"{t.delta[i]:.2f}" + ("*" if best[-2] == i else "")]
        r += [f"{t.mean[i, c]:.2f}" + ("*" if best[c] == i else "") for c in range(len(t.columns))]
        rows.append(r)
    widths = [max(len(x) for x in col) for col in zip(head, *rows)]
    fmt = lambda r: "  ".join(x.rjust(w) if j else x.ljust(w) for j, (x, w) in enumerate(zip(r, widths)))
    return "\n".join([fmt(head), "-" * len(fmt(head))] + [fmt(r) for r in rows]) + "\n(* best per column)\n"


def to_latex(t: Table) -> str:
    best = t.best()
    esc = lambda s: s.replace("_", r"\_").replace("%", r"\%")
    cols = "l" + "r" * (2 + len(t.columns))
    lines = [rf"\begin{{tabular}}{{{cols}}}", r"\toprule",
             " & ".join(["Variant", "Rank", r"$\Delta$ (\%)"] +
                        [f"{esc(DATASET_ABBREV.get(d, d))} {m if m.startswith('$') else esc(m)}" for d, m in t.columns]) + r" \\",
             r"\midrule"]
    for i, v in enumerate(t.variants):
        cells = [esc(v), f"{t.rank[i]:.2f}", f"{t.delta[i]:.2f}"]
        if best[-1] == i:
            cells[1] = rf"\textbf{{{cells[1]}}}"
        if best[-2] == i:
            cells[2] = rf"\textbf{{{cells[2]}}}"
        cells += [rf"\textbf{{{t.mean[i, c]:.2f}}}" if best[c] == i else f"{t.mean[i, c]:.2f}" for c in range(len(t.columns))]
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


