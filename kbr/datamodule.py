"""LightningDataModule: builds the datasets from config and serves shape-grouped batches."""
from __future__ import annotations

import logging
from typing import Callable

import lightning as L
import torch
from torch.utils.data import DataLoader

from kbr.augment import PhotometricAug
from kbr.data.sampler import GroupedBatchSampler

log = logging.getLogger(__name__)


class VideoDataModule(L.LightningDataModule):
    """``dataset`` is a partial constructor taking ``mode``, ``randomize_supports`` and ``augment``;
    ``prepare`` (optional) is called once per node before any dataset is built (e.g. to render the
    embedded synthetic dataset)."""

    def __init__(self, dataset: Callable, name: str = "dataset", prepare: Callable | None = None,
                 batch_size: int = 8, num_workers: int = 2, randomize_supports: bool = True,
                 augment: PhotometricAug | None = None, val_mode: str | None = "val", test_mode: str | None = "test",
                 seed: int = 0, eval: dict | None = None, root: str | None = None,
                 ref_shape: tuple[int, int] | None = None, samples_per_epoch: dict[str, int] | None = None):
        super().__init__()
        self.dataset_fn, self.prepare_fn, self.name = dataset, prepare, name
        self.batch_size, self.num_workers = batch_size, num_workers
        self.randomize_supports, self.augment = randomize_supports, augment
        self.val_mode, self.test_mode, self.seed = val_mode, test_mode, seed
        self.eval_cfg = dict(eval or {})
        self.root, self.ref_shape = root, ref_shape  # informational: read by configs and tools
        self.samples_per_epoch = dict(samples_per_epoch or {})
        self.train_set = self.val_set = None

    def prepare_data(self) -> None:
        if self.prepare_fn is not None:
            self.prepare_fn()

    def setup(self, stage: str | None = None) -> None:
        if stage in (None, "fit") and self.train_set is None:
            self.train_set = self.dataset_fn(mode="train", randomize_supports=self.randomize_supports,
                                             augment=self.augment)
            if self.val_mode:
                self.val_set = self.dataset_fn(mode=self.val_mode, randomize_supports=False, augment=None)
            log.info("%s: %d training samples, %d validation samples", self.name, len(self.train_set),
                     len(self.val_set) if self.val_set is not None else 0)

    def _loader(self, ds, shuffle: bool) -> DataLoader:
        rank, world = 0, 1
        if self.trainer is not None:
            rank, world = self.trainer.global_rank, self.trainer.world_size
        mix = shuffle and bool(self.samples_per_epoch) and hasattr(ds, "source")
        sampler = GroupedBatchSampler([ds.group(i) for i in range(len(ds))], self.batch_size, shuffle=shuffle,
                                      drop_last=shuffle, seed=self.seed, rank=rank, world_size=world,
                                      sources=[ds.source(i) for i in range(len(ds))] if mix else None,
                                      samples_per_source=self.samples_per_epoch if mix else None)
        if self.trainer is not None:
            sampler.set_epoch(self.trainer.current_epoch)
        return DataLoader(ds, batch_sampler=sampler, num_workers=self.num_workers,
                          persistent_workers=False, pin_memory=torch.cuda.is_available())

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, shuffle=True)

    def val_dataloader(self):
        return self._loader(self.val_set, shuffle=False) if self.val_set is not None else []

    def test_items(self):
        """Ground-truth items (image, depth, K) of the test split, at native resolution."""
        ds = self.dataset_fn(mode=self.test_mode, randomize_supports=False, augment=None)
        for i in range(len(ds)):
            yield ds.load_eval(i)
