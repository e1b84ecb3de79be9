"""What a multi-GPU or multi-task job needs to agree on: SLURM tasks vs devices, which rank writes the
sweep's bookkeeping, CUDA RNG states across device counts, the memory request per device."""
from __future__ import annotations

import logging

import pytest
import torch

from kbr.module import KBRModule
from kbr.sweep.callbacks import is_global_rank_zero
from kbr.train import check_slurm_tasks


@pytest.mark.parametrize("env,devices", [
    ({"SLURM_NTASKS_PER_NODE": "4", "SLURM_NTASKS": "4"}, 4),
    ({"SLURM_TASKS_PER_NODE": "2(x2)", "SLURM_NTASKS": "4", "SLURM_JOB_NUM_NODES": "2"}, 2),
    ({"SLURM_NTASKS": "1"}, 1),
    ({"SLURM_NTASKS": "1"}, "auto"),     # nothing to compare with
])
def test_slurm_tasks_matching_the_devices_pass(env, devices):
    check_slurm_tasks(devices, env)


def test_one_task_for_four_devices_is_one_clear_error():
    with pytest.raises(ValueError) as e:
        check_slurm_tasks(4, {"SLURM_NTASKS": "1", "SLURM_JOB_NUM_NODES": "1"})
    msg = str(e.value)
    assert "1 task(s) per node" in msg and "trainer.devices=4" in msg and "--ntasks-per-node=4" in msg
    assert "\n" not in msg


@pytest.mark.parametrize("env,zero", [({}, True), ({"SLURM_PROCID": "0"}, True), ({"SLURM_PROCID": "1"}, False),
                                      ({"RANK": "3", "SLURM_PROCID": "0"}, False), ({"RANK": "0"}, True)])
def test_only_global_rank_zero_keeps_the_books(env, zero):
    assert is_global_rank_zero(env) is zero


def test_sweep_callback_in_another_task_writes_nothing(tmp_path, monkeypatch):
    from omegaconf import OmegaConf

    from kbr.sweep.callbacks import AggregateSweep

    cfg = OmegaConf.create({"hydra": {"mode": "MULTIRUN", "sweep": {"dir": str(tmp_path)},
                                      "runtime": {"output_dir": str(tmp_path / "base" / "042")}}})
    monkeypatch.setenv("SLURM_PROCID", "1")
    cb = AggregateSweep()
    cb.on_job_start(cfg)
    cb.on_job_end(cfg)
    assert list(tmp_path.rglob("*")) == []
    monkeypatch.setenv("SLURM_PROCID", "0")
    cb.on_job_start(cfg)
    cb.on_job_end(cfg)
    assert (tmp_path / "base" / "042" / "job_status.yaml").is_file() and (tmp_path / "rank_delta.md").is_file()


def test_cuda_rng_states_restored_for_the_devices_that_exist(monkeypatch, caplog):
    restored = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda state, device: restored.append((int(state[0]), device)))
    st = {**{k: v for k, v in KBRModule.rng_state().items() if k != "cuda"},
          "cuda": [torch.tensor([i], dtype=torch.uint8) for i in range(4)]}
    with caplog.at_level(logging.WARNING, logger="kbr.module"):
        KBRModule.set_rng_state(st)
    assert restored == [(0, 0)]
    assert "4 device(s), this process sees 1" in caplog.text


def test_launcher_memory_request_scales_with_the_devices():
    from kbr.config import compose_config

    for devices, mem in ((1, 64), (4, 256)):
        cfg = compose_config(["hydra/launcher=slurm", "trainer=ddp", f"trainer.devices={devices}"])
        assert cfg.hydra.launcher.mem_gb == mem and cfg.hydra.launcher.tasks_per_node == devices


def test_global_batch_splits_over_the_world_size():
    from kbr.train import split_global_batch

    assert [split_global_batch(8, w, 4) for w in (1, 2, 4, 8)] == [(4, 2), (4, 1), (2, 1), (1, 1)]
    assert split_global_batch(8, 1, 3) == (2, 4)          # the largest per-device batch that divides
    with pytest.raises(ValueError, match=r"global_batch=8 cannot be split over 3 devices .*use 1, 2, 4, 8 devices"):
        split_global_batch(8, 3, 4)


@pytest.fixture(scope="module")
def data_of_24(tmp_path_factory):
    """24 training items (4 sequences of 6), all loaded at one shape (portrait_shape=null below): one
    batching group holding a multiple of the global batch, so no split leaves a remainder."""
    from conftest import TINY_DATA
    from kbr.data.synthetic import ensure_synthetic_dataset

    cfg = {**TINY_DATA, "n_train_seqs": 4}
    return ensure_synthetic_dataset(tmp_path_factory.mktemp("data") / "synthetic_24", **cfg), cfg


@pytest.mark.parametrize("world", [1, 2, 4])
def test_same_optimisation_on_1_2_and_4_processes(world, data_of_24, tmp_path):
    """DDP (gloo) on CPU with global_batch=8: the same samples per optimiser step (8) and the same
    optimiser steps per epoch (3) whatever the number of processes."""
    import os
    import re
    import subprocess
    import sys
    from pathlib import Path

    from conftest import tiny_overrides

    root = Path(__file__).resolve().parents[1]
    data, prep = data_of_24
    run_dir = tmp_path / "run"
    over = [o for o in tiny_overrides(data, run_dir) if not o.startswith(("data.batch_size", "data.prepare."))]
    over += [f"data.prepare.{k}={v}" for k, v in prep.items()] + ["data.dataset.portrait_shape=null"]
    ddp = [f"trainer.devices={world}", "+trainer.strategy=ddp"] if world > 1 else []
    cmd = [sys.executable, str(root / "train.py"), *over, *ddp, "data.batch_size=4", "global_batch=8",
           "trainer.max_epochs=1", "trainer.limit_val_batches=1", "evaluate=false", "checkpoint_every_n_steps=null"]
    r = subprocess.run(cmd, cwd=tmp_path, env=dict(os.environ, WANDB_MODE="disabled"), capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    m = re.search(r"global batch (\d+) = (\d+) per device x (\d+) device\(s\) x 1 node\(s\) x (\d+) accumulation; "
                  r"(\d+) optimiser steps per epoch; world size (\d+)", r.stdout + r.stderr)
    assert m, (r.stdout + r.stderr)[-3000:]
    total, per, devices, acc, steps, size = map(int, m.groups())
    assert (total, devices, size) == (8, world, world) and per * acc == 8 // world
    assert "24 training samples" in r.stdout + r.stderr
    ck = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ck["global_step"] == steps == 3, (ck["global_step"], steps)


def test_a_training_step_reads_the_device_once(tiny_synthetic, tmp_path, monkeypatch):
    """Host reads of tensor values (``bool()``, ``.item()``, ``.tolist()``) in one training step with the
    forward-pose toggle off: only the finite-loss check (on CUDA each such read waits for the GPU). The
    step also logs no Python float (which becomes a blocking host-to-device copy) outside logging steps."""
    from hydra.utils import instantiate

    from conftest import tiny_overrides
    from kbr.config import compose_config

    cfg = compose_config(tiny_overrides(tiny_synthetic, tmp_path), tmp_path)
    dm = instantiate(cfg.data, _partial_=True)(ar_aug=instantiate(cfg.aug.aspect_ratio))
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    model = instantiate(cfg.model, **cfg.loss)

    class Trainer:     # what training_step reads of its trainer
        log_every_n_steps, global_step = 50, 7

        class strategy:
            @staticmethod
            def reduce(tensor, reduce_op="mean"):
                return tensor

        class fit_loop:
            @staticmethod
            def _should_accumulate():
                return False

        class _logger_connector:
            should_update_logs = False

    monkeypatch.setattr(type(model), "trainer", property(lambda self: Trainer), raising=False)
    monkeypatch.setattr(type(model), "global_step", property(lambda self: 7), raising=False)
    monkeypatch.setattr(model, "optimizers", lambda: type("Opt", (), {"param_groups": [{"lr": 1e-4}]})())
    logged = []
    monkeypatch.setattr(model, "log", lambda name, value, **k: logged.append((name, value)))
    monkeypatch.setattr(model, "log_dict", lambda d, **k: logged.extend(d.items()))
    reads = []
    for name in ("__bool__", "item", "tolist"):
        orig = getattr(torch.Tensor, name)
        monkeypatch.setattr(torch.Tensor, name, lambda self, *a, _o=orig, _n=name, **k: (reads.append(_n), _o(self, *a, **k))[1])
    assert model.hparams.fwd_pose is False
    model.training_step(batch, 0)
    assert reads == ["__bool__"], reads
    assert all(isinstance(v, torch.Tensor) for _, v in logged), [n for n, v in logged if not isinstance(v, torch.Tensor)]
