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
from kbr.data.shards import FrameItems, ShardFrames, decode_frame, open_shards, require_litdata


def read_items(split_file: Path, parse_line, has_frame, expected: str, where: str | Path) -> FrameItems:
    """A split file's items by the file loader's ``parse_line``, every frame checked against the shards
    (as ``VideoDataset.read_split`` checks the disk); errors name the file and line."""
    items, missing = FrameItems(), []
    for n, line in enumerate(split_file.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            seq, stem = parse_line(line.split())
            items.append(seq, stem)
        except (ValueError, IndexError, KeyError):
            raise ValueError(f"{split_file}:{n}: expected '{expected}', got '{line}'") from None
        if not has_frame(seq, stem):
            missing.append(f"{seq}/{stem}")
    if missing:
        raise FileNotFoundError(f"split file '{split_file}' names {len(missing)} frames absent from the shards "
                                f"'{where}', e.g. {missing[:3]}")
    if not items:
        raise ValueError(f"split file '{split_file}' is empty: expected lines '{expected}'")
    return items


class ShardHooks:
    """VideoDataset's frame hooks read from a shard folder; ``shard_seq`` maps an item's sequence to the
    shards' name for it. Put first in the bases, before the file loader it stands in for."""

    shards: Path
    frames: ShardFrames
    _native: dict[str, tuple[int, int]]

    def attach_shards(self, shards: str | Path, kind: str, shard_options: dict | None) -> dict[str, np.ndarray]:
        """Open the shards (a folder, or a URL through the node's chunk cache: kbr.data.shards.open_shards),
        checked to hold ``kind``, and return the index keys only that layout has; ``self.shards`` is then
        the local folder with the index and the split files."""
        self.frames = open_shards(shards, shard_options)
        self.shards = Path(self.frames.folder)
        if self.frames.kind != kind:
            raise ValueError(f"shard folder '{shards}' holds {self.frames.kind} shards, not {kind}: write them with "
                             f"kbr-prepare shards {kind} --root ROOT --out DIR")
        return self.frames.extra

    def shard_seq(self, seq: str) -> str:
        return seq

    def has_frame(self, seq: str, stem: str) -> bool:
        return self.frames.lookup(self.shard_seq(seq), stem) >= 0

    def read_frame(self, seq: str, stem: str, reduce: int = 1) -> np.ndarray:
        return decode_frame(self.frames.read(self.shard_seq(seq), stem), reduce,
                            f"{seq}/{stem} in '{self.frames.location}'")

    def frame_suffix(self, seq: str) -> str:
        return str(self.frames.exts[self.frames.seq_id[self.shard_seq(seq)]]).lower()

    def native_shape(self, seq: str) -> tuple[int, int]:
        if seq not in self._native:
            h, w = self.frames.shapes[self.frames.seq_id[self.shard_seq(seq)]]
            self._native[seq] = (int(h), int(w))
        return self._native[seq]

    def load_eval(self, i: int) -> dict:
        raise NotImplementedError("ground truth is not in the shards: evaluate from the file tree "
                                  "(mannequin_dataset and kitti_dataset build the file loader for mode=test)")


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
        self.items = read_items(self.split_file, self._parse_line, self.has_frame, "<seq> <stem>",
                                self.frames.location)
        self._frame_K, self._calib_error = idx["frame_K"], idx["calib_error"]

    def shard_seq(self, seq: str) -> str:
        return f"{self.mode}/{seq}"   # one shard folder holds train and val, whose sequence names may repeat

    def intrinsics(self, seq: str, stem: str) -> np.ndarray:
        """The frame's K from its calibration.txt, stored per frame; FrameError where the file loader
        raises one (a calibration file it could not parse, a frame without an entry): redrawn alike."""
        q = self.frames.seq_id.get(self.shard_seq(seq))
        if q is not None and str(self._calib_error[q]):
            raise FrameError(str(self._calib_error[q]))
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
        self.items = read_items(self.split_file, self._parse_line, self.has_frame,
                                "<date>/<drive>_sync <frame> <l|r>", self.frames.location)


def _shards_wanted(format: str, mode: str, shards_root, key: str) -> bool:
    """Whether ``data.format`` asks for shards here; the test split always reads files."""
    if format not in ("files", "shards"):
        raise ValueError(f"data.format must be 'files' or 'shards', got '{format}'")
    if format == "files" or mode == "test":
        return False
    if not shards_root:
        raise ValueError(f"data.format=shards needs {key}: the folder kbr-prepare shards wrote")
    require_litdata()
    return True


def mannequin_dataset(root: str | Path, format: str = "files", shards_root: str | Path | None = None,
                      mode: str = "train", shard_options: dict | None = None, **kwargs) -> MannequinDataset:
    """``format``: ``files`` reads ``root``; ``shards`` reads ``shards_root`` (kbr-prepare shards mannequin)."""
    if _shards_wanted(format, mode, shards_root, "the Mannequin shards_root"):
        return MannequinShardDataset(shards_root, mode=mode, shard_options=shard_options, **kwargs)
    return MannequinDataset(root, mode=mode, **kwargs)


def kitti_dataset(root: str | Path, format: str = "files", shards_root: str | Path | None = None,
                  mode: str = "train", shard_options: dict | None = None, **kwargs) -> KittiRawDataset:
    """``format``: ``files`` reads ``root``; ``shards`` reads ``shards_root`` (kbr-prepare shards kitti)."""
    if _shards_wanted(format, mode, shards_root, "the KITTI shards_root"):
        return KittiShardDataset(shards_root, mode=mode, shard_options=shard_options, **kwargs)
    return KittiRawDataset(root, mode=mode, **kwargs)
