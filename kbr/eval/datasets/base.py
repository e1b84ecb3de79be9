"""Shared pieces of the evaluation-dataset loaders and the targets ``.npz`` they export.

Every loader reads its dataset's own on-disk layout and yields items
``{"image": uint8 (H, W, 3) RGB, "depth": float32 (H, W) metres (0 = invalid), "K": float32 (4, 4),
"name": str}`` plus, where the dataset has them, ``edge`` (bool (H, W) depth boundaries), ``cat``
and ``subcat``. ``export_targets`` writes them once to ``<name>.npz`` for ``kbr-eval``.
"""
from __future__ import annotations

import os
from pathlib import Path
import numpy as np

from kbr.data.base import FrameError, read_image


class DatasetNotFound(FileNotFoundError):
    """An evaluation dataset is not on disk: the message names the folder and how to get it."""


def require_dir(path: Path, dataset: str, layout: str, how: str) -> Path:
    path = Path(path)
    if not path.is_dir():
        raise DatasetNotFound(f"{dataset}: folder '{path}' does not exist. Expected {layout}. {how}")
    return path


def require_file(path: Path, what: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing {what} '{path}'")
    return path


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    K = np.eye(4, dtype=np.float32)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = fx, fy, cx, cy
    return K


def read_split_lines(path: Path, n_fields: int, expected: str) -> list[list[str]]:
    """Whitespace-separated split lines with exactly ``n_fields`` fields (errors name the line)."""
    path = require_file(path, "split file")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != n_fields:
            raise ValueError(f"{path}:{n}: expected '{expected}', got '{line}'")
        rows.append(parts)
    if not rows:
        raise ValueError(f"split file '{path}' is empty: expected lines '{expected}'")
    return rows


class EvalDataset:
    """Base class: subclasses fill ``self.items`` and implement ``load(i)``."""

    name = "eval"
    source = ""      # where the data was read from (set by create_eval_dataset)

    def __init__(self) -> None:
        self.items: list = []

    def __len__(self) -> int:
        return len(self.items)

    def load(self, i: int) -> dict:
        raise NotImplementedError

    def load_image(self, i: int) -> np.ndarray:
        """Only the RGB image (predictions need nothing else). Subclasses may make it cheaper."""
        return self.load(i)["image"]

    @staticmethod
    def read_rgb(path: Path) -> np.ndarray:
        try:
            return read_image(path)
        except FrameError as e:
            raise FileNotFoundError(str(e)) from None


def export_targets(dataset: EvalDataset, path: str | Path, progress: bool = True) -> Path:
    """Write the ground truth of every item to ``path`` (.npz), atomically.

    Keys: ``depth`` (N, H, W) float32 and ``K`` (N, 4, 4); ``shape`` (N, 2) holds each item's own
    size when sizes differ (KITTI drives): smaller maps are zero-padded at the bottom/right, which
    keeps K valid, and ``kbr-eval`` crops them back. ``names``, and ``edge``/``cat``/``subcat`` when
    the dataset has them.
    """
    from tqdm import tqdm

    path = Path(path)
    depths, Ks, edges, cats, subcats, names = [], [], [], [], [], []
    for i in tqdm(range(len(dataset)), desc=f"targets {dataset.name}", disable=not progress):
        item = dataset.load(i)
        d = np.asarray(item["depth"], np.float32)
        if d.ndim != 2:
            raise ValueError(f"{dataset.name}: item {i} ({item.get('name')}) depth has shape {d.shape}, expected (H, W)")
        depths.append(d)
        Ks.append(np.asarray(item["K"], np.float32))
        names.append(str(item.get("name", i)))
        if "edge" in item:
            edges.append(np.asarray(item["edge"], bool))
        if "cat" in item:
            cats.append(str(item["cat"]))
            subcats.append(str(item.get("subcat", "")))
    if not depths:
        raise ValueError(f"{dataset.name}: no items to export")
    shapes = np.array([d.shape for d in depths], np.int32)
    H, W = shapes.max(0)
    out = {"depth": _stack_padded(depths, H, W, np.float32), "K": np.stack(Ks), "names": np.array(names),
           "source": np.array(getattr(dataset, "source", ""))}
    if (shapes != shapes[0]).any():
        out["shape"] = shapes
    if edges:
        out["edge"] = _stack_padded(edges, H, W, bool)
    if cats:
        out["cat"], out["subcat"] = np.array(cats), np.array(subcats)
    return save_npz(path, **out)


def _stack_padded(arrays: list[np.ndarray], H: int, W: int, dtype) -> np.ndarray:
    out = np.zeros((len(arrays), H, W), dtype)
    for i, a in enumerate(arrays):
        out[i, :a.shape[0], :a.shape[1]] = a
    return out


def save_npz(path: str | Path, **arrays) -> Path:
    """``np.savez`` to ``<path>.tmp`` then rename: an interrupted export never leaves a broken file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)
    return path
