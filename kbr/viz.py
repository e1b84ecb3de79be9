"""Depth maps people can look at: coloured disparity panels saved as PNG."""
from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor


def colourise_disparity(disp: np.ndarray) -> np.ndarray:
    """(H, W) disparity -> (H, W, 3) uint8 RGB, normalised to its 95th percentile (Monodepth2 habit)."""
    d = disp / max(float(np.percentile(disp, 95)), 1e-8)
    d = (np.clip(d, 0, 1) * 255).astype(np.uint8)
    return cv2.applyColorMap(d, cv2.COLORMAP_MAGMA)[..., ::-1]


@functools.lru_cache(maxsize=1)
def turbo_lut() -> np.ndarray:
    """The 256-entry turbo colour map as (256, 3) uint8 RGB.

    matplotlib's table truncated to uint8 when matplotlib is installed (exactly the official
    quickstart's colours), else OpenCV's copy of the same table (rounded: within 1 of it).
    """
    try:
        from matplotlib import colormaps
    except ImportError:
        ramp = np.arange(256, dtype=np.uint8)[:, None]
        return cv2.applyColorMap(ramp, cv2.COLORMAP_TURBO)[:, 0, ::-1].copy()
    return (colormaps["turbo"](np.arange(256))[:, :3] * 255).astype(np.uint8)


def colourise_disparity_turbo(disp: np.ndarray) -> np.ndarray:
    """(H, W) disparity -> (H, W, 3) uint8 RGB the way the official KBR quickstart draws it: values
    clipped to [0, 95th percentile], divided by (p95 + 1e-5), turbo colour of bin floor(256 x)."""
    disp = np.asarray(disp)
    if not np.issubdtype(disp.dtype, np.floating):
        disp = disp.astype(np.float32)
    # Kept in the array's own precision (float32 for predictions), as the quickstart computes it,
    # so that values on a bin edge fall into the same bin.
    vmax = np.percentile(disp, 95)
    x = (disp.clip(0, vmax) - 0) / (vmax - 0 + 1e-5)
    idx = np.clip((x * 256).astype(np.int64), 0, 255)   # matplotlib's lookup of a 256-colour map
    return turbo_lut()[idx]


def make_panel(image: Tensor, disp: Tensor, mask: Tensor | None = None) -> np.ndarray:
    """Rows of [image | coloured disparity | automask] for each batch item, RGB uint8."""
    rows = []
    for i in range(image.shape[0]):
        img = (image[i].detach().float().permute(1, 2, 0).cpu().numpy().clip(0, 1) * 255).astype(np.uint8)
        h, w = img.shape[:2]
        d = torch.nn.functional.interpolate(disp[i:i + 1].float(), size=(h, w), mode="bilinear")[0, 0]
        cols = [img, colourise_disparity(d.cpu().numpy())]
        if mask is not None:
            m = (mask[i, 0].float().cpu().numpy() * 255).astype(np.uint8)
            cols.append(np.repeat(m[..., None], 3, axis=2))
        rows.append(np.concatenate(cols, axis=1))
    return np.concatenate(rows, axis=0)


def save_png(rgb: np.ndarray, path: str | Path) -> None:
    from kbr.io import atomic_output

    with atomic_output(path, keep_suffix=True) as tmp:
        if not cv2.imwrite(str(tmp), rgb[..., ::-1]):
            raise OSError(f"could not write '{path}'")


def prediction_panel(items: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]) -> np.ndarray:
    """Rows of [image | predicted disparity | ground-truth disparity] for (RGB uint8 image, predicted
    disparity, ground-truth depth or None) triples at the image's size; the ground truth's invalid
    pixels (depth <= 0) are black. Each disparity is normalised on its own, as the training panels."""
    rows = []
    for image, disp, depth in items:
        h, w = image.shape[:2]
        d = cv2.resize(np.asarray(disp, np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
        cols = [np.ascontiguousarray(image[..., :3]), colourise_disparity(d)]
        if depth is not None:
            z = cv2.resize(np.asarray(depth, np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
            inv = np.where(z > 0, 1.0 / np.maximum(z, 1e-6), 0.0)
            gt = colourise_disparity(inv)
            gt[z <= 0] = 0
            cols.append(gt)
        row = np.concatenate(cols, axis=1)
        if rows and row.shape[1] != rows[0].shape[1]:   # frames of other sizes: scaled to the first one's width
            W = rows[0].shape[1]
            row = cv2.resize(row, (W, max(1, round(row.shape[0] * W / row.shape[1]))), interpolation=cv2.INTER_AREA)
        rows.append(row)
    return np.concatenate(rows, axis=0)
