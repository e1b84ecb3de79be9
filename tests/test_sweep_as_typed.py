"""The design card's sweep, `python train.py +experiment=ablate_araug seed=0,1,2 -m`, as a user types it:
no hydra.sweep.dir, budgets shrunk only by KBR_SMOKE=1 (the documented smoke switch). The command itself,
from a fresh checkout, is README.md's (run verbatim by test_docs_commands.py); here it runs with
KBR_LOG_DIR, from another working directory, with hydra.sweep.dir given, on the real SLURM, under DDP;
and the command-line mistakes that must stop with one clear line (exit 2) before anything is written."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
TRAIN = REPO / "train.py"
SWEEP = ["+experiment=ablate_araug", "seed=0,1,2", "-m"]


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("KBR_LOG_DIR", "KBR_DATA_DIR", "PYTHONPATH")}
    env.update(KBR_SMOKE="1", WANDB_MODE="disabled", **extra)
    return env


def _run(args, cwd: Path, env: dict, timeout: int = 900) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"exit {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}"
    return r


def _check_sweep(sweep: Path, variant: str = "no_ar_aug", seeds=("000", "001", "002")) -> None:
    runs = sorted(p.parent.parent.relative_to(sweep).as_posix() for p in sweep.glob("*/*/results/synthetic_last_lsqr.yaml"))
    assert runs == [f"{variant}/{s}" for s in seeds], runs
    for s in seeds:
        res = yaml.safe_load((sweep / variant / s / "results" / "synthetic_last_lsqr.yaml").read_text())
        assert res["AbsRel"] > 0
    assert (sweep / "rank_delta.md").is_file() and (sweep / "rank_delta.csv").is_file()
    header, row = (sweep / "rank_delta.csv").read_text().splitlines()[:2]
    assert header.startswith("variant,Rank,Delta") and row.split(",")[0] == variant


def _only_sweep(multirun: Path) -> Path:
    sweeps = [p for p in multirun.iterdir() if p.is_dir()]
    assert len(sweeps) == 1, sweeps
    return sweeps[0]


def test_sweep_with_log_dir_from_another_directory_and_named_sweep(tmp_path):
    """KBR_LOG_DIR set and the script called by its path from elsewhere; then hydra.sweep.dir given."""
    logs, data, elsewhere = tmp_path / "logs", tmp_path / "data", tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = _env(KBR_LOG_DIR=str(logs), KBR_DATA_DIR=str(data))
    _run([str(TRAIN), *SWEEP], elsewhere, env)
    assert list(elsewhere.iterdir()) == []                 # nothing in the working directory
    _check_sweep(_only_sweep(logs / "multirun"))
    _run([str(TRAIN), *SWEEP[:-1], "hydra.sweep.dir=named", "-m"], elsewhere, env)
    _check_sweep(elsewhere / "named")


@pytest.mark.xdist_group("slurm")
def test_sweep_on_slurm_as_typed(tmp_path):
    from slurm import require_slurm

    require_slurm()
    _run([str(TRAIN), *SWEEP, "hydra/launcher=slurm"], tmp_path, _env(), timeout=1200)
    sweep = _only_sweep(tmp_path / "outputs" / "multirun")
    _check_sweep(sweep)
    assert len([p for p in (sweep / ".submitit").iterdir() if p.is_dir() and "_" in p.name]) == 3   # three array tasks
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", "outputs"]   # no slurm-*.out here


def test_multirun_with_ddp_keeps_one_folder_per_job(tmp_path):
    """Lightning starts rank 1 by re-running the command line: it must join each job, not start the
    sweep again (which made a second sweep folder and ran every seed per rank)."""
    r = _run([str(TRAIN), "seed=0,1", "trainer=ddp", "trainer.accelerator=cpu", "trainer.devices=2", "logger=csv", "-m"],
             tmp_path, _env())
    sweep = _only_sweep(tmp_path / "outputs" / "multirun")
    assert sorted(p.name for p in (tmp_path / "outputs").iterdir()) == ["multirun"]     # no runs/ from a child
    _check_sweep(sweep, "base", ("000", "001"))
    for seed in ("000", "001"):
        run = sweep / "base" / seed
        assert sorted(p.name for p in (run / "results").iterdir()) == ["synthetic_last_lsqr.yaml", "synthetic_last_median.yaml"]
        assert [p.name for p in run.iterdir() if p.name.startswith("base") or p.name.isdigit()] == []
        assert yaml.safe_load((run / "job_status.yaml").read_text())["status"] == "COMPLETED"
        overrides = yaml.safe_load((run / ".hydra" / "overrides.yaml").read_text())
        assert f"seed={int(seed)}" in overrides and "trainer.devices=2" in overrides
    assert r.stdout.count("Launching 2 jobs locally") + r.stderr.count("Launching 2 jobs locally") == 1


@pytest.mark.parametrize("case", ["unknown_experiment", "preset_typo", "log_dir_is_a_file", "sweep_not_writable"])
def test_command_line_mistakes_stop_with_one_line(tmp_path, case):
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder\n")
    work = tmp_path / "work"
    work.mkdir()
    env, args, expect = _env(), [], ""
    if case == "unknown_experiment":
        args, expect = ["+experiment=ablate_nope", "seed=0,1", "-m"], "experiment=ablate_nope"
    elif case == "preset_typo":
        args, expect = ["preset=papr"], "preset=papr"
    elif case == "log_dir_is_a_file":
        env["KBR_LOG_DIR"], args, expect = str(a_file), ["seed=0,1", "-m"], f"KBR_LOG_DIR={a_file} is a file"
    else:
        args, expect = ["seed=0,1", f"hydra.sweep.dir={a_file}/sweep", "-m"], f"sweep folder {a_file}/sweep"
    r = subprocess.run([sys.executable, str(TRAIN), *args], cwd=work, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("kbr-train: error: ") and expect in lines[0], r.stderr
    if case in ("unknown_experiment", "preset_typo"):
        assert "expected one of: " in lines[0]
    assert list(work.iterdir()) == []                      # nothing written
    assert a_file.read_text() == "not a folder\n"
