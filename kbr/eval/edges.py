"""Depth-boundary metrics of iBims-1 (reported on SYNS-Patches with the ``-Edges`` suffix).

- ``DirAcc``/``Dir (-)``/``Dir (+)``: a fronto-parallel plane at 10 m splits the valid pixels into
  near and far; the share (%) on the correct side, predicted nearer than true (under-estimated) and
  predicted farther (over-estimated).
- ``EdgeAcc``: mean distance (px) from each predicted depth edge lying within 10 px of a
  ground-truth edge to the nearest ground-truth edge; ``EdgeComp``: mean distance from each
  ground-truth edge pixel to the nearest predicted edge. Both are 10 when no predicted edge is near.

Note: the official KBR code counts the directional errors over every pixel of the image, invalid
ground truth (0, i.e. "near") included, which inflates ``Dir (+)`` on sky; we count valid pixels only.
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

PLANE_M = 10.0
EDGE_RADIUS_PX = 10.0


def depth_edges(depth: np.ndarray, sigma: float = 1.0, low: float = 0.04, high: float = 0.08) -> np.ndarray:
    """Canny edges of log depth, normalised to [0, 1] over the image.

    ``low``/``high`` are hysteresis thresholds on the gradient magnitude of the smoothed normalised
    log depth, per pixel: a 2.7x depth jump in an image spanning 0.5-100 m changes it by ~0.19.
    """
    d = np.log(np.clip(depth.astype(np.float64), 1e-3, None))
    lo, hi = d.min(), d.max()
    if hi - lo < 1e-12:
        return np.zeros(depth.shape, bool)
    d = cv2.GaussianBlur((d - lo) / (hi - lo), (0, 0), sigma)
    # Sobel 3x3 / 8 is the per-pixel derivative; int16 at 1/1000 resolution for cv2.Canny.
    dx = np.round(cv2.Sobel(d, cv2.CV_64F, 1, 0, ksize=3) / 8 * 1000).astype(np.int16)
    dy = np.round(cv2.Sobel(d, cv2.CV_64F, 0, 1, ksize=3) / 8 * 1000).astype(np.int16)
    return cv2.Canny(dx, dy, low * 1000, high * 1000, L2gradient=True) > 0


def ibims_metrics(pred: np.ndarray, gt: np.ndarray, edges: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    """Full-image aligned prediction and ground truth (H, W), ground-truth edge pixels (already
    restricted to valid ones) and the valid mask."""
    p, g = pred[valid], gt[valid]
    err = (p <= PLANE_M).astype(np.int8) - (g <= PLANE_M).astype(np.int8)
    out = {"DirAcc": float((err == 0).mean() * 100), "Dir (-)": float((err == 1).mean() * 100),
           "Dir (+)": float((err == -1).mean() * 100)}
    dist_to_gt = ndimage.distance_transform_edt(~edges)
    pred_edges = depth_edges(np.where(pred > 0, pred, pred.max() if pred.max() > 0 else 1.0))
    dist_to_pred = ndimage.distance_transform_edt(~pred_edges)
    near = pred_edges & (dist_to_gt < EDGE_RADIUS_PX)
    if near.any() and edges.any():
        out["EdgeAcc"] = float(dist_to_gt[near].mean())
        out["EdgeComp"] = float(dist_to_pred[edges].mean())
    else:
        out["EdgeAcc"] = out["EdgeComp"] = EDGE_RADIUS_PX
    return out
