"""The job that rebuilds a sweep's table after its SLURM jobs end (``sbatch --dependency=afterany``).

The job is a plain ``sbatch --wrap "<python> -m kbr.cli.aggregate SWEEP --write ..."`` command, built
as an argument list (never a shell string) and printed by ``--dry-run``, rather than a submitit job:
submitit would pickle a Python callable into ``.submitit/`` that only the submitting interpreter
and kbr version can load, and the job could not be read, rerun by hand or submitted from a login
node without kbr's Python environment at hand. The job ids to wait for do come from submitit's
folder (:func:`submitit_job_ids`).
"""
from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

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
