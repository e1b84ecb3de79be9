"""`kbr-aggregate ROOT`: multi-task Rank/Δ tables over variants and seeds.

  kbr-aggregate SWEEP                              # print the table (also while jobs run)
  kbr-aggregate SWEEP --write                      # (re)write SWEEP/rank_delta.{md,csv}
  kbr-aggregate SWEEP --with-published             # + the paper's per-seed results, rows `KBR paper: ...`
  kbr-aggregate SWEEP --slurm-after auto           # sbatch `--write` to run after the sweep's SLURM jobs
  kbr-aggregate SWEEP --slurm-after 123,456 --dry-run --sbatch-arg=--partition=cpu

Settings not given on the command line are taken from the sweep's own callback
(``SWEEP/multirun.yaml``: ``hydra.callbacks.aggregate``), so ``--write`` rebuilds the same table
the jobs write; without one: the paper's datasets (KEZ, MC, SYNS val) and metrics.
"""
from __future__ import annotations

import argparse
import logging
import shlex
import subprocess
import sys
from pathlib import Path


from kbr.io import atomic_write_text
from kbr.sweep.render import to_csv, to_latex, to_markdown, to_text
from kbr.sweep.settings import resolve_settings
from kbr.sweep.slurm import submit_after_sweep
from kbr.sweep.table import PAPER_DATASETS, aggregate
from kbr.sweep.write import write_sweep_table


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kbr-aggregate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", help="folder with <variant>[/<tag>]/<seed>/results/<dataset>_<ckpt>_<align>.yaml")
    p.add_argument("--datasets", nargs="+", help="datasets of the table; 'all': every dataset found "
                                                 f"(default: the sweep's, else {' '.join(PAPER_DATASETS)})")
    p.add_argument("--metrics", nargs="+", help="metrics of each dataset (default: the sweep's, else AbsRel, F-Score (10), δ.25)")
    p.add_argument("--ckpt", help="which checkpoint's results: the <ckpt> of the results file names, e.g. last, "
                                   "best (default: the sweep's, else last)")
    p.add_argument("--align", help="which alignment's results: lsqr, median, ... (default: the sweep's, else lsqr)")
    p.add_argument("--baseline", help="variant that Δ is relative to (default: the sweep's, else base)")
    p.add_argument("--variants", nargs="+", help="only these variants, in this order (default: every variant found)")
    p.add_argument("--lower-better", nargs="+", default=[], metavar="METRIC",
                   help="metrics the platform does not know where lower is better (default: none)")
    p.add_argument("--higher-better", nargs="+", default=[], metavar="METRIC",
                   help="metrics the platform does not know where higher is better (default: none)")
    p.add_argument("--with-published", nargs="?", const=True, default=None, metavar="DIR",
                   help="add the published KBR results (shipped with kbr, or DIR in the same layout) "
                        "(default: the sweep's, else off)")
    p.add_argument("--csv", metavar="PATH", help="also write the table as CSV to PATH (default: not written)")
    p.add_argument("--markdown", metavar="PATH", help="also write the table as Markdown to PATH (default: not written)")
    p.add_argument("--latex", metavar="PATH", help="also write the table as LaTeX to PATH (default: not written)")
    p.add_argument("--write", action="store_true",
                   help="write ROOT/rank_delta.{md,csv} for the whole sweep (under the sweep lock; also with no "
                        "results yet) (default: print only)")
    p.add_argument("--wandb", action="store_true", help="with --write: also log the table to the sweep's W&B "
                                                        "summary run (honours WANDB_MODE) (default: off)")
    p.add_argument("--wandb-project", default=None, help="with --wandb: the W&B project (default: the sweep's logger.project, else kbr)")
    p.add_argument("--slurm-after", metavar="auto|JOBID[,JOBID]",
                   help="submit `kbr-aggregate ROOT --write` as a SLURM job that starts when these jobs "
                        "end (afterany); 'auto': the ids submitit recorded under ROOT/.submitit (default: off)")
    p.add_argument("--sbatch-arg", action="append", default=[], metavar="ARG",
                   help="extra sbatch argument for --slurm-after (repeatable), e.g. --sbatch-arg=--partition=cpu "
                        "(default: none)")
    p.add_argument("--dry-run", action="store_true",
                   help="with --slurm-after: print the sbatch command only (default: submit it)")
    return p


# --- the sweep's own settings --------------------------------------------------------------------
def _passthrough(args: argparse.Namespace, s: dict) -> list[str]:
    """The options of this call that the dependent job must repeat."""
    out = []
    for flag, key in (("--datasets", "datasets"), ("--metrics", "metrics"), ("--variants", "variants"),
                      ("--lower-better", "lower_better"), ("--higher-better", "higher_better")):
        if getattr(args, key):
            out += [flag, *getattr(args, key)]
    for flag, key in (("--ckpt", "ckpt"), ("--align", "align"), ("--baseline", "baseline"),
                      ("--wandb-project", "wandb_project")):
        if getattr(args, key):
            out += [flag, getattr(args, key)]
    if args.with_published is True:
        out.append("--with-published")
    elif args.with_published:
        out += ["--with-published", str(args.with_published)]
    if args.wandb or s["sweep_uses_wandb"]:
        out.append("--wandb")
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s")
    s = resolve_settings(args)
    if args.slurm_after:
        try:
            cmd, out = submit_after_sweep(args.root, args.slurm_after, _passthrough(args, s), args.sbatch_arg,
                                          dry_run=args.dry_run)
        except (FileNotFoundError, ValueError) as e:
            print(f"kbr-aggregate: error: {e}", file=sys.stderr)
            return 2
        except (OSError, subprocess.CalledProcessError) as e:
            err = getattr(e, "stderr", "") or e
            print(f"kbr-aggregate: error: sbatch failed: {err}", file=sys.stderr)
            return 2
        print(shlex.join(cmd))
        if out:
            print(f"submitted aggregation job {out}: it writes {Path(args.root) / 'rank_delta.md'} "
                  "when the sweep's jobs have ended")
        return 0
    directions = {m: True for m in args.lower_better} | {m: False for m in args.higher_better}
    try:
        if args.write:
            wandb = {"project": s["wandb_project"], "entity": s["wandb_entity"]} if args.wandb else None
            table = write_sweep_table(args.root, s["metrics"], s["datasets"], s["ckpt"], s["align"], s["baseline"],
                                      with_published=s["with_published"], directions=directions, wandb=wandb)
            if table is None:
                print(f"no results yet; wrote {Path(args.root) / 'rank_delta.md'} with what is missing",
                      file=sys.stderr)
                return 0
        else:
            table = aggregate(args.root, s["datasets"], s["metrics"], s["ckpt"], s["align"], s["baseline"],
                              args.variants, directions, with_published=s["with_published"],
                              drop_absent_metrics=not s["explicit_metrics"])
    except (FileNotFoundError, KeyError, ValueError, TimeoutError) as e:
        print(f"kbr-aggregate: error: {e.args[0] if e.args else e}", file=sys.stderr)
        return 2
    print(to_text(table))
    if table.missing:
        print(f"{len(table.missing)} missing entries (see the warnings above)", file=sys.stderr)
    for path, fn in ((args.csv, to_csv), (args.markdown, to_markdown), (args.latex, to_latex)):
        if path:
            atomic_write_text(path, fn(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
