"""Batches that never mix groups (image shapes, datasets), interleaved, DDP-aware, seeded."""
from __future__ import annotations

from collections import defaultdict
from typing import Hashable, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Sampler


class GroupedBatchSampler(Sampler[list[int]]):
    """Shuffle within each group, cut into batches, then shuffle the order of all batches.

    Each epoch re-shuffles from ``seed + epoch`` (call ``set_epoch``; the Lightning datamodule does).
    With ``world_size > 1`` every rank takes a distinct, equally long share of the batches.
    """

    def __init__(self, groups: Sequence[Hashable], batch_size: int, shuffle: bool = True, drop_last: bool = True,
                 seed: int = 0, rank: int = 0, world_size: int = 1):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.by_group: dict[Hashable, list[int]] = defaultdict(list)
        for i, g in enumerate(groups):
            self.by_group[g].append(i)
        self.batch_size, self.shuffle, self.drop_last = batch_size, shuffle, drop_last
        self.seed, self.rank, self.world_size, self.epoch = seed, rank, world_size, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _batches(self) -> list[list[int]]:
        rng = np.random.default_rng([self.seed, self.epoch])
        batches = []
        for key in sorted(self.by_group, key=str):
            idx = np.array(self.by_group[key])
            if self.shuffle:
                idx = rng.permutation(idx)
            for s in range(0, len(idx), self.batch_size):
                b = idx[s:s + self.batch_size].tolist()
                if len(b) == self.batch_size or not self.drop_last:
                    batches.append(b)
        if self.shuffle:
            batches = [batches[i] for i in rng.permutation(len(batches))]
        n = len(batches) // self.world_size * self.world_size if self.world_size > 1 else len(batches)
        return batches[self.rank:n:self.world_size]

    def __iter__(self) -> Iterator[list[int]]:
        yield from self._batches()

    def __len__(self) -> int:
        return len(self._batches())
