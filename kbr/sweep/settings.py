"""The table settings of a sweep: what its own callback wrote into ``SWEEP/multirun.yaml``, so that a
later ``kbr-aggregate SWEEP --write`` rebuilds the same table the jobs write."""
from __future__ import annotations

import argparse
from pathlib import Path

import yaml

from kbr.sweep.table import PAPER_DATASETS, PAPER_METRICS

_SETTINGS = ("datasets", "metrics", "ckpt", "align", "baseline", "with_published")


def sweep_settings(root: str | Path) -> dict:
    """``hydra.callbacks.aggregate`` and ``logger`` of ``ROOT/multirun.yaml`` (empty when absent)."""
    f = Path(root) / "multirun.yaml"
    if not f.is_file():
        return {}
    try:
        cfg = yaml.safe_load(f.read_text()) or {}
    except yaml.YAMLError:
        return {}
    cb = ((cfg.get("hydra") or {}).get("callbacks") or {}).get("aggregate") or {}
    out = {k: cb[k] for k in _SETTINGS if cb.get(k) is not None}
    if cb:
        out["callback"] = True
    logger = cfg.get("logger") or {}
    if "wandb" in str(logger.get("_target_", "")):
        out["wandb_project"] = logger.get("project") or "kbr"
        out["wandb_entity"] = logger.get("entity")
    return out


def resolve_settings(args: argparse.Namespace) -> dict:
    sweep = sweep_settings(args.root)
    s = {k: getattr(args, k) if getattr(args, k) is not None else sweep.get(k) for k in _SETTINGS}
    if s["datasets"] is None:
        s["datasets"] = None if sweep.get("callback") else list(PAPER_DATASETS)
    if s["datasets"] in (["all"], "all"):
        s["datasets"] = None
    s["metrics"] = list(s["metrics"] or PAPER_METRICS)
    s["ckpt"], s["align"] = s["ckpt"] or "last", s["align"] or "lsqr"
    s["baseline"] = s["baseline"] or "base"
    s["with_published"] = s["with_published"] or False
    s["wandb_project"] = args.wandb_project or sweep.get("wandb_project") or "kbr"
    s["wandb_entity"] = sweep.get("wandb_entity")
    s["sweep_uses_wandb"] = "wandb_project" in sweep
    s["explicit_metrics"] = args.metrics is not None
    return s
