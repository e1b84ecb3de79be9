"""Batches that never mix groups (image shapes, datasets), interleaved, DDP-aware, seeded."""
from __future__ import annotations

from collections import defaultdict
from typing import Hashable, Iterator, Sequence

import numpy as np
from torch.utils.data import Sampler


class GroupedBatchSampler(Sampler[list[int]]):
    """Shuffle within each group, cut into batches, then shuffle the order of all batches.

    Each epoch re-shuffles from ``seed + epoch`` (call ``set_epoch``; the Lightning datamodule does).
    With ``world_size > 1`` every rank takes a distinct, equally long share of the batches.
    """

    def __init__(self, groups: Sequence[Hashable], batch_size: int, shuffle: bool = True, drop_last: bool = True,
                 seed: int = 0, rank: int = 0, world_size: int = 1, sources: Sequence[Hashable] | None = None,
                 samples_per_source: dict[Hashable, int] | None = None):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.groups = list(groups)
        self.by_group: dict[Hashable, list[int]] = defaultdict(list)
        for i, g in enumerate(self.groups):
            self.by_group[g].append(i)
        self.by_source: dict[Hashable, np.ndarray] | None = None
        self.samples_per_source = dict(samples_per_source or {})
        if self.samples_per_source:
            if sources is None:
                raise ValueError("samples_per_source needs the source of every item")
            srcs = np.asarray(list(sources), dtype=object)
            self.by_source = {s: np.flatnonzero(srcs == s) for s in dict.fromkeys(sources)}
            unknown = set(self.samples_per_source) - set(self.by_source)
            if unknown:
                raise KeyError(f"samples_per_source names unknown datasets {sorted(map(str, unknown))} "
                               f"(have {sorted(map(str, self.by_source))})")
        self.batch_size, self.shuffle, self.drop_last = batch_size, shuffle, drop_last
        self.seed, self.rank, self.world_size, self.epoch = seed, rank, world_size, 0
        self._cache: tuple[int, list[list[int]]] | None = None   # (epoch, batches)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _epoch_groups(self, rng: np.random.Generator) -> dict[Hashable, list[int]]:
        """This epoch's items per group: all of them, or a fresh random subset of each source."""
        if self.by_source is None:
            return self.by_group
        chosen = []
        for s, idx in self.by_source.items():
            n = self.samples_per_source.get(s, len(idx))
            # Without replacement while the dataset is large enough, so all of it is seen over epochs.
            chosen.append(rng.choice(idx, size=n, replace=n > len(idx)))
        out: dict[Hashable, list[int]] = defaultdict(list)
        for i in np.sort(np.concatenate(chosen)) if chosen else []:
            out[self.groups[i]].append(int(i))
        return out

    def _batches(self) -> list[list[int]]:
        rng = np.random.default_rng([self.seed, self.epoch])
        batches = []
        by_group = self._epoch_groups(rng)
        for key in sorted(by_group, key=str):
            idx = np.array(by_group[key])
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

    def _epoch_batches(self) -> list[list[int]]:
        # len() and iter() both need this epoch's batches: shuffle large datasets only once.
        if self._cache is None or self._cache[0] != self.epoch:
            self._cache = (self.epoch, self._batches())
        return self._cache[1]

    def __iter__(self) -> Iterator[list[int]]:
        yield from self._epoch_batches()

    def __len__(self) -> int:
        return len(self._epoch_batches())
