import os
from pathlib import Path

import pytest
import torch

torch.set_num_threads(2)
os.environ.setdefault("WANDB_MODE", "disabled")

# The tiny embedded dataset used across tests (the same values as the overrides below).
TINY_DATA = dict(seed=3, n_train_seqs=2, n_test_seqs=2, frames_per_seq=10, test_frames_per_seq=3, keep=6, every=8)


def tiny_overrides(root: Path, out_dir: Path) -> list[str]:
    """Hydra overrides for a seconds-long CPU run on the tiny dataset."""
    return [f"data.root={root}", *(f"data.prepare.{k}={v}" for k, v in TINY_DATA.items()),
            "data.dataset.shape=[64,96]", "data.dataset.portrait_shape=[96,64]",
            "data.ref_shape=[64,96]", "data.eval.n_pixels=6144", "data.batch_size=2", "data.num_workers=0",
            "model.depth_net.encoder=test_resnet", "model.pose_net.encoder=test_resnet",
            "model.pose_net.hidden=16", "logger=csv", "callbacks.progress=null",
            f"hydra.run.dir={out_dir}"]


@pytest.fixture(scope="session")
def tiny_synthetic(tmp_path_factory) -> Path:
    """A small rendered dataset shared by the data and smoke tests."""
    from kbr.data.synthetic import ensure_synthetic_dataset

    root = tmp_path_factory.mktemp("data") / "synthetic_tiny"
    return ensure_synthetic_dataset(root, **TINY_DATA)


def _untracked(root: Path) -> set[str] | None:
    """Files git does not track or ignore under ``root`` (None outside a git checkout)."""
    import subprocess

    r = subprocess.run(["git", "status", "--porcelain", "--untracked-files=all"], cwd=root, capture_output=True, text=True)
    if r.returncode != 0:
        return None
    return {line[3:] for line in r.stdout.splitlines() if line.startswith("?? ")}


def pytest_xdist_auto_num_workers(config) -> int:
    """``-n auto``: one worker per CPU this job may use, at most 4 (the tests start processes of their
    own). On 2 cores a third worker made the run no faster (958 s against 942 s): every test got slower."""
    from kbr.io import available_cpus

    return min(4, available_cpus())


def pytest_sessionstart(session):
    if not hasattr(session.config, "workerinput"):      # the controller (or a run without xdist)
        session.config.kbr_untracked_before = _untracked(Path(__file__).resolve().parents[1])


def pytest_sessionfinish(session, exitstatus):
    """No test (nor a job it submits, e.g. an sbatch log) leaves files in the checkout: runs and
    data belong under outputs/ or data/ (ignored) or a temporary folder. Checked once every worker
    has finished, so that another worker's file in the making is never mistaken for a leftover."""
    before = getattr(session.config, "kbr_untracked_before", None)
    if hasattr(session.config, "workerinput") or before is None:
        return
    new = sorted(_untracked(Path(__file__).resolve().parents[1]) - before)
    if new:
        reporter = session.config.pluginmanager.get_plugin("terminalreporter")
        if reporter is not None:
            reporter.write_line(f"FAILED: the test run left untracked files in the repository: {new}", red=True)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
