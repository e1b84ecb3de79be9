"""Mannequin Challenge and KITTI training frames from ``kbr-prepare shards mannequin|kitti`` (the shard
format: kbr.data.shards; what these layouts store: kbr.data.shard_writer).

``MannequinShardDataset`` and ``KittiShardDataset`` are the file loaders with their frame hooks
(``read_frame``, ``has_frame``, ``frame_suffix``, ``native_shape``; Mannequin's per-frame ``intrinsics``)
answered from the shards, as ``SlowTVShardDataset`` does for SlowTV: support sampling, flips, jitter,
AR-Aug and redraws stay the file loaders' own code, so the same seed gives the same batches. KITTI's K
is the file loader's (derived from the native shape by the convention); only the shape comes from the
index. The factories ``mannequin_dataset`` and ``kitti_dataset`` pick files or shards (``data.format``);
the test split (ground truth the shards do not hold) always reads the file tree.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from kbr.data.base import FrameError, VideoDataset
from kbr.data.kitti import KittiRawDataset
from kbr.data.mannequin import MannequinDataset
from kbr.data.shards import ShardHooks, read_split_items, wants_shards


class MannequinShardDataset(ShardHooks, MannequinDataset):
    """MannequinDataset read from ``kbr-prepare shards mannequin``. Takes its arguments; ``shards`` is the
    shard folder or URL, ``shard_options`` open_shards' options; ``split_file`` defaults to the shards'
    copy ``splits/<mode>_files.txt``; ``root`` is accepted and ignored."""

    def __init__(self, shards: str | Path, mode: str = "train", split_file: str | Path | None = None, root=None,
                 shard_options: dict | None = None, **kwargs):
        kwargs.setdefault("max_offset", 5)
        VideoDataset.__init__(self, name=kwargs.pop("name", f"mannequin-shards[{mode}]"), mode=mode, **kwargs)
        idx = self.attach_shards(shards, "mannequin", shard_options)
        self.root, self.mode = self.shards, mode   # image_path: for messages only
        self.split_file = Path(split_file) if split_file else self.shards / "splits" / f"{mode}_files.txt"
        if not self.split_file.is_file():
            held = sorted(p.name for p in (self.shards / "splits").glob("*_files.txt"))
            raise FileNotFoundError(f"missing Mannequin split file '{self.split_file}' (the shards hold {held})")
        self.items = read_split_items(self.split_file, self._parse_line, self.has_frame, "<seq> <stem>",
                                self.frames.location)
        self._frame_K, self._calib_error = idx["frame_K"], idx["calib_error"]

    def shard_seq(self, seq: str) -> str:
        return f"{self.mode}/{seq}"   # one shard folder holds train and val, whose sequence names may repeat

    def intrinsics(self, seq: str, stem: str) -> np.ndarray:
        """The frame's K from its calibration.txt, stored per frame; FrameError where the file loader
        raises one (a calibration file it could not parse, a frame without an entry): redrawn alike."""
        q = self.frames.seq_id.get(self.shard_seq(seq))
        if q is not None and str(self._calib_error[q]):
            raise FrameError(str(self._calib_error[q]), source=f"{self.shard_seq(seq)}/calibration.txt")
        g = self.frames.lookup(self.shard_seq(seq), stem)
        if g < 0 or not np.isfinite(self._frame_K[g]).all():
            raise FrameError(f"frame {seq}/{stem} has no entry in its calibration.txt")
        K = np.eye(4)
        K[0, 0], K[1, 1], K[0, 2], K[1, 2] = self._frame_K[g]
        return K


class KittiShardDataset(ShardHooks, KittiRawDataset):
    """KittiRawDataset read from ``kbr-prepare shards kitti``. Takes its arguments; ``shards`` is the shard
    folder or URL, ``shard_options`` open_shards' options; ``split_file`` defaults to the shards' copy
    ``splits/<split>/<mode>_files.txt``; ``root`` is accepted and ignored."""

    def __init__(self, shards: str | Path, split: str = "eigen_benchmark", mode: str = "train",
                 split_file: str | Path | None = None, root=None, shard_options: dict | None = None, **kwargs):
        kwargs.setdefault("max_offset", 1)
        VideoDataset.__init__(self, name=kwargs.pop("name", f"kitti-shards[{split}/{mode}]"), mode=mode, **kwargs)
        self.attach_shards(shards, "kitti", shard_options)
        self.root = self.shards   # image_path: for messages only
        self.split_file = Path(split_file) if split_file else self.shards / "splits" / split / f"{mode}_files.txt"
        if not self.split_file.is_file():
            splits = self.shards / "splits"
            held = sorted(p.name for p in splits.iterdir()) if splits.is_dir() else []
            raise FileNotFoundError(f"missing KITTI split file '{self.split_file}' (splits in these shards: "
                                    f"{held or 'none'}; kbr-prepare shards kitti --split NAME writes another)")
        self.items = read_split_items(self.split_file, self._parse_line, self.has_frame,
                                "<date>/<drive>_sync <frame> <l|r>", self.frames.location)


def mannequin_dataset(root: str | Path, format: str = "files", shards_root: str | Path | None = None,
                      mode: str = "train", shard_options: dict | None = None, **kwargs) -> MannequinDataset:
    """``format``: ``files`` reads ``root``; ``shards`` reads ``shards_root`` (kbr-prepare shards mannequin)."""
    if wants_shards(format, mode, shards_root, "the Mannequin shards_root"):
        return MannequinShardDataset(shards_root, mode=mode, shard_options=shard_options, **kwargs)
    return MannequinDataset(root, mode=mode, **kwargs)


def kitti_dataset(root: str | Path, format: str = "files", shards_root: str | Path | None = None,
                  mode: str = "train", shard_options: dict | None = None, **kwargs) -> KittiRawDataset:
    """``format``: ``files`` reads ``root``; ``shards`` reads ``shards_root`` (kbr-prepare shards kitti)."""
    if wants_shards(format, mode, shards_root, "the KITTI shards_root"):
        return KittiShardDataset(shards_root, mode=mode, shard_options=shard_options, **kwargs)
    return KittiRawDataset(root, mode=mode, **kwargs)
