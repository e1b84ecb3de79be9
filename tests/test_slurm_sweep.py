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
from slurm import cancel, job_info, queue_job_ids, require_slurm, requeue, sbatch, wait_for, wait_job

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


def test_two_task_job_keeps_one_set_of_books(tiny_synthetic, tmp_path):
    """One sweep job as 2 SLURM tasks (DDP over gloo on the CPU, one rank per task, 2 data-loader
    workers each): one run folder with one job status, the sweep's table once, written by global rank 0
    only (rank 1's log never mentions the books), and the two ranks trained on distinct batches."""
    require_slurm()
    sweep = tmp_path / "sweep"
    ov = [o for o in _train_overrides(tiny_synthetic) if not o.startswith(("data.num_workers", "trainer.max_epochs",
                                                                          "+trainer.limit_train_batches"))]
    cmd = [sys.executable, str(REPO / "train.py"), "-m", "+experiment=kbr", "seed=0", *ov, "data.num_workers=2",
           "trainer.max_epochs=2", "+trainer.limit_train_batches=3", "trainer.devices=2", "+trainer.strategy=ddp",
           "+callbacks.record._target_=train_hooks.RecordBatches", f"hydra.sweep.dir={sweep}",
           "hydra/launcher=slurm", "hydra.launcher.timeout_min=15", "hydra.launcher.cpus_per_task=1",
           "hydra.launcher.mem_gb=2"]
    p = subprocess.run(cmd, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, (p.stdout + p.stderr)[-4000:]
    statuses = list(sweep.glob("**/job_status.yaml"))
    assert len(statuses) == 1, statuses
    run = statuses[0].parent
    status = yaml.safe_load(statuses[0].read_text())
    assert status["status"] == "COMPLETED" and status.get("slurm_job_id") and status["slurm_procid"] == "0", status
    assert len(list(sweep.glob("**/rank_delta.md"))) == 1 and (sweep / "rank_delta.md").is_file()
    assert _step(run) == 6   # 3 steps per epoch on each rank, 2 epochs
    # Each task's own log: both ranks trained, only rank 0 kept the books.
    logs = {t: "".join(f.read_text() for f in sweep.glob(f".submitit/*/*_{t}_log.out")) for t in (0, 1)}
    assert all(logs.values()), list(sweep.glob(".submitit/*/*"))
    assert "Sweep summary" in logs[0] and "Sweep summary" not in logs[1]
    batches = {r: [line.split() for line in (run / f"batches_rank{r}.txt").read_text().splitlines()] for r in (0, 1)}
    assert len(batches[0]) == len(batches[1]) == 6
    for epoch in ("0", "1"):
        # The sampler's items (redraws aside: a replacement may come from anywhere in its group).
        seen = [{i for e, *idx in batches[r] if e == epoch for i in idx if not i.endswith("r")} for r in (0, 1)]
        assert len(seen[0]) >= 3 and len(seen[1]) >= 3 and not seen[0] & seen[1], (epoch, seen)


def test_plain_sbatch_job_resumes_after_requeue_and_warning(tiny_synthetic, tmp_path):
    """docker/kbr.sbatch without a container (KBR_PYTHON), 2 data-loader workers, on the real SLURM:
    `scontrol requeue` once its first step checkpoint is written, then the USR2 warning (what
    --signal=USR2@300 sends before the time limit; kbr saves last.ckpt after the step and requeues
    the job itself). The job runs three
    times in one run folder, resumes twice and ends bit-identical to an uninterrupted run."""
    require_slurm()
    runs = tmp_path / "runs"
    slow = ["+callbacks.slow._target_=train_hooks.SleepPerStep", "+callbacks.slow.seconds=3"]
    env = {**_env(), "KBR_PYTHON": sys.executable, "KBR_RUNS": str(runs), "KBR_CACHE": str(tmp_path / "cache")}
    # Two data-loader workers (the sweep test above runs one): the reference below runs with one.
    two = [o.replace("data.num_workers=1", "data.num_workers=2") for o in _train_overrides(tiny_synthetic)]
    jid = sbatch("--gpus-per-node=0", "--cpus-per-task=2", "--mem=3G", "--time=20", "-o", f"{tmp_path}/%j.out",
                 str(REPO / "docker" / "kbr.sbatch"), *two, *slow, cwd=tmp_path, env=env)
    try:
        run = wait_for(lambda: next(iter((runs / "sbatch").glob("kbr-*")), None), 120, "the run folder")
        wait_for(lambda: _step(run) >= 2, 240, "the first step checkpoint")
        requeue(jid)
        wait_for(lambda: job_info(jid)["Restarts"] == "1" and job_info(jid)["JobState"] == "RUNNING", 120,
                 "the requeued job to run")
        wait_for(lambda: _step(run) >= 8, 240, "a step checkpoint of the resumed job")
        cancel(jid, signal="USR2")
        wait_for(lambda: job_info(jid)["Restarts"] == "2", 120, "the job to requeue itself after the warning")
        state = wait_job(jid, timeout=600)
    finally:
        subprocess.run(["scancel", jid], check=False)
    log = (tmp_path / f"{jid}.out").read_text()
    assert state == "COMPLETED", log[-4000:]
    assert [p.name for p in (runs / "sbatch").iterdir()] == [run.name]
    assert log.count(f"Resuming from {run}/checkpoints/last.ckpt") == 2, log[-4000:]
    assert "requeued SLURM job" in log
    assert _step(run) == STEPS and (run / "results" / "synthetic_last_lsqr.yaml").is_file()

    ref = tmp_path / "reference"
    p = subprocess.run([sys.executable, str(REPO / "train.py"), *_train_overrides(tiny_synthetic),
                        f"hydra.run.dir={ref}"], cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    a = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"]
    b = torch.load(ref / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"]
    diff = max((a[k].float() - b[k].float()).abs().max().item() for k in b)
    assert diff == 0.0, f"the requeued sbatch job differs from the uninterrupted run by {diff}"
