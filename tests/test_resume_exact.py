"""Interrupt a real training process (SIGKILL, or the scheduler's SIGUSR2 warning), once or twice, and run
the same command again: the final weights are bit-identical to an uninterrupted run (CPU, deterministic
mode, two data-loader workers)."""
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from conftest import tiny_overrides

pytestmark = pytest.mark.xdist_group("test_resume_exact")   # one worker: the uninterrupted reference run is built once

REPO = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent


def _command(data: Path, run_dir: Path, extra=()) -> list[str]:
    ov = [o for o in tiny_overrides(data, run_dir) if not o.startswith("data.num_workers")]
    return [sys.executable, str(REPO / "train.py"), *ov, "data.num_workers=2", "evaluate=false",
            "trainer.deterministic=true", "trainer.max_epochs=2", "+trainer.limit_train_batches=6",
            "checkpoint_every_n_steps=2", *extra]


def _train(cmd, expect_kill=False, returncode=None):
    env = {**os.environ, "PYTHONPATH": f"{TESTS}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    p = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    expected = returncode if returncode is not None else -signal.SIGKILL if expect_kill else 0
    assert p.returncode == expected, p.stderr[-3000:]
    return p


def _weights(run_dir: Path) -> tuple[int, dict]:
    ck = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    return ck["global_step"], ck["state_dict"]


@pytest.fixture(scope="module")
def uninterrupted(tiny_synthetic, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("uninterrupted")
    _train(_command(tiny_synthetic, run_dir))
    return _weights(run_dir)


def _interrupt(cmd, how: str):
    """``"k5"``: SIGKILL after step 5; ``"e6"``: SIGKILL at the end of the epoch that ends with step 6;
    ``"s5"``: SIGUSR2 after step 5 (no handler after kbr's: the process dies of it once the
    checkpoint is written)."""
    kind, step = how[0], int(how[1:])
    if kind == "s":
        _train(cmd + ["+callbacks.sig._target_=train_hooks.SignalAfterStep", f"+callbacks.sig.step={step}"],
               returncode=-signal.SIGUSR2)
        return
    at = {"k": "batch_end", "e": "epoch_end"}[kind]
    _train(cmd + ["+callbacks.kill._target_=train_hooks.KillAfterStep", f"+callbacks.kill.step={step}",
                  f"+callbacks.kill.at={at}"], expect_kill=True)


# Each case: the interruptions, then the step of the checkpoint each one leaves. 6 batches per epoch,
# a step checkpoint every 2 steps. k3/k5: mid-epoch (loader position and RNG restored). k6: the
# epoch's last batch, whose step checkpoint is written at the epoch end, so a kill before it resumes
# from step 4. e6: the epoch-end checkpoint (the resumed run starts the next epoch). e6 then k9: a
# second interruption in the epoch after an epoch-end resume (Lightning once took that checkpoint for
# a finished epoch and trained the epoch again). s5: the warning signal arrives on step 6, the epoch's
# last: its checkpoint waits for the epoch end.
@pytest.mark.parametrize("interruptions,saved", [
    (["k3"], [2]), (["k5"], [4]), (["k6"], [4]), (["e6"], [6]), (["e6", "k9"], [6, 8]), (["s5", "k11"], [6, 10]),
], ids=["k3", "k5", "k6", "e6", "e6-k9", "s5-k11"])
def test_interrupt_then_resume_is_bit_identical(interruptions, saved, tiny_synthetic, tmp_path, uninterrupted):
    cmd = _command(tiny_synthetic, tmp_path)
    for how, expected in zip(interruptions, saved):
        _interrupt(cmd, how)
        assert _weights(tmp_path)[0] == expected, how
    p = _train(cmd)
    assert "Resuming from" in p.stderr + p.stdout
    step, weights = _weights(tmp_path)
    ref_step, ref = uninterrupted
    assert step == ref_step == 12
    diff = max((weights[k].float() - ref[k].float()).abs().max().item() for k in ref)
    assert diff == 0.0, f"max |dw| = {diff} after interruptions {interruptions}"


def test_truncated_last_checkpoint_falls_back_to_previous(tiny_synthetic, tmp_path):
    cmd = _command(tiny_synthetic, tmp_path)
    _train(cmd + ["+callbacks.kill._target_=train_hooks.KillAfterStep", "+callbacks.kill.step=5"], expect_kill=True)
    ckpts = tmp_path / "checkpoints"
    assert torch.load(ckpts / "last.prev.ckpt", map_location="cpu", weights_only=False)["global_step"] == 2
    data = (ckpts / "last.ckpt").read_bytes()
    (ckpts / "last.ckpt").write_bytes(data[: len(data) // 2])       # a half-written file
    p = _train(cmd)
    assert "unreadable (truncated or corrupt): resuming from the previous checkpoint" in p.stderr + p.stdout
    assert _weights(tmp_path)[0] == 12
