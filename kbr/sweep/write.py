"""(Re)writing a sweep folder's ``rank_delta.{md,csv}`` under one lock, atomically, in any sweep state."""
from __future__ import annotations

import logging
from pathlib import Path

from kbr.io import atomic_write_text, file_lock
from kbr.sweep.render import missing_markdown, to_csv, to_markdown, to_text
from kbr.sweep.runs import _describe_status, discover_runs, expected_runs, sweep_status
from kbr.sweep.table import PAPER_METRICS, Table, aggregate

log = logging.getLogger(__name__)

LOCK_FILE = ".rank_delta.lock"


def sweep_lock(root: str | Path, timeout: float = 600.0):
    """The sweep folder's lock (``ROOT/.rank_delta.lock``, :func:`kbr.io.file_lock`), across processes
    and nodes; TimeoutError after ``timeout`` s."""
    return file_lock(Path(root) / LOCK_FILE.removesuffix(".lock"), timeout)


def write_sweep_table(root: str | Path, metrics: list[str] | None = None, datasets: list[str] | None = None,
                      ckpt: str = "last", align: str = "lsqr", baseline: str | None = "base",
                      filename: str = "rank_delta", with_published: bool | str | Path = False,
                      directions: dict[str, bool] | None = None, lock_timeout: float = 600.0,
                      wandb: dict | None = None) -> Table | None:
    """(Re)build ``ROOT/<filename>.{md,csv}`` under the sweep lock, whatever state the sweep is in:
    with no results at all, the markdown says so and lists what is missing. ``wandb`` (keyword
    arguments of :func:`kbr.tracking.log_rank_delta`, e.g. ``{"project": "kbr"}``) also logs the
    table to the sweep's W&B summary run when it changed. Returns the table (None when empty)."""
    root = Path(root)
    metrics = list(metrics or PAPER_METRICS)
    with sweep_lock(root, lock_timeout):
        try:
            table = aggregate(root, datasets, metrics, ckpt, align, baseline, directions=directions,
                              with_published=with_published, drop_absent_metrics=True)
        except FileNotFoundError:
            table = None
        if table is None:
            runs = discover_runs(root, ckpt, align)
            missing = sweep_status(runs, datasets or [], ckpt, align, expected_runs(root))
            if datasets is None:   # no dataset known: every run lacks everything
                missing = [f"{r.label}: {_describe_status(r)}" for r in runs] + \
                          [m for m in missing if "not started" in m]
            md = (f"No results yet under `{root}` (`<variant>/<seed>/results/<dataset>_{ckpt}_{align}.yaml`).\n"
                  + missing_markdown(missing))
            atomic_write_text(root / f"{filename}.csv", "variant,Rank,Delta\n")
            atomic_write_text(root / f"{filename}.md", md)
            for m in missing:
                log.warning("missing results: %s", m)
            log.warning("Sweep %s: no results yet; %d missing entries listed in %s", root, len(missing),
                        root / f"{filename}.md")
            return None
        atomic_write_text(root / f"{filename}.csv", to_csv(table))
        md = atomic_write_text(root / f"{filename}.md", to_markdown(table))
        log.info("Sweep summary (%s):\n%s", md, to_text(table))
        if table.missing:
            log.warning("Sweep %s: %d missing entries (logged above, listed in %s)", root, len(table.missing), md)
        if wandb is not None:
            from kbr.sweep.summary import log_rank_delta

            try:
                log_rank_delta(table, save_dir=root, **wandb)
            except Exception as e:  # noqa: BLE001 - the files are written; W&B is a copy
                log.error("could not log the Rank/Δ table to W&B: %s", e)
    return table
