"""LightningDataModule: builds the datasets from config and serves shape-grouped, resumable batches."""
from __future__ import annotations

import logging
import time
from typing import Callable

import lightning as L
import torch
from torch.utils.data import DataLoader

from kbr.augment import AspectRatioAug, PhotometricAug
from kbr.data.sampler import GroupedBatchSampler

log = logging.getLogger(__name__)


# Signals a cluster sends to every process of a job: SLURM's SIGTERM before a requeue, preemption or
# scancel, the time-limit warning (SIGUSR2 for submitit, SIGUSR1 for Lightning's own requeue).
CLUSTER_SIGNALS = ("SIGTERM", "SIGUSR1", "SIGUSR2")


def leave_cluster_signals_to_the_main_process(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: a worker ignores the job-wide signals. Killed by them, it made the
    main process raise "DataLoader worker ... is killed by signal: Terminated", and submitit recorded a
    job failure instead of a requeue; the main process checkpoints and exits, and the workers go with it."""
    import signal

    for name in CLUSTER_SIGNALS:
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_IGN)


class _WaitTimedIterator:
    """A loader's iterator that adds the time each ``next()`` blocks to ``loader.wait_s``: the time
    the training loop waited for data (zero while the workers keep ahead)."""

    def __init__(self, it, loader: "ResumableDataLoader"):
        self._it, self._loader = it, loader

    def __iter__(self):
        return self

    def __next__(self):
        t0 = time.perf_counter()
        try:
            batch = next(self._it)
        finally:
            self._loader.wait_s += time.perf_counter() - t0
        self._loader.batches_served += 1
        return batch

    def __len__(self):
        return len(self._it)

    def __getattr__(self, name):
        return getattr(self._it, name)


class ResumableDataLoader(DataLoader):
    """A DataLoader whose position travels in Lightning checkpoints (Lightning saves ``state_dict()``
    of stateful loaders and calls ``load_state_dict`` before iterating again).

    ``progress()`` returns the number of batches of the current epoch that training has finished:
    the checkpoint is written after a batch's optimizer step, so those are exactly the batches a
    resumed run must skip. Batches the workers had prefetched are loaded again, with the same seeds.
    ``epoch()`` is the epoch each new iterator serves (Lightning announces epochs only to a
    ``sampler``, never to a ``batch_sampler``). ``wait_s`` and ``batches_served`` accumulate the time
    spent waiting for batches and their number (read by ``kbr.callbacks.DataWaitLog``).
    """

    def __init__(self, *args, progress: Callable[[], int] | None = None, epoch: Callable[[], int] | None = None,
                 **kwargs):
        super().__init__(*args, **kwargs)
        self.progress, self.epoch = progress, epoch
        self.wait_s, self.batches_served = 0.0, 0

    def __iter__(self):
        if self.epoch is not None:
            self.batch_sampler.set_epoch(self.epoch())
        return _WaitTimedIterator(super().__iter__(), self)

    def state_dict(self) -> dict:
        sampler = self.batch_sampler
        sampler.batches_done = self.progress() if self.progress is not None else 0
        return sampler.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.batch_sampler.load_state_dict(state)


def attach_ar_aug(dataset, ar_aug: AspectRatioAug | None) -> None:
    for d in getattr(dataset, "datasets", [dataset]):
        d.ar_aug = ar_aug


class VideoDataModule(L.LightningDataModule):
    """``dataset`` is a partial constructor taking ``mode``, ``randomize_supports`` and ``augment``;
    ``prepare`` (optional) is called once per node before any dataset is built (e.g. to render the
    embedded synthetic dataset). ``ar_aug`` is drawn once per training batch by the sampler and
    applied in the workers. Validation uses randomised supports when training does, as the official
    loaders."""

    def __init__(self, dataset: Callable, name: str = "dataset", prepare: Callable | None = None,
                 batch_size: int = 8, num_workers: int = 2, val_num_workers: int | None = None,
                 randomize_supports: bool = True,
                 augment: PhotometricAug | None = None, val_mode: str | None = "val", test_mode: str | None = "test",
                 seed: int = 0, eval: dict | None = None, root: str | None = None,
                 ref_shape: tuple[int, int] | None = None, samples_per_epoch: dict[str, int] | None = None,
                 replacement: bool = False, interleave: str = "shuffle", ar_aug: AspectRatioAug | None = None,
                 persistent_workers: bool = True, format: str = "files", shards_root: str | None = None,
                 shard_options: dict | None = None):
        super().__init__()
        self.dataset_fn, self.prepare_fn, self.name = dataset, prepare, name
        self.batch_size, self.num_workers = batch_size, num_workers
        # Validation is a small share of the loading (the official code gives it one worker).
        self.val_num_workers = min(num_workers, 2) if val_num_workers is None else val_num_workers
        self.randomize_supports, self.augment = randomize_supports, augment
        self.val_mode, self.test_mode, self.seed = val_mode, test_mode, seed
        self.eval_cfg = dict(eval or {})
        self.root, self.ref_shape = root, ref_shape  # informational: read by configs and tools
        # Informational too: the dataset constructors get data.format, data.shards_root and
        # data.shard_options themselves.
        self.format, self.shards_root, self.shard_options = format, shards_root, shard_options
        self.samples_per_epoch = dict(samples_per_epoch or {})
        self.replacement, self.interleave, self.ar_aug = replacement, interleave, ar_aug
        self.persistent_workers = persistent_workers
        self.train_set = self.val_set = None

    def prepare_data(self) -> None:
        if self.prepare_fn is not None:
            self.prepare_fn()

    def setup(self, stage: str | None = None) -> None:
        if stage in (None, "fit") and self.train_set is None:
            self.train_set = self.dataset_fn(mode="train", randomize_supports=self.randomize_supports,
                                             augment=self.augment)
            attach_ar_aug(self.train_set, self.ar_aug)
            if self.val_mode:
                self.val_set = self.dataset_fn(mode=self.val_mode, randomize_supports=self.randomize_supports,
                                               augment=None)
            log.info("%s: %d training samples, %d validation samples", self.name, len(self.train_set),
                     len(self.val_set) if self.val_set is not None else 0)

    def _progress(self) -> int:
        return int(self.trainer.fit_loop.epoch_loop.batch_progress.current.processed)

    def _epoch(self) -> int:
        return int(self.trainer.fit_loop.epoch_progress.current.processed)

    def _loader(self, ds, train: bool) -> DataLoader:
        rank, world = 0, 1
        if self.trainer is not None:
            rank, world = self.trainer.global_rank, self.trainer.world_size
        mix = train and bool(self.samples_per_epoch) and hasattr(ds, "source")
        n = len(ds)
        sampler = GroupedBatchSampler(
            [ds.group(i) for i in range(n)], self.batch_size, shuffle=train, drop_last=train, seed=self.seed,
            rank=rank, world_size=world, sources=[ds.source(i) for i in range(n)] if hasattr(ds, "source") else None,
            samples_per_source=self.samples_per_epoch if mix else None, replacement=self.replacement,
            interleave=self.interleave, item_seeds=True,
            ar_aug=self.ar_aug if train else None, shapes=[ds.item_shape(i) for i in range(n)] if train else None)
        workers = self.num_workers if train else self.val_num_workers
        return ResumableDataLoader(
            ds, batch_sampler=sampler, num_workers=workers, persistent_workers=self.persistent_workers and workers > 0,
            pin_memory=torch.cuda.is_available(), progress=self._progress if train and self.trainer else None,
            epoch=self._epoch if train and self.trainer else None,
            # Its own generator: creating an iterator never draws from the global RNG, which a
            # resumed run restores from the checkpoint.
            generator=torch.Generator().manual_seed(self.seed),
            worker_init_fn=leave_cluster_signals_to_the_main_process if workers > 0 else None)

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, train=True)

    def val_dataloader(self):
        return self._loader(self.val_set, train=False) if self.val_set is not None else []

    def test_items(self):
        """Ground-truth items (image, depth, K) of the test split, at native resolution."""
        ds = self.dataset_fn(mode=self.test_mode, randomize_supports=False, augment=None)
        for i in range(len(ds)):
            yield ds.load_eval(i)
