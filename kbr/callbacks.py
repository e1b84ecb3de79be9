"""Training plumbing that is not the method: atomic checkpoints with a fallback, the resume point."""
from __future__ import annotations

import logging
import math
import os
import zipfile
from pathlib import Path
from typing import Any

import lightning as L
import torch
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

    def __init__(self, dirpath: str | Path, signal_name: str = "SIGUSR2"):
        import signal as _signal

        self.dirpath, self.signum = Path(dirpath), getattr(_signal, signal_name)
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
        if not on_last_batch_of_epoch(trainer):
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
        self._hand_over(signum, frame)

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
