"""The sweep's Rank/Δ table is written whatever happens: failed, running and queued jobs."""
import csv
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from hydra.core.utils import JobReturn, JobStatus
from hydra.types import RunMode
from omegaconf import OmegaConf

from kbr.sweep import aggregate, discover_runs, sweep_lock, write_sweep_table
from kbr.cli.aggregate import main as aggregate_main
from kbr.sweep.slurm import build_sbatch_command, submit_after_sweep, submitit_job_ids
from kbr.sweep.callbacks import AggregateSweep

ROOT = Path(__file__).resolve().parents[1]
M = ["AbsRel", "F-Score (10)"]


def _res(root, run, dataset, absrel, f):
    p = root / run / "results" / f"{dataset}_last_lsqr.yaml"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(yaml.safe_dump({"AbsRel": absrel, "F-Score (10)": f, "RMSE": 1.0}))


def _status(root, run, **info):
    (root / run).mkdir(parents=True, exist_ok=True)
    (root / run / "job_status.yaml").write_text(yaml.safe_dump(info))


def make_broken_sweep(root: Path) -> Path:
    """base: 3 seeds; no_ar_aug: 2 seeds (335 failed); fwd: one seed without d2; none/042 running
    (half-written .tmp results); multirun.yaml expects 4 experiments x 3 seeds."""
    for s, a in (("042", 10.0), ("195", 11.0), ("335", 12.0)):
        _res(root, f"base/{s}", "d1", a, 50.0)
        _res(root, f"base/{s}", "d2", 20.0, 40.0)
    for s in ("042", "195"):
        _res(root, f"no_ar_aug/{s}", "d1", 9.9, 55.0)    # d1: 10 % better on both metrics
        _res(root, f"no_ar_aug/{s}", "d2", 22.0, 40.0)   # d2: AbsRel 10 % worse, F equal
    _status(root, "no_ar_aug/335", status="FAILED", error="RuntimeError: CUDA out of memory")
    _res(root, "fwd/042", "d1", 11.0, 45.0)              # d1: AbsRel equal, F 10 % worse; no d2
    (root / "none/042/.hydra").mkdir(parents=True)
    (root / "none/042/.hydra/config.yaml").write_text("variant: none\nseed: 42\n")
    (root / "none/042/results").mkdir()
    (root / "none/042/results/d1_last_lsqr.yaml.tmp").write_text("AbsRel: 3.")   # being written
    _status(root, "none/042", status="RUNNING", started="2026-12-12T10:00:00", host="node7")
    (root / "multirun.yaml").write_text(yaml.safe_dump({
        "variant": "base", "seed": 42,
        "hydra": {"overrides": {"task": ["+experiment=kbr,ablate_araug,ablate_fwd_pose,ablate_all",
                                         "seed=42,195,335", "trainer=gpu"]},
                  "callbacks": {"aggregate": {"metrics": M, "baseline": "base"}}}}))
    return root


def test_incomplete_sweep_table_hand_computed(tmp_path):
    root = make_broken_sweep(tmp_path / "sweep")
    table = write_sweep_table(root, M)
    # d2 is missing for fwd: shown, but Rank/Δ use the d1 columns only, for every row.
    assert table.variants == ["base", "fwd", "no_ar_aug"]
    assert table.columns == [("d1", "AbsRel"), ("d1", "F-Score (10)"), ("d2", "AbsRel"), ("d2", "F-Score (10)")]
    assert table.ranked == [True, True, False, False]
    # Δ (d1 only): fwd (0 - 10)/2 = -5; no_ar_aug (+10 + 10)/2 = +10.
    assert table.delta.tolist() == pytest.approx([0.0, -5.0, 10.0])
    # Ranks: AbsRel 2.5/2.5/1 (tie), F 2/3/1, Δ 2/3/1 -> base 6.5/3, fwd 8.5/3, no_ar_aug 1.
    assert table.rank.tolist() == pytest.approx([6.5 / 3, 8.5 / 3, 1.0])

    rows = {r["variant"]: r for r in csv.DictReader((root / "rank_delta.csv").open())}
    assert list(rows) == ["base", "fwd", "no_ar_aug"]
    assert float(rows["base"]["d1/AbsRel"]) == 11.0 and float(rows["base"]["d1/AbsRel n"]) == 3
    assert float(rows["no_ar_aug"]["Delta"]) == pytest.approx(10.0) and rows["no_ar_aug"]["d1/AbsRel n"] == "2"
    assert float(rows["fwd"]["Rank"]) == pytest.approx(2.8333, abs=1e-4)
    assert rows["fwd"]["d2/AbsRel"] == "" and float(rows["no_ar_aug"]["d2/AbsRel"]) == 22.0

    md = (root / "rank_delta.md").read_text()
    fwd_row = next(line for line in md.splitlines() if line.startswith("| fwd |"))
    assert fwd_row.endswith("| — | — |") and "| 2.83 | -5.00 |" in fwd_row
    assert "d2 Rel ↓ (not ranked)" in md and "`d2 Rel`, `d2 F`: shown but not ranked (no value for fwd)" in md
    missing = md[md.index("**Missing"):]
    assert "`fwd/042`: missing d2_last_lsqr.yaml" in missing
    assert "`no_ar_aug/335`: job FAILED: RuntimeError: CUDA out of memory" in missing
    assert "`none/042`: job started 2026-12-12T10:00:00 on node7, no results yet" in missing
    for queued in ("fwd/195", "fwd/335", "none/195", "none/335"):
        assert f"`{queued}`: not started" in missing
    assert "base/" not in missing and "no_ar_aug/042" not in missing
    assert [p.name for p in root.rglob("*.tmp")] == ["d1_last_lsqr.yaml.tmp"]


def test_no_baseline_says_so_and_empty_sweep_still_writes(tmp_path, caplog):
    root = make_broken_sweep(tmp_path / "sweep")
    t = aggregate(root, ["d1"], M, variants=["fwd", "no_ar_aug"])
    assert t.baseline == "fwd" and t.delta[0] == 0.0
    assert any("baseline `base` has no results: Δ is relative to `fwd`" in n for n in t.notes)
    empty = tmp_path / "empty"
    _status(empty, "base/042", status="FAILED", error="ValueError: bad batch size")
    assert write_sweep_table(empty, M) is None
    md = (empty / "rank_delta.md").read_text()
    assert md.startswith("No results yet") and "`base/042`: job FAILED: ValueError: bad batch size" in md
    assert (empty / "rank_delta.csv").read_text() == "variant,Rank,Delta\n"
    # The CLI rebuilds it too, with the sweep's own settings (multirun.yaml) and --write.
    assert aggregate_main([str(root), "--write"]) == 0
    assert "no_ar_aug/335" in (root / "rank_delta.md").read_text()
    assert "missing results: fwd/042: missing d2_last_lsqr.yaml" in caplog.text      # and in the log


def test_run_identity_from_hydra_config_and_tag_level(tmp_path):
    root = tmp_path / "sweep"
    _res(root, "renamed/7", "d1", 1.0, 2.0)                     # folder names say renamed/7 ...
    (root / "renamed/7/.hydra").mkdir()
    (root / "renamed/7/.hydra/config.yaml").write_text("variant: fwd\nseed: 195\ngroup: x\n")
    _res(root, "base/lr_3e-4/042", "d1", 1.0, 2.0)              # one extra (override-hash) level
    _res(root, "base/lr_3e-4/195", "d1", 3.0, 2.0)
    runs = {(r.row, r.seed) for r in discover_runs(root)}
    assert runs == {("fwd", "195"), ("base/lr_3e-4", "042"), ("base/lr_3e-4", "195")}
    t = aggregate(root, ["d1"], ["AbsRel"])
    assert t.variants == ["base/lr_3e-4", "fwd"] and t.baseline == "base/lr_3e-4"
    assert t.mean[:, 0].tolist() == [2.0, 1.0]


def _job_config(sweep: Path, out: Path):
    return OmegaConf.create({"hydra": {"mode": RunMode.MULTIRUN, "sweep": {"dir": str(sweep)},
                                       "runtime": {"output_dir": str(out)}},
                             "logger": None, "variant": "no_ar_aug", "seed": 335})


def test_on_job_end_rebuilds_the_table_also_for_a_failed_job(tmp_path):
    root = make_broken_sweep(tmp_path / "sweep")
    cb = AggregateSweep(metrics=M)
    out = root / "no_ar_aug" / "335"
    cfg = _job_config(root, out)
    cb.on_job_start(cfg, task_function=None)
    assert yaml.safe_load((out / "job_status.yaml").read_text())["status"] == "RUNNING"
    ret = JobReturn()
    ret.status, ret.return_value = JobStatus.FAILED, RuntimeError("NaN loss at step 12")
    cb.on_job_end(cfg, ret)
    assert yaml.safe_load((out / "job_status.yaml").read_text())["status"] == "FAILED"
    md = (root / "rank_delta.md").read_text()
    assert "`no_ar_aug/335`: job FAILED: RuntimeError: NaN loss at step 12" in md
    # The job's results appear as soon as the next job ends (here: the same job, re-run).
    for d, a in (("d1", 9.9), ("d2", 22.0)):
        _res(root, "no_ar_aug/335", d, a, 40.0)
    ok = JobReturn()
    ok.status, ok.return_value = JobStatus.COMPLETED, {}
    cb.on_job_end(cfg, ok)
    rows = {r["variant"]: r for r in csv.DictReader((root / "rank_delta.csv").open())}
    assert rows["no_ar_aug"]["d1/AbsRel n"] == "3"
    assert "no_ar_aug/335" not in (root / "rank_delta.md").read_text()
    # Single runs (RUN mode) are not sweeps: nothing is written.
    single = OmegaConf.create({"hydra": {"mode": RunMode.RUN, "sweep": {"dir": str(tmp_path / "x")},
                                         "runtime": {"output_dir": str(tmp_path / "run")}}})
    cb.on_job_end(single, ok)
    assert not (tmp_path / "x").exists() and not (tmp_path / "run").exists()


def test_lock_is_exclusive_across_processes(tmp_path):
    root = make_broken_sweep(tmp_path / "sweep")
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from kbr.sweep import sweep_lock\n"
        f"with sweep_lock({str(root)!r}):\n    print('locked', flush=True); time.sleep(30)")],
        stdout=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    try:
        assert holder.stdout.readline().strip() == "locked"
        t0 = time.monotonic()
        with pytest.raises(TimeoutError):
            write_sweep_table(root, M, lock_timeout=0.5)
        assert time.monotonic() - t0 >= 0.5 and not (root / "rank_delta.md").exists()
        AggregateSweep(metrics=M, lock_timeout=0.3).on_multirun_end(_job_config(root, root))  # logs, no raise
    finally:
        holder.kill()
        holder.wait()
    with sweep_lock(root, timeout=1):
        pass
    assert write_sweep_table(root, M, lock_timeout=1) is not None


def test_slurm_after_finds_submitit_ids_and_builds_sbatch(tmp_path, capsys):
    root = make_broken_sweep(tmp_path / "sweep")
    sub = root / ".submitit"
    # What submitit writes for a 3-job array 4242 (folder .submitit/%j) and a single job 4300.
    for task in range(3):
        (sub / f"4242_{task}").mkdir(parents=True)
        (sub / f"4242_{task}" / f"4242_{task}_submitted.pkl").write_bytes(b"")
        (sub / f"4242_{task}" / f"4242_{task}_0_log.out").write_text("")
    (sub / "4242").mkdir()
    (sub / "4242" / "4242_submission.sh").write_text("#!/bin/bash")
    (sub / "4300").mkdir()
    (sub / "4300" / "4300_submitted.pkl").write_bytes(b"")
    assert submitit_job_ids(root) == ["4242", "4300"]

    cmd = build_sbatch_command(root, ["4242", "4300"], ["--with-published"], ["--partition=cpu"], python="/env/python")
    assert cmd[0] == "sbatch" and "--dependency=afterany:4242:4300" in cmd and "--partition=cpu" in cmd
    wrap = cmd[cmd.index("--wrap") + 1]
    assert wrap == f"/env/python -m kbr.cli.aggregate {root.resolve()} --write --with-published"
    with pytest.raises(ValueError, match="not SLURM job ids"):
        build_sbatch_command(root, ["42; rm -rf /"])

    calls = []

    class Reply:
        def __init__(self, stdout, returncode=0):
            self.stdout, self.returncode = stdout, returncode

    def slurm(c, **k):   # 4300 finished long ago (squeue no longer knows it); sbatch answers 5001
        calls.append(c)
        if c[0] == "squeue":
            return Reply("4242_1\n") if c[-1] == "--jobs=4242" else Reply("", 1)
        return Reply("5001\n")

    got, out = submit_after_sweep(root, "auto", runner=slurm)
    assert [c[0] for c in calls] == ["squeue", "squeue", "sbatch"] and calls[-1] == got
    assert out == "5001" and "--dependency=afterany:4242" in got
    # Every job has ended: the rebuild is still submitted, waiting for nothing.
    got, out = submit_after_sweep(root, "auto", runner=lambda c, **k: Reply("", 1) if c[0] == "squeue" else Reply("5002\n"))
    assert out == "5002" and got[0] == "sbatch" and not any(a.startswith("--dependency") for a in got)
    with pytest.raises(ValueError, match="no SLURM job ids"):
        submit_after_sweep(root, [" "], runner=slurm)

    assert aggregate_main([str(root), "--slurm-after", "auto", "--dry-run", "--sbatch-arg=--account=lab"]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("sbatch ") and "afterany:4242:4300" in printed and "--account=lab" in printed
    assert "--write" in printed
    assert aggregate_main([str(tmp_path / "sweep"), "--slurm-after", "77,78", "--dry-run"]) == 0
    assert "afterany:77:78" in capsys.readouterr().out
    assert aggregate_main([str(tmp_path), "--slurm-after", "auto", "--dry-run"]) == 2
    assert "no submitit job ids" in capsys.readouterr().err


def test_first_slurm_job_submits_the_afterany_aggregation_once(tmp_path, monkeypatch):
    """slurm_after=true: on a SLURM node the first job to start submits it (a fake sbatch here)."""
    root = make_broken_sweep(tmp_path / "sweep")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "sbatch").write_text('#!/bin/sh\necho "$@" >> "$SBATCH_LOG"\necho 9001\n')
    (bin_dir / "sbatch").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}:{os.environ['PATH']}")
    monkeypatch.setenv("SBATCH_LOG", str(tmp_path / "sbatch.log"))
    monkeypatch.setenv("SLURM_JOB_ID", "4243")
    monkeypatch.setenv("SLURM_ARRAY_JOB_ID", "4242")
    cb = AggregateSweep(metrics=M, slurm_after=True, sbatch_args=["--partition=cpu"])
    for seed in ("042", "195"):
        cb.on_job_start(_job_config(root, root / "base" / seed), task_function=None)
    calls = (tmp_path / "sbatch.log").read_text().splitlines()
    assert len(calls) == 1 and "--dependency=afterany:4242" in calls[0] and "--partition=cpu" in calls[0]
    assert f"-m kbr.cli.aggregate {root.resolve()} --write" in calls[0]
    assert (root / ".submitit" / "aggregate_after_4242").is_file()
    assert yaml.safe_load((root / "base" / "042" / "job_status.yaml").read_text())["slurm_array_job_id"] == "4242"


def test_real_multirun_with_a_failing_job_still_writes_the_table(tiny_synthetic, tmp_path):
    """A Hydra multirun where job seed=0 fails (batch size 0): the finished job's row is written by
    on_job_end and the failure is listed, although the multirun itself exits non-zero."""
    from conftest import tiny_overrides

    sweep = tmp_path / "sweep"
    over = [o for o in tiny_overrides(tiny_synthetic, tmp_path / "unused")
            if not o.startswith(("hydra.run.dir", "data.batch_size"))]
    cmd = [sys.executable, str(ROOT / "train.py"), "-m", "+experiment=kbr", "seed=0,2", "data.batch_size=${seed}",
           *over, "+trainer.fast_dev_run=true", "logger=none", f"hydra.sweep.dir={sweep}"]
    env = dict(os.environ, WANDB_MODE="disabled", PYTHONPATH=str(ROOT))
    r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode != 0
    rows = list(csv.DictReader((sweep / "rank_delta.csv").open()))
    assert [row["variant"] for row in rows] == ["base"] and rows[0]["synthetic/AbsRel n"] == "1"
    md = (sweep / "rank_delta.md").read_text()
    assert "`base/000`: job FAILED" in md and "batch_size" in md
    assert yaml.safe_load((sweep / "base" / "002" / "job_status.yaml").read_text())["status"] == "COMPLETED"
