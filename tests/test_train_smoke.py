import math

import pytest
import torch
import yaml

from conftest import tiny_overrides
from kbr.train import run
from kbr.config import compose_config
from kbr.module import KBRModule

EXPERIMENTS = ["kbr", "ablate_fwd_pose", "ablate_rand_supp", "ablate_learn_K", "ablate_araug", "ablate_all"]


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_fast_dev_run(name, tiny_synthetic, tmp_path):
    cfg = compose_config([f"+experiment={name}", *tiny_overrides(tiny_synthetic, tmp_path),
                          "+trainer.fast_dev_run=true"], tmp_path)
    results = run(cfg)
    assert set(results) == {"lsqr", "median"}
    for align in ("lsqr", "median"):
        f = tmp_path / "results" / f"synthetic_last_{align}.yaml"
        metrics = yaml.safe_load(f.read_text())
        assert {"AbsRel", "RMSE", r"$\delta_{.25}$", "Scale", "Shift"} <= set(metrics)
        assert math.isfinite(metrics["AbsRel"]) and metrics["AbsRel"] > 0


def _count_steps(monkeypatch):
    calls = {"n": 0}
    orig = KBRModule.training_step

    def counted(self, batch, batch_idx):
        calls["n"] += 1
        return orig(self, batch, batch_idx)

    monkeypatch.setattr(KBRModule, "training_step", counted)
    return calls


def test_resume_continues_from_last_ckpt(tiny_synthetic, tmp_path, monkeypatch):
    base = [*tiny_overrides(tiny_synthetic, tmp_path), "+trainer.limit_train_batches=3", "evaluate=false"]
    calls = _count_steps(monkeypatch)
    run(compose_config(base + ["trainer.max_epochs=1"], tmp_path))
    last = tmp_path / "checkpoints" / "last.ckpt"
    first = torch.load(last, map_location="cpu", weights_only=False)
    assert first["global_step"] == 3 and calls["n"] == 3
    calls["n"] = 0
    run(compose_config(base + ["trainer.max_epochs=2"], tmp_path))
    second = torch.load(last, map_location="cpu", weights_only=False)
    # Only the missing epoch ran: three more steps, continuing the step count and the optimizer.
    assert calls["n"] == 3
    assert second["global_step"] == 6 and second["epoch"] == 1
    assert not list(tmp_path.glob("checkpoints/*.tmp"))


def test_non_finite_loss_stops_and_keeps_good_checkpoint(tiny_synthetic, tmp_path, monkeypatch):
    orig = KBRModule.forward_losses

    def poisoned(self, batch):
        loss, out = orig(self, batch)
        if self.training and self.global_step >= 2:
            loss = loss * float("nan")
        return loss, out

    monkeypatch.setattr(KBRModule, "forward_losses", poisoned)
    cfg = compose_config([*tiny_overrides(tiny_synthetic, tmp_path), "+trainer.limit_train_batches=6",
                          "trainer.max_epochs=3", "evaluate=false"], tmp_path)
    run(cfg)
    ckpt = torch.load(tmp_path / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    # Stopped in the first epoch of three, right after the first bad step (whose update was skipped).
    assert ckpt["epoch"] == 0 and ckpt["global_step"] <= 3
    assert all(torch.isfinite(v).all() for v in ckpt["state_dict"].values() if v.is_floating_point())
