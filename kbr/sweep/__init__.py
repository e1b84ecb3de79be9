"""Sweeps: the runs of a sweep folder (:mod:`.runs`), their Rank/Δ table (:mod:`.table`) and its
renderings (:mod:`.render`), the locked rebuild of ``rank_delta.{md,csv}`` (:mod:`.write`), the Hydra
callbacks that keep it current (:mod:`.callbacks`), its copy on W&B (:mod:`.summary`) and the SLURM
job that rebuilds it after the sweep (:mod:`.slurm`)."""
from kbr.sweep.render import to_csv, to_latex, to_markdown, to_text
from kbr.sweep.runs import Run, discover_datasets, discover_runs, read_results
from kbr.sweep.table import PAPER_DATASETS, PAPER_METRICS, PUBLISHED_ROOT, Table, aggregate
from kbr.sweep.write import sweep_lock, write_sweep_table

__all__ = ["Run", "Table", "aggregate", "discover_datasets", "discover_runs", "read_results", "sweep_lock",
           "to_csv", "to_latex", "to_markdown", "to_text", "write_sweep_table", "PAPER_DATASETS", "PAPER_METRICS",
           "PUBLISHED_ROOT"]
