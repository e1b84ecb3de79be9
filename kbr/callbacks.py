"""Training plumbing that is not the method: atomic checkpoints with a fallback, the resume point."""
from __future__ import annotations

import logging
import math
import os
import time
import zipfile
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import RichProgressBar
from lightning.pytorch.plugins.io import TorchCheckpointIO

from kbr.io import temporary_path

log = logging.getLogger(__name__)

LAST, PREVIOUS = "last.ckpt", "last.prev.ckpt"


class AtomicCheckpointIO(TorchCheckpointIO):
    """Write to a uniquely named temporary file beside the checkpoint and rename: a crash mid-save
    never corrupts a checkpoint. The ``last.ckpt`` being replaced is kept as ``last.prev.ckpt``, the
    fallback when ``last.ckpt`` turns out unreadable (``find_resume_checkpoint``).

    Not Lightning's own atomic save: it goes through an fsspec transaction whose temporary file lives
    in the system's temporary folder, so on a cluster (checkpoints on a network file system) the final
    move is a copy across file systems, not an atomic rename, and a job killed during it leaves a
    truncated ``last.ckpt``."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options=None) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = temporary_path(path)
        try:
            torch.save(checkpoint, tmp)
            if path.name == LAST and path.is_file():
                os.replace(path, path.with_name(PREVIOUS))
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)


def checkpoint_is_readable(path: str | Path) -> bool:
    """A complete torch zip archive whose every member passes its CRC check (a truncated or
    corrupted file fails)."""
    try:
        with zipfile.ZipFile(path) as zf:
            return zf.testzip() is None
    except (OSError, zipfile.BadZipFile, EOFError, ValueError):
        return False


def find_resume_checkpoint(ckpt_dir: str | Path) -> Path | None:
    """``last.ckpt`` when readable, else ``last.prev.ckpt`` with a warning; None when neither exists.
    An unreadable checkpoint never silently means "start from scratch": with no readable one left
    this raises."""
    ckpt_dir = Path(ckpt_dir)
    last, prev = ckpt_dir / LAST, ckpt_dir / PREVIOUS
    if not last.exists() and not prev.exists():
        return None
    if last.exists() and checkpoint_is_readable(last):
        return last
    if prev.exists() and checkpoint_is_readable(prev):
        log.warning("%s is %s: resuming from the previous checkpoint %s", last,
                    "unreadable (truncated or corrupt)" if last.exists() else "missing", prev)
        return prev
    raise RuntimeError(f"no readable checkpoint to resume from in {ckpt_dir} ({LAST} and {PREVIOUS} are "
                       "truncated or corrupt); move them away to start from scratch, or pass ckpt_path=...")


def on_last_batch_of_epoch(trainer: L.Trainer) -> bool:
    """True in ``on_train_batch_end`` of an epoch's last batch.

    A checkpoint must not be written there. Lightning (2.6) restores such a checkpoint by closing
    the epoch, but then never marks the next epoch as started; a checkpoint written later in that
    next epoch looks like one of a finished epoch, and resuming from it (a second interruption) runs
    that epoch again from its start: a 3-epoch run resumed twice this way trained 24 steps instead
    of 18. The epoch-end checkpoint (after validation, on Lightning's well-trodden path) covers the
    step instead.
    """
    progress = trainer.fit_loop.epoch_loop.batch_progress
    return bool(progress.is_last_batch) or progress.current.ready >= trainer.num_training_batches


class LastCheckpoint(L.Callback):
    """Refresh ``<dirpath>/last.ckpt`` at the end of every training epoch and, when
    ``every_n_steps`` is set, every that many optimizer steps (mid-epoch: the loader's position
    travels with it, see ``kbr.datamodule.ResumableDataLoader``). A step checkpoint due on an
    epoch's last batch is written at that epoch's end (``on_last_batch_of_epoch``).

    (``ModelCheckpoint`` cannot do both: ``every_n_train_steps`` turns its epoch-end saving off, and
    ``save_last`` only refreshes when a top-k checkpoint is written.)
    """

    def __init__(self, dirpath: str | Path, every_n_steps: int | None = None):
        self.dirpath, self.every_n_steps = Path(dirpath), every_n_steps
        self._last_step = -1

    def _save(self, trainer: L.Trainer) -> None:
        if trainer.global_step == self._last_step or trainer.sanity_checking:
            return
        self._last_step = trainer.global_step
        trainer.save_checkpoint(self.dirpath / LAST, weights_only=False)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        n = self.every_n_steps
        if (n and trainer.global_step > 0 and trainer.global_step % n == 0 and not trainer.fit_loop._should_accumulate()
                and not on_last_batch_of_epoch(trainer)):
            self._save(trainer)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        self._save(trainer)


class CheckpointOnSignal(L.Callback):
    """On the scheduler's warning signal (submitit asks SLURM for SIGUSR2 ``signal_delay_s`` before
    the time limit or on preemption), write ``last.ckpt`` after the current step, then hand the
    signal to the handler that was installed before (submitit's: requeue the job and exit).

    The periodic ``last.ckpt`` already bounds what a kill loses; this makes a warned stop lose
    nothing. With several ranks the decision is synchronised, so every rank saves together. A signal
    seen on an epoch's last batch is acted on at that epoch's end, after its validation
    (``on_last_batch_of_epoch`` says why).
    """

    def __init__(self, dirpath: str | Path, signal_name: str = "SIGUSR2", requeue: str = "submitit",
                 check_every_n_steps: int = 10):
        import signal as _signal

        self.dirpath, self.signum = Path(dirpath), getattr(_signal, signal_name)
        # "scontrol": no launcher requeues a plain sbatch job, so after the checkpoint global rank 0
        # asks SLURM to (the job restarts from its own script, which resumes from last.ckpt).
        self.requeue = requeue
        # Under DDP the ranks agree on a pending signal through a collective: not on every step.
        self.check_every_n_steps = max(1, int(check_every_n_steps))
        self._previous = None
        self._pending: tuple | None = None

    def on_train_start(self, trainer, pl_module) -> None:
        import signal as _signal
        import threading

        if threading.current_thread() is not threading.main_thread():
            return
        self._previous = _signal.getsignal(self.signum)
        _signal.signal(self.signum, self._record)
        if os.environ.get("SUBMITIT_EXECUTOR") == "slurm":
            # SLURM's SIGTERM before a requeue or kill: submitit deliberately ignores it and waits for
            # SIGKILL. Lightning's own handler would turn it into an exception, and the job would report
            # a failure that the launcher may read before the requeued job replaces it. Give SIGTERM
            # back to the handler Lightning replaced (submitit's).
            original = getattr(trainer._signal_connector, "_original_handlers", {}).get(_signal.SIGTERM)
            if original is not None:
                _signal.signal(_signal.SIGTERM, original)

    def _record(self, signum, frame) -> None:
        log.warning("received signal %d: saving last.ckpt after this step", signum)
        self._pending = (signum, frame)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        # Every rank reaches an epoch's last batch together, so deferring keeps them in step.
        if on_last_batch_of_epoch(trainer):
            return
        if trainer.world_size > 1 and trainer.global_step % self.check_every_n_steps:
            return
        self._save_and_hand_over(trainer)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        self._save_and_hand_over(trainer)

    def _save_and_hand_over(self, trainer) -> None:
        pending = self._pending is not None
        if trainer.world_size > 1:
            pending = trainer.strategy.reduce_boolean_decision(pending, all=False)
        if not pending:
            return
        trainer.save_checkpoint(self.dirpath / LAST, weights_only=False)
        signum, frame = self._pending or (self.signum, None)
        self._pending = None
        if self.requeue == "scontrol":
            self._requeue_with_scontrol(trainer)
        self._hand_over(signum, frame)

    @staticmethod
    def _requeue_with_scontrol(trainer) -> None:
        import subprocess

        job = os.environ.get("SLURM_JOB_ID")   # an array task's own id: requeues that task only
        if not job or not trainer.is_global_zero:
            return
        r = subprocess.run(["scontrol", "requeue", job], capture_output=True, text=True)
        if r.returncode == 0:
            log.warning("requeued SLURM job %s; it resumes from %s", job, trainer.default_root_dir)
        else:
            log.error("`scontrol requeue %s` failed (%s): the job ends here; resubmit it to resume from last.ckpt",
                      job, (r.stderr or r.stdout).strip())

    def on_train_end(self, trainer, pl_module) -> None:
        import signal as _signal

        if self._previous is not None:
            _signal.signal(self.signum, self._previous)
            self._previous = None

    def _hand_over(self, signum, frame) -> None:
        import signal as _signal

        previous, self._previous = self._previous, None
        _signal.signal(signum, previous if previous is not None else _signal.SIG_DFL)
        if callable(previous):
            previous(signum, frame)
        elif previous != _signal.SIG_IGN:
            os.kill(os.getpid(), signum)


class BatchPlanLog(L.Callback):
    """One line at the start of training: the global batch and how it is made, the optimiser steps
    per epoch and the world size (a changed cluster shape shows in the log, not in the curves)."""

    def on_train_start(self, trainer, pl_module) -> None:
        if not trainer.is_global_zero:
            return
        dm, acc = trainer.datamodule, int(trainer.accumulate_grad_batches)
        per = int(getattr(dm, "batch_size", 0) or 0)
        batches = trainer.num_training_batches
        steps = math.ceil(batches / acc) if math.isfinite(batches) else "?"
        log.info("global batch %d = %d per device x %d device(s) x %d node(s) x %d accumulation; %s optimiser "
                 "steps per epoch; world size %d", per * trainer.num_devices * trainer.num_nodes * acc, per,
                 trainer.num_devices, trainer.num_nodes, acc, steps, trainer.world_size)


class DataWaitLog(L.Callback):
    """``train/data_wait_s`` (mean seconds per batch the loop blocked waiting for the data loader) and
    ``train/data_wait_frac`` (that wait over the wall time), over the batches since the last logging
    step: a starved GPU shows on the dashboard. Logged on logging steps only, as one Python float
    made a device tensor is a blocking copy."""

    def __init__(self):
        self._t0, self._wait0, self._batches0 = None, 0.0, 0

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        self._t0 = None   # the epoch's first wait includes the workers' start-up: measured after it

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        loader = trainer.train_dataloader
        if not hasattr(loader, "wait_s"):
            return
        now = time.perf_counter()
        if self._t0 is not None and not is_logging_step(trainer):
            return
        n = loader.batches_served - self._batches0
        if self._t0 is not None and n > 0:
            wait = loader.wait_s - self._wait0
            bs = int(batch["imgs"].shape[0]) if isinstance(batch, dict) and "imgs" in batch else 1
            pl_module.log("train/data_wait_s", wait / n, batch_size=bs)
            pl_module.log("train/data_wait_frac", min(1.0, wait / (now - self._t0)), batch_size=bs)
        self._t0, self._wait0, self._batches0 = now, loader.wait_s, loader.batches_served


def is_logging_step(trainer) -> bool:
    """Whether the step metrics logged now reach the loggers (Lightning's own rule, which it applies
    right after ``on_train_batch_end``; a value logged on another step waits for the next write)."""
    if trainer.fit_loop._should_accumulate():
        return False
    return bool(trainer._logger_connector.should_update_logs)


class ProgressBar(RichProgressBar):
    """Rich progress bar that reads the metrics every ``metrics_every_n_steps`` batches (default: the
    trainer's ``log_every_n_steps``) instead of every batch: each read copies every ``prog_bar`` metric
    to the host, a synchronisation per metric and step on a GPU."""

    def __init__(self, metrics_every_n_steps: int | None = None, **kwargs):
        super().__init__(**kwargs)
        self.metrics_every_n_steps = metrics_every_n_steps
        self._skip_metrics = False

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        every = max(1, self.metrics_every_n_steps or trainer.log_every_n_steps)
        self._skip_metrics = (batch_idx + 1) % every != 0
        try:
            super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)
        finally:
            self._skip_metrics = False

    def _update_metrics(self, trainer, pl_module) -> None:
        if not self._skip_metrics:
            super()._update_metrics(trainer, pl_module)
