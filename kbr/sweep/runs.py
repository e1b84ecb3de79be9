"""The runs of a sweep folder: where their results are, what state their jobs are in, what is missing.

Runs are found under ROOT as ``<variant>/<seed>/results/<dataset>_<ckpt>_<align>.yaml`` or, with one
extra folder level, ``<variant>/<tag>/<seed>/results/...`` (a tagged run becomes its own row,
``<variant>/<tag>``). A run's variant and seed are read from its ``.hydra/config.yaml`` (keys
``variant`` and ``seed``) when it has one, else from the folder names. Only ``*.yaml`` files are
read: files being written (``*.tmp``) are never seen. Each job records its state in
``<job>/job_status.yaml`` (:func:`write_job_status`), which the missing list reports.
"""
from __future__ import annotations

import datetime as _dt
import logging
import math
import os
import re
import socket
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path

import yaml

from kbr.io import atomic_write_text

log = logging.getLogger(__name__)

VARIANT_ORDER = ["base", "fwd", "no_rand_supp", "no_learn_K", "no_ar_aug", "none"]   # the paper's rows
JOB_STATUS_FILE = "job_status.yaml"          # written into each job folder by the sweep callback


@dataclass
class Run:
    variant: str
    seed: str
    dir: Path
    tag: str | None = None
    results: dict[str, Path] = field(default_factory=dict)   # dataset -> results file
    status: dict | None = None                                # job_status.yaml, when present

    @property
    def row(self) -> str:
        return self.variant if self.tag is None else f"{self.variant}/{self.tag}"

    @property
    def label(self) -> str:
        return f"{self.row}/{self.seed}"


def seed_name(seed) -> str:
    """42 -> '042' (the published folder naming); anything not an integer stays as it is."""
    try:
        return f"{int(str(seed)):03d}"
    except ValueError:
        return str(seed)


def read_results(path: Path) -> dict[str, float]:
    try:
        data = yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as e:
        raise ValueError(f"results file '{path}' is not valid YAML: {e}") from e
    if not isinstance(data, dict):
        raise ValueError(f"results file '{path}' must be a flat mapping of metric name to value")
    return data


def as_number(value) -> float:
    """A results value as a float; NaN for anything that is not a finite number ('n/a', None, inf)."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        return math.nan
    return x if math.isfinite(x) else math.nan


def _results_pattern(ckpt: str, align: str) -> re.Pattern:
    return re.compile(rf"^(.+)_{re.escape(ckpt)}_{re.escape(align)}\.yaml$")


def _identity(run_dir: Path, rel: tuple[str, ...]) -> tuple[str, str, str | None]:
    variant, seed, tag = rel[0], rel[-1], (rel[1] if len(rel) == 3 else None)
    cfg = run_dir / ".hydra" / "config.yaml"
    if cfg.is_file():
        try:
            data = yaml.safe_load(cfg.read_text())
        except (OSError, yaml.YAMLError):
            data = None
        if isinstance(data, dict):
            v, s = data.get("variant"), data.get("seed")
            if v is not None and "${" not in str(v):
                variant = str(v)
            if s is not None and "${" not in str(s):
                seed = seed_name(s)
    return variant, seed, tag


def _read_status(run_dir: Path) -> dict | None:
    f = run_dir / JOB_STATUS_FILE
    if not f.is_file():
        return None
    try:
        data = yaml.safe_load(f.read_text())
    except (OSError, yaml.YAMLError):
        return None
    return data if isinstance(data, dict) else None


def discover_runs(root: str | Path, ckpt: str = "last", align: str = "lsqr") -> list[Run]:
    """Every run folder under ``root`` (depth 2, ``<variant>/<seed>``, or 3, ``<variant>/<tag>/<seed>``)
    that has a ``results/`` folder, a ``.hydra/`` folder or a job status file — finished, failed or
    still running. Hidden folders and W&B's ``wandb/`` are skipped."""
    root = Path(root)
    pat = _results_pattern(ckpt, align)
    candidates: set[Path] = set()
    for marker in ("results", ".hydra", JOB_STATUS_FILE):
        for depth in ("*/*", "*/*/*"):
            for p in root.glob(f"{depth}/{marker}"):
                candidates.add(p.parent)
    runs = []
    for d in sorted(candidates):
        rel = d.relative_to(root).parts
        if any(part.startswith(".") for part in rel) or rel[0] == "wandb":
            continue
        if len(rel) == 3 and any(m.exists() for m in (root / rel[0] / rel[1] / "results",
                                                      root / rel[0] / rel[1] / ".hydra")):
            continue   # a folder inside a run folder, not a run of its own
        variant, seed, tag = _identity(d, rel)
        results = {}
        res_dir = d / "results"
        if res_dir.is_dir():
            for f in sorted(res_dir.iterdir()):
                if (m := pat.match(f.name)) and f.is_file():
                    results[m.group(1)] = f
        runs.append(Run(variant, seed, d, tag, results, _read_status(d)))
    return runs


def discover_datasets(root: str | Path, ckpt: str = "last", align: str = "lsqr") -> list[str]:
    return sorted({d for r in discover_runs(root, ckpt, align) for d in r.results})


# --- what the sweep expected ---------------------------------------------------------------------
def expected_runs(root: str | Path, config_dir: str | Path | None = None) -> set[tuple[str, str]] | None:
    """(variant, seed) pairs a Hydra multirun will produce, from its ``multirun.yaml`` (the sweep
    overrides ``+experiment=a,b seed=1,2`` and ``hydra.sweeper.params``); None when unknown."""
    f = Path(root) / "multirun.yaml"
    if not f.is_file():
        return None
    try:
        from hydra.core.override_parser.overrides_parser import OverridesParser

        if config_dir is None:
            from kbr.config import CONFIG_DIR as config_dir
        cfg = yaml.safe_load(f.read_text()) or {}
        hydra_cfg = cfg.get("hydra") or {}
        lines = list((hydra_cfg.get("overrides") or {}).get("task") or [])
        lines += [f"{k}={v}" for k, v in ((hydra_cfg.get("sweeper") or {}).get("params") or {}).items()]
        values: dict[str, list[str]] = {}
        for o in OverridesParser.create().parse_overrides(lines):
            key = o.key_or_group
            if key in ("experiment", "variant", "seed"):
                values[key] = (list(o.sweep_string_iterator()) if o.is_sweep_override()
                               else [o.get_value_element_as_str()])
        default_variant, default_seed = str(cfg.get("variant", "base")), cfg.get("seed", 0)

        def variant_of(exp: str | None) -> str:
            if exp is None:
                return default_variant
            data = yaml.safe_load((Path(config_dir) / "experiment" / f"{exp}.yaml").read_text()) or {}
            return str(data.get("variant", default_variant))

        exps = values.get("experiment", [None])
        out = set()
        for exp, seed in product(exps, values.get("seed", [default_seed])):
            for variant in values.get("variant", [variant_of(exp)]):
                out.add((variant, seed_name(seed)))
        return out
    except Exception as e:  # noqa: BLE001 - an unusual sweep must not stop the table
        log.debug("could not expand the sweep of %s: %s", f, e)
        return None


def _describe_status(run: Run) -> str:
    st = run.status or {}
    status = str(st.get("status", "")).upper()
    if status == "FAILED":
        return f"job FAILED: {st.get('error', 'no message')}"
    if status == "RUNNING":
        where = f" on {st['host']}" if st.get("host") else ""
        since = f" {st['started']}" if st.get("started") else ""
        return f"job started{since}{where}, no results yet: still running, or killed before it finished"
    if status == "COMPLETED":
        return "job completed without writing these results"
    return "no results yet (running, failed or not evaluated)"


def sweep_status(runs: list[Run], datasets: list[str], ckpt: str, align: str,
                 expected: set[tuple[str, str]] | None = None) -> list[str]:
    """Human-readable lines for everything that is missing, one per run (or expected job)."""
    out = []
    for r in runs:
        absent = [d for d in datasets if d not in r.results]
        if not absent:
            continue
        if len(absent) == len(datasets):
            out.append(f"{r.label}: {_describe_status(r)}")
        else:
            names = ", ".join(f"{d}_{ckpt}_{align}.yaml" for d in absent)
            out.append(f"{r.label}: missing {names}")
    if expected:
        have = {(r.variant, r.seed) for r in runs}
        for variant, seed in sorted(expected - have):
            out.append(f"{variant}/{seed}: not started (expected by the sweep; no job folder yet)")
    return out


# --- the table -----------------------------------------------------------------------------------


def write_job_status(output_dir: str | Path, status: str, error: str | None = None) -> Path:
    """``<output_dir>/job_status.yaml``: RUNNING (with host and SLURM ids), COMPLETED or FAILED + error."""
    info = {"status": status, "host": socket.gethostname(),
            "time": _dt.datetime.now().isoformat(timespec="seconds")}
    for key, env in (("slurm_job_id", "SLURM_JOB_ID"), ("slurm_array_job_id", "SLURM_ARRAY_JOB_ID"),
                     ("slurm_array_task_id", "SLURM_ARRAY_TASK_ID"), ("slurm_restart_count", "SLURM_RESTART_COUNT"),
                     ("slurm_procid", "SLURM_PROCID")):
        if os.environ.get(env):
            info[key] = os.environ[env]
    if status == "RUNNING":
        info["started"] = info["time"]
    if error:
        info["error"] = error[:2000]
    return atomic_write_text(Path(output_dir) / JOB_STATUS_FILE, yaml.safe_dump(info, sort_keys=False))
