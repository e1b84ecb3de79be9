"""Seeds -> mean/std -> Δ and Rank, as in the paper's tables.

For each row every metric is first averaged over its seeds. Δ (%) of a row is the mean over the
ranked metric columns of ``100 * s * (x - x_ref) / x_ref`` with s = -1 for lower-is-better metrics;
Rank is the mean over the ranked columns *and the Δ column* of the row's rank in each (1 = best,
ties averaged). The reference row is ``baseline`` (``base``, the full model); when it did not run,
the first row is the reference and the table says so.

Incomplete sweeps (failed, running or queued jobs) still give a table:

- a seed that lacks a file (or a metric, or whose value is not finite) is left out of that cell's
  mean, and the cell shows how many seeds it averages;
- a column that some row has no value for at all is shown (``—`` in the empty cells) but left out
  of Rank and Δ for every row, so that all rows are ranked on the same columns;
- everything that is missing is listed (``Table.missing``) and printed under the table: runs
  without results (with the job's status when the sweep callback recorded one), missing files,
  and jobs the sweep expected (from ``multirun.yaml``) that have no folder yet.

``with_published`` adds the paper's per-seed results (shipped in ``kbr/reference/kbr_results``)
as rows ``KBR paper: <variant>``. Their Rank/Δ are the paper's, computed among the published
variants only; ours are computed among our own rows only. Each of our cells whose variant was
published gets a z-score against the published seeds (``Table.z``); cells outside the published
mean ± 2 s (s: sample standard deviation over the published seeds) are marked ``†``.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.stats import rankdata

from kbr.eval.metrics import metric_direction
from kbr.sweep.runs import VARIANT_ORDER, as_number, discover_runs, expected_runs, read_results, sweep_status

log = logging.getLogger(__name__)

DATASET_ABBREV = {"kitti_eigen_zhou": "KEZ", "kitti_eigen_benchmark": "KEB", "mc": "MC", "syns_val": "SYNS",
                  "syns_test": "SYNS-T", "ddad": "DDAD", "sintel": "Sintel", "diode_indoors": "DIODE-I",
                  "diode_outdoor": "DIODE-O", "nyud": "NYUD", "tum": "TUM"}
PAPER_DATASETS = ["kitti_eigen_zhou", "mc", "syns_val"]
PAPER_METRICS = ["AbsRel", "F-Score (10)", r"$\delta_{.25}$"]
PUBLISHED_ROOT = Path(__file__).resolve().parents[1] / "reference" / "kbr_results"
PUBLISHED_PREFIX = "KBR paper: "
OUTLIER_Z = 2.0


def short_name(d: str, m: str) -> str:
    """A column's short name: 'KEZ Rel', 'MC δ.25'."""
    m = m.replace("$\\delta_{", "δ").replace("}$", "").replace("F-Score (10)", "F").replace("AbsRel", "Rel")
    return f"{DATASET_ABBREV.get(d, d)} {m}"


@dataclass
class Table:
    variants: list[str]                            # row names: ours first, then published rows
    columns: list[tuple[str, str]]                 # (dataset, metric)
    mean: np.ndarray                               # (V, C), NaN where a row has no value
    std: np.ndarray                                # (V, C), over seeds (population std, ddof=0)
    n_seeds: np.ndarray                            # (V, C)
    delta: np.ndarray                              # (V,), NaN when not computable
    rank: np.ndarray                               # (V,)
    lower_is_better: list[bool]
    baseline: str | None                           # the row Δ is relative to
    missing: list[str] = field(default_factory=list)
    ranked: list[bool] = field(default_factory=list)        # per column: part of Rank/Δ
    published: list[bool] = field(default_factory=list)     # per row: a `KBR paper:` row
    z: np.ndarray | None = None                    # (V, C) z-score of our cells vs the published seeds
    notes: list[str] = field(default_factory=list)

    def __post_init__(self):
        if not self.ranked:
            self.ranked = [True] * len(self.columns)
        if not self.published:
            self.published = [False] * len(self.variants)

    @property
    def own(self) -> list[int]:
        return [i for i, p in enumerate(self.published) if not p]

    def best(self) -> dict[int, int]:
        """Column index -> row index of the best mean among our rows (metrics), plus -1 / -2 for
        Rank / Δ; columns without any value are left out."""
        own = np.array(self.own, dtype=int)
        out = {}
        if len(own) == 0:
            return out
        for c, low in enumerate(self.lower_is_better):
            col = self.mean[own, c]
            if np.isfinite(col).any():
                out[c] = int(own[np.nanargmin(col) if low else np.nanargmax(col)])
        if np.isfinite(self.rank[own]).any():
            out[-1] = int(own[np.nanargmin(self.rank[own])])
        if np.isfinite(self.delta[own]).any():
            out[-2] = int(own[np.nanargmax(self.delta[own])])
        return out


def _rank_delta(mean: np.ndarray, lower: np.ndarray, ref: int, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = mean.shape[0]
    if n == 0 or not cols.any():
        return np.full(n, np.nan), np.full(n, np.nan)
    sub, low = mean[:, cols], lower[cols]
    b = sub[ref]
    sign = np.where(low, -1.0, 1.0)
    delta = (100 * sign * (sub - b) / b).mean(1)
    ranks = [rankdata(np.where(lo, sub[:, c], -sub[:, c]), method="average") for c, lo in enumerate(low)]
    ranks.append(rankdata(-delta, method="average"))
    return delta, np.mean(ranks, axis=0)


def aggregate(root: str | Path, datasets: list[str] | None, metrics: list[str], ckpt: str = "last",
              align: str = "lsqr", baseline: str | None = "base", variants: list[str] | None = None,
              directions: dict[str, bool] | None = None, with_published: bool | str | Path = False,
              drop_absent_metrics: bool = False) -> Table:
    """Build the Rank/Δ table. ``datasets=None`` takes every dataset found; ``directions`` maps
    metric -> lower_is_better for unknown metrics; ``with_published`` (True or a folder in the
    published layout) adds the paper's rows; ``drop_absent_metrics`` leaves out (with a note)
    metrics that no results file has, instead of failing."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"results root '{root}' does not exist")
    directions = dict(directions or {})
    runs = discover_runs(root, ckpt, align)
    if datasets is None:
        datasets = sorted({d for r in runs for d in r.results})
    datasets = list(datasets)
    if variants:
        runs = [r for r in runs if r.variant in variants or r.row in variants]
    if not any(d in r.results for r in runs for d in datasets):
        raise FileNotFoundError(f"no results files matching '{root}/<variant>/<seed>/results/"
                                f"<dataset>_{ckpt}_{align}.yaml' for datasets {datasets}")
    missing = sweep_status(runs, datasets, ckpt, align,
                           expected_runs(root) if not variants else None)
    notes: list[str] = []

    # Read every file once: {row: {seed: {dataset: results}}}
    data: dict[str, dict[str, dict[str, dict]]] = {}
    seen: dict[tuple[str, str], Path] = {}
    for r in runs:
        if not any(d in r.results for d in datasets):
            continue     # listed by sweep_status already
        if (r.row, r.seed) in seen:
            notes.append(f"`{r.label}` has two run folders ({seen[r.row, r.seed]} and {r.dir}): the "
                         "latter's files are used where both have one")
        seen[r.row, r.seed] = r.dir
        per = data.setdefault(r.row, {}).setdefault(r.seed, {})
        for d in datasets:
            if d in r.results:
                try:
                    per[d] = read_results(r.results[d])
                except (OSError, ValueError) as e:
                    missing.append(f"{r.label}: unreadable {r.results[d].name} ({e})")
    present = {m for row in data.values() for per in row.values() for res in per.values() for m in res}
    if drop_absent_metrics:
        dropped = [m for m in metrics if m not in present]
        if dropped:
            notes.append(f"metrics not in any results file, left out: {', '.join(dropped)}")
        metrics = [m for m in metrics if m in present]
    else:
        for m in metrics:
            if m not in present:
                some = next(r.results[d] for r in runs for d in datasets if d in r.results)
                raise KeyError(f"metric '{m}' is absent from every results file (e.g. '{some}', which has: "
                               f"{sorted(read_results(some))})")
    lower_m = {m: bool(directions[m]) if m in directions else metric_direction(m) for m in metrics}

    order = [row for v in (variants or []) for row in sorted(data) if row == v or row.split("/")[0] == v]
    missing += [f"{v}: no results at all" for v in (variants or []) if v not in order and
                not any(row.split("/")[0] == v for row in order)]
    known = {v: i for i, v in enumerate(VARIANT_ORDER)}
    names = list(dict.fromkeys(order or sorted(data, key=lambda r: (known.get(r.split("/")[0], len(known)), r))))
    ref = None
    if baseline:
        ref = baseline if baseline in names else None
        if ref is None:
            cands = [n for n in names if n.split("/")[0] == baseline]
            ref = cands[0] if len(cands) == 1 else None
    if ref is not None:  # baseline first, as in the paper
        names = [ref] + [v for v in names if v != ref]
    columns = [(d, m) for d in datasets for m in metrics]
    lower = np.array([lower_m[m] for _, m in columns], dtype=bool)
    V, C = len(names), len(columns)
    mean, std, count = np.full((V, C), np.nan), np.full((V, C), np.nan), np.zeros((V, C), int)
    for i, v in enumerate(names):
        for c, (d, m) in enumerate(columns):
            vals = []
            for seed, per in sorted(data[v].items()):
                if d not in per:
                    continue
                if m not in per[d]:
                    missing.append(f"{v}/{seed}: metric '{m}' absent from {d}_{ckpt}_{align}.yaml")
                    continue
                x = as_number(per[d][m])
                if not math.isfinite(x):
                    missing.append(f"{v}/{seed}: '{m}' in {d}_{ckpt}_{align}.yaml is not finite ({per[d][m]})")
                    continue
                vals.append(x)
            if vals:
                mean[i, c], std[i, c], count[i, c] = np.mean(vals), np.std(vals), len(vals)
    keep = [i for i in range(V) if count[i].any()]
    for i in range(V):
        if i not in keep:
            missing.append(f"{names[i]}: no usable results for {', '.join(datasets)}")
    if ref is not None and names.index(ref) not in keep:
        ref = None
    names, mean, std, count = [names[i] for i in keep], mean[keep], std[keep], count[keep]

    ranked = np.isfinite(mean).all(0) if len(names) else np.zeros(C, bool)
    unranked: dict[tuple[str, ...], list[str]] = {}
    for c in np.flatnonzero(~ranked):
        lacking = tuple(names[i] for i in range(len(names)) if not np.isfinite(mean[i, c]))
        unranked.setdefault(lacking, []).append(f"`{short_name(*columns[c])}`")
    for lacking, cols in unranked.items():
        notes.append(f"{', '.join(cols)}: shown but not ranked (no value for {', '.join(lacking)}); "
                     "Rank and Δ use the columns every row has")
    if baseline and ref is None and names:
        notes.append(f"baseline `{baseline}` has no results: Δ is relative to `{names[0]}`")
        log.warning("baseline variant '%s' not found; Δ relative to '%s'", baseline, names[0])
    ref_name = ref if ref is not None else (names[0] if names else None)
    delta, rank = _rank_delta(mean, lower, 0, ranked) if names else (np.zeros(0), np.zeros(0))
    if names and not ranked.any():
        notes.append("no column has a value for every row: Rank and Δ are not computed")
    for m in missing:
        log.warning("missing results: %s", m)
    table = Table(names, columns, mean, std, count, delta, rank, lower.tolist(), ref_name, missing,
                  ranked.tolist(), [False] * len(names), None, notes)
    if with_published:
        pub_root = PUBLISHED_ROOT if with_published is True else Path(with_published)
        table = add_published(table, pub_root, ckpt, align, directions)
    return table


def add_published(table: Table, pub_root: Path, ckpt: str = "last", align: str = "lsqr",
                  directions: dict[str, bool] | None = None) -> Table:
    """Append ``KBR paper: <variant>`` rows (the published variants matching ours, all of them when
    none match) and z-scores of our cells against the published seeds of the same variant."""
    datasets = list(dict.fromkeys(d for d, _ in table.columns))
    metrics = list(dict.fromkeys(m for _, m in table.columns))
    try:
        pub = aggregate(pub_root, datasets, metrics, ckpt, align, "base", directions=directions,
                        drop_absent_metrics=True)
    except (FileNotFoundError, KeyError) as e:
        table.notes.append(f"no published results to compare with ({e.args[0] if e.args else e})")
        return table
    col_idx = [pub.columns.index(c) if c in pub.columns else -1 for c in table.columns]

    def take(a: np.ndarray, fill: float = np.nan) -> np.ndarray:
        out = np.full((a.shape[0], len(col_idx)), fill, dtype=float)
        for j, c in enumerate(col_idx):
            if c >= 0:
                out[:, j] = a[:, c]
        return out

    pmean, pstd, pn = take(pub.mean), take(pub.std), take(pub.n_seeds.astype(float), 0.0)
    own_variants = {v.split("/")[0] for v in table.variants}
    rows = [i for i, v in enumerate(pub.variants) if v in own_variants] or list(range(len(pub.variants)))
    z = np.full(table.mean.shape, np.nan)
    for i, v in enumerate(table.variants):
        if v.split("/")[0] in pub.variants:
            j = pub.variants.index(v.split("/")[0])
            with np.errstate(divide="ignore", invalid="ignore"):
                s = pstd[j] * np.sqrt(pn[j] / np.maximum(pn[j] - 1, 1))   # sample std over seeds
                z[i] = np.where((pn[j] > 1) & (s > 0), (table.mean[i] - pmean[j]) / s, np.nan)
    if any(c < 0 for c in col_idx):
        absent = [short_name(*table.columns[k]) for k, c in enumerate(col_idx) if c < 0]
        table.notes.append(f"not in the published results: {', '.join(absent)}")
    seeds = sorted({int(n) for n in pub.n_seeds.ravel() if n})
    table.notes.append(f"`{PUBLISHED_PREFIX.strip()}` rows: the published per-seed results ({'/'.join(map(str, seeds))} seeds, "
                       "mean ± std); their Rank/Δ, in parentheses, are the paper's, computed among the published "
                       "variants only; ours are computed among our rows only. "
                       f"† = outside the published mean ± {OUTLIER_Z:g} s (sample std over the published seeds) "
                       "of the same variant.")
    nz = np.zeros((len(rows), len(col_idx)))
    return Table(table.variants + [PUBLISHED_PREFIX + pub.variants[j] for j in rows], table.columns,
                 np.vstack([table.mean, pmean[rows]]), np.vstack([table.std, pstd[rows]]),
                 np.vstack([table.n_seeds, pn[rows].astype(int)]),
                 np.concatenate([table.delta, pub.delta[rows]]), np.concatenate([table.rank, pub.rank[rows]]),
                 table.lower_is_better, table.baseline, table.missing, table.ranked,
                 table.published + [True] * len(rows), np.vstack([z, nz + np.nan]), table.notes)


# --- formatting --------------------------------------------------------------------------------
