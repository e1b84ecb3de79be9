"""Hydra callback: when a multirun ends, aggregate its runs into a Rank/Δ table."""
from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from kbr.aggregate import aggregate, read_results, to_csv, to_markdown, to_text
from kbr.io import atomic_write_text

log = logging.getLogger(__name__)


def discover_datasets(root: Path, ckpt: str, align: str) -> list[str]:
    pat = re.compile(rf"^(.*)_{re.escape(ckpt)}_{re.escape(align)}\.yaml$")
    names = {m.group(1) for f in root.glob("*/*/results/*.yaml") if (m := pat.match(f.name))}
    return sorted(names)


class AggregateSweep(Callback):
    """Writes ``rank_delta.md``/``rank_delta.csv`` into the sweep folder and, when the jobs logged to
    W&B, a ``rank_delta`` Table in a summary run of the same group. Seeds of one variant are
    grouped; Δ is relative to ``baseline`` (the full model) when it ran."""

    def __init__(self, metrics: list[str], ckpt: str = "last", align: str = "lsqr", baseline: str = "base",
                 filename: str = "rank_delta"):
        self.metrics, self.ckpt, self.align = list(metrics), ckpt, align
        self.baseline, self.filename = baseline, filename

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        root = Path(config.hydra.sweep.dir)
        try:
            self.write(root, config)
        except Exception as e:  # noqa: BLE001 - a failed summary must not fail a finished sweep
            log.error("Could not aggregate the sweep in %s: %s", root, e)

    def write(self, root: Path, config: DictConfig | None = None) -> Path | None:
        datasets = discover_datasets(root, self.ckpt, self.align)
        if not datasets:
            log.warning("no results files under %s: nothing to aggregate", root)
            return None
        sample = read_results(next(root.glob(f"*/*/results/{datasets[0]}_{self.ckpt}_{self.align}.yaml")))
        metrics = [m for m in self.metrics if m in sample]
        table = aggregate(root, datasets, metrics, self.ckpt, self.align, self.baseline)
        atomic_write_text(root / f"{self.filename}.csv", to_csv(table))
        md = atomic_write_text(root / f"{self.filename}.md", to_markdown(table))
        log.info("Sweep summary (%s):\n%s", md, to_text(table))
        if config is not None and "wandb" in str(config.get("logger", {}).get("_target_", "")):
            self.log_wandb(table, config)
        return md

    @staticmethod
    def log_wandb(table, config: DictConfig) -> None:
        import os

        import wandb

        from kbr.callbacks import make_wandb_logger

        if os.environ.get("WANDB_MODE") == "disabled":
            return
        logger = make_wandb_logger(project=config.logger.get("project", "kbr"), group=config.get("group"),
                                   name=f"{config.get('group')}-summary", save_dir=str(config.hydra.sweep.dir),
                                   job_type="summary")
        cols = ["variant", "Rank", "Delta"] + [f"{d}/{m}" for d, m in table.columns]
        rows = [[v, float(table.rank[i]), float(table.delta[i]), *map(float, table.mean[i])]
                for i, v in enumerate(table.variants)]
        logger.experiment.log({"rank_delta": wandb.Table(columns=cols, data=rows)})
        wandb.finish()
