"""Hydra callbacks: one run folder per override set, and keep a multirun's Rank/Δ table up to date, whatever happens to its jobs.

The table (``<sweep>/rank_delta.{md,csv}``) is rebuilt

- at the end of *every* job (``on_job_end``, which Hydra runs inside the job's own process: on a
  SLURM node too, through submitit, and also when the job failed), under a file lock with atomic
  writes, so that concurrent jobs never clash and a reader never sees half a table;
- when the multirun ends (``on_multirun_end``, in the launching process, if it is still alive);
- at any time with ``kbr-aggregate SWEEP --write`` (also as a SLURM job that runs after the sweep:
  ``kbr-aggregate SWEEP --slurm-after auto``, or ``slurm_after: true`` here).

Each job also records its state in ``<job>/job_status.yaml`` (RUNNING with host and SLURM id at
the start, then COMPLETED or FAILED with the error), which the table's missing list reports.
"""
from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Any

import yaml
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from kbr.config import SWEPT_KEYS_FILE, swept_keys
from kbr.io import atomic_write_text, is_writable_dir
from kbr.sweep.provenance import record_provenance
from kbr.sweep.runs import write_job_status
from kbr.sweep.slurm import submit_after_sweep
from kbr.sweep.table import PAPER_METRICS
from kbr.sweep.write import sweep_lock, write_sweep_table
from kbr.tracking import is_multirun

log = logging.getLogger(__name__)

__all__ = ["AggregateSweep", "RecordSweptKeys", "is_global_rank_zero"]


def is_global_rank_zero(environ=os.environ) -> bool:
    """False in the other tasks of a multi-task SLURM job (one task per DDP rank, each running the
    Hydra job and so its callbacks) and in DDP ranks > 0: only rank 0 writes the job status, the
    table and the W&B summary, once, when its own job (evaluation included) is done."""
    for key in ("RANK", "SLURM_PROCID"):
        value = environ.get(key, "")
        if value.isdigit():
            return int(value) == 0
    return True


class AggregateSweep(Callback):
    """Writes ``<filename>.md``/``<filename>.csv`` into the sweep folder after every job and at the
    end of the multirun and, when the jobs log to W&B, the table to the sweep's summary run (same
    group as the jobs: the sweep folder's name). Seeds of one variant are grouped; Δ is relative
    to ``baseline`` (the full model) when it ran. ``datasets=None``: every dataset found.
    ``slurm_after``: the first job that starts on SLURM also submits ``kbr-aggregate SWEEP --write``
    as a job that runs after the whole array (``--dependency=afterany``)."""

    def __init__(self, metrics: list[str] | None = None, ckpt: str = "last", align: str = "lsqr",
                 baseline: str = "base", filename: str = "rank_delta", datasets: list[str] | None = None,
                 with_published: bool = False, every_job: bool = True, lock_timeout: float = 600.0,
                 slurm_after: bool = False, sbatch_args: list[str] | None = None, report: bool = True):
        self.metrics = list(metrics or PAPER_METRICS)
        self.ckpt, self.align, self.baseline, self.filename = ckpt, align, baseline, filename
        self.datasets = list(datasets) if datasets else None
        self.with_published, self.every_job, self.lock_timeout = bool(with_published), every_job, lock_timeout
        self.slurm_after, self.sbatch_args = slurm_after, list(sbatch_args or [])
        self.report = report

    # --- Hydra hooks ---------------------------------------------------------------------------
    def on_job_start(self, config: DictConfig, **kwargs: Any) -> None:
        if not is_multirun(OmegaConf.select(config, "hydra.mode")) or not is_global_rank_zero():
            return
        try:
            write_job_status(config.hydra.runtime.output_dir, "RUNNING")
            if self.slurm_after and os.environ.get("SLURM_JOB_ID"):
                self._submit_after(Path(config.hydra.sweep.dir), config)
        except Exception as e:  # noqa: BLE001 - bookkeeping must never stop a job
            log.warning("could not record the job status: %s", e)

    def on_job_end(self, config: DictConfig, job_return: Any = None, **kwargs: Any) -> None:
        if not is_multirun(OmegaConf.select(config, "hydra.mode")) or not is_global_rank_zero():
            return
        root = Path(config.hydra.sweep.dir)
        try:
            status, error = "COMPLETED", None
            if job_return is not None:
                status = getattr(getattr(job_return, "status", None), "name", "COMPLETED")
                if status == "FAILED":
                    try:
                        job_return.return_value
                    except BaseException as e:  # noqa: BLE001 - the job's own exception, re-raised by Hydra
                        error = f"{type(e).__name__}: {e}"
            write_job_status(config.hydra.runtime.output_dir, status, error)
        except Exception as e:  # noqa: BLE001
            log.warning("could not record the job status: %s", e)
        if self.every_job:
            self._write_safely(root, config)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        root = Path(config.hydra.sweep.dir)
        self._write_safely(root, config)
        if self.report:
            self._report_safely(root, config)

    def _report_safely(self, root: Path, config: DictConfig | None) -> None:
        """``kbr-report SWEEP --out SWEEP/report`` with this table's settings, and its figures and
        significance tables on the W&B summary run when the jobs log to W&B."""
        try:
            from kbr.report.build import build_report
            from kbr.report.wandb_report import log_report_to_summary_run, write_report_spec

            with sweep_lock(root, self.lock_timeout):
                rep = build_report(root, root / "report", datasets=self.datasets, metrics=self.metrics,
                                   ckpt=self.ckpt, align=self.align, baseline=self.baseline,
                                   with_published=self.with_published or None, drop_absent_metrics=True)
                write_report_spec(rep)
            log.info("Sweep report: %s", root / "report" / "index.html")
            wb = self.wandb_settings(config)
            if wb is not None:
                log_report_to_summary_run(rep, **wb)
        except Exception as e:  # noqa: BLE001 - the report is a view of the results, never a reason to fail
            log.error("Could not build the sweep report in %s: %s", root / "report", e)

    # --- work ----------------------------------------------------------------------------------
    def _write_safely(self, root: Path, config: DictConfig | None) -> None:
        try:
            self.write(root, config)
        except Exception as e:  # noqa: BLE001 - a failed summary must not fail a job or the sweep
            log.error("Could not aggregate the sweep in %s: %s", root, e)

    def write(self, root: Path, config: DictConfig | None = None) -> Path | None:
        """Rebuild the table in ``root``; returns the markdown file."""
        table = write_sweep_table(root, self.metrics, self.datasets, self.ckpt, self.align, self.baseline,
                                  self.filename, self.with_published, lock_timeout=self.lock_timeout,
                                  wandb=self.wandb_settings(config))
        md = Path(root) / f"{self.filename}.md"
        return md if table is not None or md.is_file() else None

    @staticmethod
    def wandb_settings(config: DictConfig | None) -> dict | None:
        """``log_rank_delta`` arguments when the jobs log to W&B, else None."""
        if config is None:
            return None
        logger = OmegaConf.select(config, "logger")
        if not logger or "wandb" not in str(logger.get("_target_", "")):
            return None
        return {"project": logger.get("project") or "kbr", "entity": logger.get("entity")}

    def _submit_after(self, root: Path, config: DictConfig | None = None) -> None:
        array_id = os.environ.get("SLURM_ARRAY_JOB_ID") or os.environ["SLURM_JOB_ID"]
        marker = root / ".submitit" / f"aggregate_after_{array_id}"
        with sweep_lock(root, self.lock_timeout):
            if marker.exists():
                return
            extra = ["--wandb"] if self.wandb_settings(config) else []
            cmd, out = submit_after_sweep(root, [array_id], extra, sbatch_args=self.sbatch_args)
            log.info("submitted the aggregation job %s (runs after SLURM job %s): %s", out, array_id, " ".join(cmd))
            atomic_write_text(marker, " ".join(cmd) + "\n" + (out or ""))


class RecordSweptKeys(Callback):
    """Writes the keys the multirun sweeps into ``<sweep>/.swept_keys`` before any job starts, so
    that ``${kbr.run_tag:...}`` gives every distinct override set its own run folder: without it,
    ``model.lr=1e-4,3e-4`` with one seed would share ``<variant>/<seed>`` and the second job would
    resume the first one's finished checkpoint."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        root = Path(config.hydra.sweep.dir)
        if not is_writable_dir(root):   # also False for a path under or at a file
            # The first thing a multirun writes: stop before any job starts, with one line.
            print(f"kbr-train: error: sweep folder {root} is not a writable folder (hydra.sweep.dir, "
                  "from KBR_LOG_DIR or outputs/); expected one this user can create and write to", file=sys.stderr)
            raise SystemExit(2)
        keys = swept_keys(OmegaConf.to_container(config.hydra.overrides.task))
        atomic_write_text(root / SWEPT_KEYS_FILE, yaml.safe_dump(sorted(set(keys))))
        record_provenance(root)

