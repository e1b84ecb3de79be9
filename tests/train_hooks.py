"""Test-only Lightning callbacks, loaded through Hydra (``+callbacks.x._target_=train_hooks.X``) with
the tests folder on PYTHONPATH."""
import os
import signal
import time

import lightning as L


class KillAfterStep(L.Callback):
    """SIGKILL the training process right after a given optimizer step (after that step's checkpoint,
    when one is due: ``LastCheckpoint`` runs first); ``at="epoch_end"``: in ``on_train_epoch_end``
    of the epoch that ends with that step, after the epoch-end checkpoint."""

    def __init__(self, step: int, at: str = "batch_end"):
        if at not in ("batch_end", "epoch_end"):
            raise ValueError(f"at must be 'batch_end' or 'epoch_end', got '{at}'")
        self.step, self.at = step, at

    def _kill(self, trainer):
        if trainer.global_step == self.step:
            os.kill(os.getpid(), signal.SIGKILL)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if self.at == "batch_end":
            self._kill(trainer)

    def on_train_epoch_end(self, trainer, pl_module):
        if self.at == "epoch_end":
            self._kill(trainer)


class SignalAfterStep(L.Callback):
    """Send the process SIGUSR2 (the scheduler's warning) right after a given optimizer step; the
    ``CheckpointOnSignal`` callback, which runs before this one, acts on it after the next step."""

    def __init__(self, step: int):
        self.step = step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step == self.step:
            os.kill(os.getpid(), signal.SIGUSR2)


class SleepPerStep(L.Callback):
    """Stretch each step in wall time only (numerics untouched), so a scheduler can interrupt a
    tiny run mid-training."""

    def __init__(self, seconds: float):
        self.seconds = seconds

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        time.sleep(self.seconds)


class PoisonWeightsOnRank(L.Callback):
    """Before a given step, fill one depth-network weight with NaN on one DDP rank only: that
    rank's loss turns non-finite while the others' stay finite."""

    def __init__(self, rank: int, step: int):
        self.rank, self.step = rank, step

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.global_rank == self.rank and trainer.global_step == self.step:
            import torch

            with torch.no_grad():
                next(pl_module.depth_net.parameters()).fill_(float("nan"))


class RecordBatches(L.Callback):
    """Append each training batch's dataset indices to ``<default_root_dir>/batches_rank<R>.txt``, one
    line ``epoch indices...`` per batch (``<i>r``: item ``i`` replaced a sample that failed to load), so
    a test can compare what each DDP rank trained on."""

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        path = os.path.join(trainer.default_root_dir, f"batches_rank{trainer.global_rank}.txt")
        with open(path, "a") as f:
            items = [f"{int(i)}{'r' if int(r) else ''}" for i, r in zip(batch["index"], batch["redraws"])]
            f.write(f"{trainer.current_epoch} {' '.join(items)}\n")


class RecordItems(L.Callback):
    """Append every training batch's item indices, per rank and epoch, to ``<folder>/rank<r>.jsonl``."""

    def __init__(self, folder: str):
        self.folder = folder

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        import json

        os.makedirs(self.folder, exist_ok=True)
        with open(os.path.join(self.folder, f"rank{trainer.global_rank}.jsonl"), "a") as fh:
            fh.write(json.dumps({"epoch": trainer.current_epoch, "batch": batch_idx,
                                 "requested": [int(i) for i in batch["requested"]]}) + "\n")
