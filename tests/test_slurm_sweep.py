"""The paper's sweep shape on a real SLURM: a multirun of 2 variants x 2 seeds through
``hydra/launcher=slurm`` (submitit), with one job requeued by hand after its first step checkpoint
and another one cut by a time limit (SIGUSR2 warning -> checkpoint -> submitit requeue). Both resume
in their own folder and finish; the requeued job's weights are bit-identical to the same job run
without interruption; the sweep folder gets its Rank/Δ table.

Slow by nature (SLURM checks time limits every 30 s): about 4-6 minutes on 2 cores.
"""
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from conftest import tiny_overrides
from slurm import job_info, queue_job_ids, require_slurm, requeue, wait_for

pytestmark = pytest.mark.xdist_group("slurm")   # one xdist worker at a time on the single-node cluster

REPO = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent
STEPS = 18   # 3 epochs x 6 batches (the tiny dataset has 6 full batches per epoch)


def _train_overrides(data: Path) -> list[str]:
    # One data-loader worker, as users run: SLURM signals every process of the job, workers included.
    ov = [o for o in tiny_overrides(data, Path("unused")) if not o.startswith(("hydra.run.dir", "logger=", "data.num_workers"))]
    return [*ov, "data.num_workers=1", "logger=none", "trainer.deterministic=true", "trainer.max_epochs=3", "+trainer.limit_train_batches=6",
            "checkpoint_every_n_steps=2"]


def _env() -> dict:
    # One thread everywhere: the SLURM jobs and the local reference run reduce in the same order.
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "WANDB_MODE": "disabled",
            "PYTHONPATH": f"{TESTS}{os.pathsep}{REPO}"}


def _job_dirs(sweep: Path) -> dict[str, Path]:
    """SLURM array task id -> run folder, from the job_status.yaml each job writes when it starts."""
    out = {}
    for f in sweep.glob("*/*/job_status.yaml"):
        info = yaml.safe_load(f.read_text()) or {}
        if "slurm_array_task_id" in info:
            out[str(info["slurm_array_task_id"])] = f.parent
    return out


def _step(run: Path) -> int:
    ck = run / "checkpoints" / "last.ckpt"
    if not ck.is_file():
        return -1
    try:
        return int(torch.load(ck, map_location="cpu", weights_only=False)["global_step"])
    except Exception:   # being replaced right now
        return -1


def _running(sweep: Path, tasks: set[str]) -> dict[str, Path] | None:
    d = _job_dirs(sweep)
    return d if tasks <= set(d) else None


def test_slurm_sweep_survives_requeue_and_time_limit(tiny_synthetic, tmp_path):
    require_slurm()
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, str(REPO / "train.py"), "-m", "+experiment=kbr,ablate_araug", "seed=0,1",
           *_train_overrides(tiny_synthetic), "+callbacks.slow._target_=train_hooks.SleepPerStep",
           "+callbacks.slow.seconds=3", f"hydra.sweep.dir={sweep}", "hydra/launcher=slurm",
           "hydra.launcher.timeout_min=20", "hydra.launcher.signal_delay_s=10", "hydra.launcher.max_num_timeout=4",
           "hydra.launcher.cpus_per_task=1", "hydra.launcher.mem_gb=2", "hydra.launcher.array_parallelism=2"]
    t0 = time.time()
    launcher = subprocess.Popen(cmd, cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        dirs = wait_for(lambda: _running(sweep, {"0", "1"}), 240, "two running jobs")
        array_id = next(j.split("_")[0] for j in queue_job_ids() if "_" in j)
        # Job 0: requeued by hand once it has written its first step checkpoint.
        wait_for(lambda: _step(dirs["0"]) >= 2, 240, "job 0's first step checkpoint")
        requeued_at = _step(dirs["0"])
        requeue(f"{array_id}_0")
        # Job 1: its time limit shrinks to 1 minute; SLURM warns with SIGUSR2 10 s before it.
        wait_for(lambda: _step(dirs["1"]) >= 2, 240, "job 1's first step checkpoint")
        subprocess.run(["scontrol", "update", f"JobId={array_id}_1", "TimeLimit=1"], check=True)
        out, _ = launcher.communicate(timeout=1200)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            subprocess.run(["scancel", *queue_job_ids()], check=False)
    wall = time.time() - t0
    assert launcher.returncode == 0, out[-4000:]

    dirs = _job_dirs(sweep)
    assert set(dirs) == {"0", "1", "2", "3"}
    for run in dirs.values():
        assert _step(run) == STEPS
        res = yaml.safe_load((run / "results" / "synthetic_last_lsqr.yaml").read_text())
        assert res["AbsRel"] > 0
    # Both interrupted jobs ran again (SLURM restart count) and resumed from their own checkpoints.
    for task in ("0", "1"):
        status = yaml.safe_load((dirs[task] / "job_status.yaml").read_text())
        assert int(status.get("slurm_restart_count", 0)) >= 1, (task, status)
    logs = {t: "".join(p.read_text() for p in sweep.glob(f".submitit/{array_id}_{t}/*.out")) for t in ("0", "1")}
    for task, text in logs.items():
        assert f"Resuming from {dirs[task]}/checkpoints/last.ckpt" in text, (task, text[-3000:])
    assert "received signal" in logs["1"]           # the time-limit warning saved a checkpoint first

    # The requeued job's final weights equal the same job run without interruption (locally).
    ref = tmp_path / "reference"
    overrides = yaml.safe_load((dirs["0"] / ".hydra" / "overrides.yaml").read_text())
    keep = [o for o in overrides if not o.startswith(("hydra", "+callbacks.slow"))]
    p = subprocess.run([sys.executable, str(REPO / "train.py"), *keep, f"hydra.run.dir={ref}"], cwd=tmp_path,
                       env=_env(), capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    a = torch.load(dirs["0"] / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"]
    b = torch.load(ref / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"]
    diff = max((a[k].float() - b[k].float()).abs().max().item() for k in b)
    if diff != 0.0 and os.environ.get("KBR_KEEP_FAILED"):
        import shutil

        shutil.copytree(tmp_path, Path(os.environ["KBR_KEEP_FAILED"]) / f"slurm_{int(time.time())}", symlinks=True)
    assert diff == 0.0, f"requeued job differs from the uninterrupted run by {diff}"

    # The Rank/Δ table of the sweep.
    md = (sweep / "rank_delta.md").read_text()
    assert "| base |" in md and "| no_ar_aug |" in md
    print(f"SLURM sweep: {wall:.0f} s; job 0 requeued at step {requeued_at}; max |dw| vs uninterrupted = {diff}")
