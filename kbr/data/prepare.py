"""One-off conversion (``kbr-prepare slowtv``) of a SlowTV root's PNG frames to JPEG.

Decoding 720p PNGs is the usual bottleneck of SS-MDE training (benchmarks/decode.py: about 56
frames/s per worker for PNG + resize against about 300 for a reduced JPEG decode). The converted
root keeps the layout (splits, categories, per-sequence intrinsics) with ``<seq>/<frame>.jpg``
frames; train on it with ``data.dataset.ext=.jpg``. Frames keep their native size by default:
training loads full-resolution frames (AR-Aug crops and resizes them in the workers). ``--shape``
resizes them once instead, with the intrinsics rescaled to match.
"""
from __future__ import annotations

import shutil
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import torch

from kbr.data.intrinsics import UNKNOWN_MARKER, has_intrinsics_state, is_unknown_K, sequence_intrinsics
from kbr.geometry import scale_intrinsics
from kbr.io import atomic_output


def convert_sequence(args) -> tuple[str, int]:
    src, dst, shape, quality = args
    dst.mkdir(parents=True, exist_ok=True)
    K = sequence_intrinsics(src)   # NaN where the sequence's K is unknown (--intrinsics learned)
    n, size = 0, None
    for f in sorted(src.glob("*.png")):
        out = dst / f"{f.stem}.jpg"
        if out.is_file():
            n += 1
            continue
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            print(f"kbr-prepare: skipping unreadable frame '{f}'", file=sys.stderr)
            continue
        size = img.shape[:2]
        small = img if shape is None or tuple(shape) == size else \
            cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
        with atomic_output(out, keep_suffix=True) as tmp:
            cv2.imwrite(str(tmp), small, [cv2.IMWRITE_JPEG_QUALITY, quality])
        n += 1
    if size is None and shape is not None:   # all converted before: the size comes from any source frame
        first = next(iter(sorted(src.glob("*.png"))), None)
        size = cv2.imread(str(first)).shape[:2] if first is not None else shape
    if is_unknown_K(K):   # unknown stays unknown: the marker travels, no intrinsics.txt is made up
        shutil.copy2(src / UNKNOWN_MARKER, dst / UNKNOWN_MARKER)
        return src.name, n
    # Native size (no --shape): the intrinsics are copied unchanged.
    Ks = K if shape is None else scale_intrinsics(torch.from_numpy(K), shape[1] / size[1], shape[0] / size[0]).numpy()
    with atomic_output(dst / "intrinsics.txt", keep_suffix=True) as tmp:
        np.savetxt(tmp, Ks, fmt="%.6f")
    return src.name, n


def prepare_slowtv(root: Path, out: Path, shape: tuple[int, int] | None = None, quality: int = 95,
                   workers: int = 1) -> dict:
    """Convert every sequence of ``root`` into ``out``; ``shape`` (h, w) resizes, None keeps the size."""
    if not (root / "splits").is_dir():
        raise FileNotFoundError(f"'{root}' is not a SlowTV root (no splits/ folder)")
    seqs = sorted(p for p in root.iterdir() if p.is_dir() and has_intrinsics_state(p))
    if not seqs:
        raise FileNotFoundError(f"no sequence folders with intrinsics.txt (or an {UNKNOWN_MARKER} marker) under '{root}'")
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(s, out / s.name, shape, quality) for s in seqs]
    with ProcessPoolExecutor(workers) as ex:
        done = dict(ex.map(convert_sequence, jobs))
    shutil.copytree(root / "splits", out / "splits", dirs_exist_ok=True)
    if (root / "categories.txt").is_file():
        shutil.copy2(root / "categories.txt", out / "categories.txt")
    return done
