"""What `python train.py` prints: every event once, none of the noise a user cannot act on, and at the
end the test metrics with one line on what they mean against the untrained networks."""
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

NOISE = ("litlogger", "srun", "anonymous setting", "not writable", "LeafSpec")


@pytest.fixture(scope="module")
def console(tmp_path_factory) -> list[str]:
    tmp = tmp_path_factory.mktemp("console")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("WANDB", "SLURM"))}
    # W&B offline, as a user without credentials gets it: its own lines are part of what is checked.
    env.update(KBR_SMOKE="1", KBR_DATA_DIR=str(tmp / "data"), KBR_LOG_DIR=str(tmp / "out"), HOME=str(tmp),
               WANDB_MODE="offline")
    r = subprocess.run([sys.executable, "train.py"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return (r.stdout + r.stderr).splitlines()


def test_each_event_once(console):
    # Lightning's own console handler and Hydra's root handler printed every Lightning record twice.
    events = [line.split("] - ", 1)[-1].removeprefix("INFO: ") for line in console
              if "lightning" in line or line.startswith("INFO: ")]
    assert events, "no Lightning line at all: the check would pass on nothing"
    twice = {e: n for e, n in Counter(events).items() if n > 1}
    assert not twice, twice
    assert sum("GPU available" in line for line in console) == 1


def test_no_noise(console):
    noisy = [line for line in console if any(n in line for n in NOISE)]
    assert not noisy, noisy


def test_metrics_with_their_meaning(console):
    text = "\n".join(console)
    assert "Test metrics on 'synthetic'" in text
    line = next(line for line in console if line.startswith("AbsRel after training against the same networks"))
    assert "lsqr" in line and "x)" in line and "before" in line
