"""Metric scale for ``--align``: a fixed factor, or the median ratio to sparse depth (``.npy`` or a
16-bit PNG holding depth * 256, the KITTI convention)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kbr.predict.inputs import InputError
from kbr.predict.writers import DEPTH_PNG_SCALE


@dataclass(frozen=True)
class AlignSpec:
    """``--align``: a fixed scale, one sparse-depth file, or a folder of per-image files."""

    scale: float | None = None
    file: Path | None = None
    folder: Path | None = None


def parse_align(text: str) -> AlignSpec:
    try:
        s = float(text)
    except ValueError:
        p = Path(text)
        if p.is_dir():
            return AlignSpec(folder=p)
        if p.is_file():
            if p.suffix.lower() not in (".npy", ".png"):
                raise ValueError(f"--align file '{p}': expected sparse depth as .npy or 16-bit .png") from None
            return AlignSpec(file=p)
        raise ValueError(f"--align '{text}': neither a positive number nor an existing .npy/.png file "
                         "or folder of sparse depth") from None
    if not math.isfinite(s) or s <= 0:
        raise ValueError(f"--align {text}: a scale must be a positive number")
    return AlignSpec(scale=s)


def read_sparse_depth(path: Path, png_scale: float = DEPTH_PNG_SCALE) -> np.ndarray:
    """(H, W) float depth, 0 / non-finite = no measurement: ``.npy`` as is, PNG divided by png_scale."""
    if path.suffix.lower() == ".npy":
        try:
            d = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise InputError(f"unreadable sparse depth '{path}' ({e})") from None
    else:
        import cv2

        d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise InputError(f"unreadable sparse depth '{path}'")
        if d.dtype != np.uint16 or d.ndim != 2:
            raise InputError(f"sparse depth '{path}' is {d.dtype} with shape {d.shape}: expected a 16-bit "
                             f"single-channel PNG holding depth * {png_scale:g}")
        d = d.astype(np.float64) / png_scale
    d = np.squeeze(np.asarray(d, dtype=np.float64))
    if d.ndim != 2:
        raise InputError(f"sparse depth '{path}' has shape {d.shape}: expected (H, W)")
    return d


def sparse_depth_for(spec: AlignSpec, name: str, png_scale: float = DEPTH_PNG_SCALE) -> np.ndarray:
    """The sparse depth of output ``name`` (``<folder>/<name>.npy`` or ``.png``)."""
    if spec.file is not None:
        return read_sparse_depth(spec.file, png_scale)
    for ext in (".npy", ".png"):
        p = spec.folder / f"{name}{ext}"
        if p.is_file():
            return read_sparse_depth(p, png_scale)
    raise InputError(f"no sparse depth for '{name}' in '{spec.folder}' (looked for {name}.npy and {name}.png)")


def median_scale(depth: np.ndarray, sparse: np.ndarray, name: str = "") -> float:
    """median(sparse) / median(prediction) over pixels with a finite, positive measurement."""
    if sparse.shape != depth.shape:
        raise InputError(f"sparse depth for '{name}' is {sparse.shape[1]}x{sparse.shape[0]} but the image is "
                         f"{depth.shape[1]}x{depth.shape[0]}")
    valid = np.isfinite(sparse) & (sparse > 0)
    if not valid.any():
        raise InputError(f"sparse depth for '{name}' has no valid (finite, > 0) pixels")
    return float(np.median(sparse[valid]) / np.median(depth[valid]))
