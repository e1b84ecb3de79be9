"""Everything a sweep folder holds that the report draws: per-seed results, the runs' CSV logs, their
panels, their resolved configs and the command that made the sweep.

Results are read by the same discovery as ``kbr-aggregate`` (:mod:`kbr.sweep.runs`), so the page's
table and ``kbr-aggregate --csv`` see the same files; a value that is missing or not a finite number
is left out of its cell and listed (``SeedValues.problems``), never turned into a zero.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from kbr.sweep.provenance import provenance
from kbr.sweep.runs import Run, as_number, discover_runs, read_results

# Keys that differ between the jobs of any sweep and say nothing about the variant.
_NOT_A_DIFFERENCE = ("seed", "paths.", "hydra.", "logger.save_dir", "logger.name", "logger.id", "logger.version",
                     "callbacks.", "viz_dir", "ckpt_path")


@dataclass
class SeedValues:
    """Per variant row, per seed: one value per column (NaN where absent)."""
    columns: list[tuple[str, str]]
    values: dict[str, dict[str, np.ndarray]]          # row -> seed -> (C,)
    problems: list[str] = field(default_factory=list)

    def cell(self, row: str, c: int) -> np.ndarray:
        """The finite seed values of one cell, in seed order."""
        per = self.values.get(row, {})
        x = np.array([per[s][c] for s in sorted(per)], dtype=float)
        return x[np.isfinite(x)]

    def seeds(self, row: str) -> list[str]:
        return sorted(self.values.get(row, {}))


def collect_seed_values(root: str | Path, rows: list[str], columns: list[tuple[str, str]], ckpt: str = "last",
                        align: str = "lsqr") -> SeedValues:
    """The seed values behind each cell of a Rank/Δ table with rows ``rows`` and ``columns``."""
    values: dict[str, dict[str, np.ndarray]] = {}
    problems: list[str] = []
    datasets = sorted({d for d, _ in columns})
    for run in discover_runs(root, ckpt, align):
        if run.row not in rows or not any(d in run.results for d in datasets):
            continue
        vec = values.setdefault(run.row, {}).setdefault(run.seed, np.full(len(columns), np.nan))
        cache: dict[str, dict] = {}
        for c, (d, m) in enumerate(columns):
            if d not in run.results:
                continue
            if d not in cache:
                try:
                    cache[d] = read_results(run.results[d])
                except (OSError, ValueError) as e:
                    problems.append(f"{run.label}: {e}")
                    cache[d] = {}
            if m not in cache[d]:
                continue
            x = as_number(cache[d][m])
            if not math.isfinite(x):
                problems.append(f"{run.label}: '{m}' in {run.results[d].name} is not a finite number ({cache[d][m]!r})")
                continue
            vec[c] = x
    return SeedValues(list(columns), values, problems)


# --- training logs ----------------------------------------------------------------------------
def read_metrics_csv(run_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Lightning's CSV logger files under ``run_dir/csv/version_*/metrics.csv`` merged (a resumed run
    writes a new version): key -> (steps, values), sorted by step, the newest value for a step."""
    series: dict[str, dict[int, float]] = {}
    files = sorted(Path(run_dir).glob("csv/version_*/metrics.csv"), key=lambda p: _version(p.parent.name))
    for f in files:
        try:
            with f.open(newline="") as fh:
                for row in csv.DictReader(fh):
                    try:
                        step = int(float(row.get("step") or "nan"))
                    except ValueError:
                        continue
                    for key, v in row.items():
                        if key in ("step", "epoch") or v in (None, ""):
                            continue
                        try:
                            x = float(v)
                        except ValueError:
                            continue
                        if math.isfinite(x):
                            series.setdefault(key, {})[step] = x
        except (OSError, csv.Error):
            continue
    return {k: (np.array(sorted(s)), np.array([s[t] for t in sorted(s)])) for k, s in series.items()}


def _version(name: str) -> int:
    try:
        return int(name.split("_")[-1])
    except ValueError:
        return -1


def run_panels(run: Run) -> list[Path]:
    """Depth panels of the run on its test frames (``viz/test_frames*.png``, written after the final
    evaluation), else its newest training panel."""
    viz = run.dir / "viz"
    test = sorted(viz.glob("test_frames*.png"))
    if test:
        return test
    train = sorted(viz.glob("step_*.png"))
    return train[-1:]


# --- configs and provenance ---------------------------------------------------------------------
def flatten(d, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(flatten(v, f"{prefix}{k}."))
    else:
        out[prefix[:-1]] = d if not isinstance(d, list) else yaml.safe_dump(d, default_flow_style=True).strip()
    return out


def run_config(run: Run) -> dict[str, object] | None:
    f = run.dir / ".hydra" / "config.yaml"
    if not f.is_file():
        return None
    try:
        return flatten(yaml.safe_load(f.read_text()) or {})
    except (OSError, yaml.YAMLError):
        return None


def config_differences(runs: list[Run], rows: list[str]) -> tuple[list[str], dict[str, dict[str, str]]]:
    """The resolved-config keys whose value differs between variant rows (keys that only differ
    between seeds of one row, or are bookkeeping such as paths, are left out): (keys, row -> key ->
    value)."""
    per_row: dict[str, dict[str, object]] = {}
    for r in runs:
        if r.row in rows and r.row not in per_row and (cfg := run_config(r)) is not None:
            per_row[r.row] = cfg
    if len(per_row) < 2:
        return [], {}
    keys = sorted({k for cfg in per_row.values() for k in cfg})
    diff = [k for k in keys if not k.startswith(_NOT_A_DIFFERENCE) and k not in _NOT_A_DIFFERENCE
            and len({repr(cfg.get(k, "—")) for cfg in per_row.values()}) > 1]
    return diff, {row: {k: str(cfg.get(k, "—")) for k in diff} for row, cfg in per_row.items()}


def sweep_command(root: Path) -> str | None:
    """The command that made the sweep: from ``.provenance.yaml`` when the sweep recorded it, else
    rebuilt from ``multirun.yaml``'s task overrides."""
    prov = provenance(root)
    if prov.get("command"):
        return str(prov["command"])
    f = root / "multirun.yaml"
    if not f.is_file():
        return None
    try:
        cfg = yaml.safe_load(f.read_text()) or {}
    except yaml.YAMLError:
        return None
    task = ((cfg.get("hydra") or {}).get("overrides") or {}).get("task") or []
    return "python train.py -m " + " ".join(str(t) for t in task)
