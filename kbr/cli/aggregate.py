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
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import yaml

from kbr.aggregate import (PAPER_DATASETS, PAPER_METRICS, aggregate, to_csv, to_latex, to_markdown, to_text,
                           write_sweep_table)
from kbr.io import atomic_write_text

DEFAULT_METRICS = PAPER_METRICS
_SETTINGS = ("datasets", "metrics", "ckpt", "align", "baseline", "with_published")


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
    s["metrics"] = list(s["metrics"] or DEFAULT_METRICS)
    s["ckpt"], s["align"] = s["ckpt"] or "last", s["align"] or "lsqr"
    s["baseline"] = s["baseline"] or "base"
    s["with_published"] = s["with_published"] or False
    s["wandb_project"] = args.wandb_project or sweep.get("wandb_project") or "kbr"
    s["wandb_entity"] = sweep.get("wandb_entity")
    s["sweep_uses_wandb"] = "wandb_project" in sweep
    s["explicit_metrics"] = args.metrics is not None
    return s


# --- SLURM: aggregate after the sweep ------------------------------------------------------------
_JOB_DIR = re.compile(r"^(\d+)(?:_(\d+))?$")
_SUBMITTED = re.compile(r"^(\d+)(?:_(\d+))?_submitted\.pkl$")


def submitit_job_ids(sweep: str | Path) -> list[str]:
    """SLURM job ids of a hydra-submitit-launcher sweep, from what submitit leaves in
    ``SWEEP/.submitit/`` (the launcher's default ``submitit_folder`` is ``${hydra.sweep.dir}/.submitit/%j``):
    one folder per job, named ``<array id>_<task>`` (job arrays, i.e. sweeps of several jobs) or
    ``<job id>``, holding ``<id>_submitted.pkl``. Returns the array ids (one id waits for a whole
    array), in order, each once."""
    folder = Path(sweep) / ".submitit"
    if not folder.is_dir():
        return []
    ids: dict[str, None] = {}
    for p in sorted(folder.rglob("*")):
        m = (_JOB_DIR.match(p.name) if p.is_dir() else _SUBMITTED.match(p.name))
        if m:
            ids[m.group(1)] = None
    return sorted(ids, key=int)


def active_job_ids(ids: list[str], runner=subprocess.run) -> list[str]:
    """The ids SLURM still knows as pending or running (``squeue``); all of them when ``squeue``
    is not available. An old, purged id would make sbatch refuse the dependency."""
    if runner is subprocess.run and shutil.which("squeue") is None:
        return list(ids)
    out = []
    for i in ids:
        try:
            r = runner(["squeue", "--noheader", "--format=%i", f"--jobs={i}"], capture_output=True, text=True)
        except OSError:
            return list(ids)
        if r.returncode == 0 and (r.stdout or "").strip():
            out.append(i)
    return out


def aggregate_command(sweep: str | Path, extra_args: list[str] | tuple[str, ...] = (),
                      python: str | None = None) -> list[str]:
    """The command the dependent job runs: this interpreter's ``kbr.cli.aggregate SWEEP --write``."""
    return [python or sys.executable, "-m", "kbr.cli.aggregate", str(Path(sweep).resolve()), "--write", *extra_args]


def build_sbatch_command(sweep: str | Path, job_ids: list[str], extra_args: list[str] | tuple[str, ...] = (),
                         sbatch_args: list[str] | tuple[str, ...] = (), python: str | None = None) -> list[str]:
    """``sbatch --dependency=afterany:<id>:<id> ... --wrap "<python> -m kbr.cli.aggregate SWEEP --write ..."``:
    a one-CPU job that runs when every listed job has ended, however it ended (at once without ids)."""
    ids = [str(i).strip() for i in job_ids if str(i).strip()]
    bad = [i for i in ids if not re.fullmatch(r"\d+(_\d+)?", i)]
    if bad:
        raise ValueError(f"not SLURM job ids: {bad}")
    sweep = Path(sweep).resolve()
    after = [f"--dependency=afterany:{':'.join(ids)}"] if ids else []   # no ids: runs when SLURM starts it
    return ["sbatch", "--parsable", *after, "--job-name=kbr-aggregate", "--ntasks=1", "--cpus-per-task=1", "--mem=4G", "--time=00:30:00",
            f"--output={sweep / 'rank_delta_%j.log'}", *sbatch_args,
            "--wrap", shlex.join(aggregate_command(sweep, extra_args, python))]


def submit_after_sweep(sweep: str | Path, job_ids: list[str] | str = "auto", extra_args: list[str] | tuple[str, ...] = (),
                       sbatch_args: list[str] | tuple[str, ...] = (), dry_run: bool = False,
                       python: str | None = None, runner=subprocess.run) -> tuple[list[str], str | None]:
    """Build (and unless ``dry_run`` run) the sbatch command of :func:`build_sbatch_command`.
    ``job_ids="auto"`` reads them with :func:`submitit_job_ids`. Returns the command and sbatch's
    output (the new job id), None for a dry run. ``extra_args`` go to ``kbr-aggregate``."""
    if job_ids == "auto" or job_ids == ["auto"]:
        ids = submitit_job_ids(sweep)
        if not ids:
            raise FileNotFoundError(f"no submitit job ids under {Path(sweep) / '.submitit'} "
                                    "(not a hydra/launcher=slurm sweep? pass the ids: --slurm-after ID,ID)")
        if not dry_run:
            recorded, ids = ids, active_job_ids(ids, runner)
            if not ids:
                # Nothing left to wait for: the final rebuild still runs on the cluster, at once.
                print(f"kbr-aggregate: every SLURM job of the sweep ({', '.join(recorded)}) has ended: "
                      "the aggregation job waits for none", file=sys.stderr)
    else:
        ids = [i for part in ([job_ids] if isinstance(job_ids, str) else job_ids) for i in str(part).split(",")]
        if not any(i.strip() for i in ids):
            raise ValueError("no SLURM job ids to wait for")
    cmd = build_sbatch_command(sweep, ids, extra_args, sbatch_args, python)
    if dry_run:
        return cmd, None
    r = runner(cmd, capture_output=True, text=True, check=True)
    return cmd, (r.stdout or "").strip()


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
