"""Aligning scaleless predictions to ground truth: least-squares in disparity space, median, fixed."""
from __future__ import annotations

import numpy as np


def lsqr_scale_shift(pred_disp: np.ndarray, gt_disp: np.ndarray) -> tuple[float, float]:
    """argmin_{s,t} sum (s * pred + t - gt)^2 via the 2x2 normal equations; (0, 0) if singular."""
    p = pred_disp.astype(np.float64).ravel()
    g = gt_disp.astype(np.float64).ravel()
    a00, a01, a11 = (p * p).sum(), p.sum(), float(p.size)
    b0, b1 = (p * g).sum(), g.sum()
    det = a00 * a11 - a01 * a01
    if not np.isfinite(det) or abs(det) <= 1e-12 * max(1.0, abs(a00 * a11)):
        return 0.0, 0.0
    return float((a11 * b0 - a01 * b1) / det), float((-a01 * b0 + a00 * b1) / det)


def alignment(pred_depth: np.ndarray, gt_depth: np.ndarray, mode: str | float) -> tuple[float, float]:
    """(scale, shift) fitted on the valid pixels (1-D arrays).

    ``lsqr``: scale and shift of the disparities (least squares); ``median``: median(gt) /
    median(pred) in depth; a float is a fixed metric scale.
    """
    if isinstance(mode, str) and mode == "lsqr":
        return lsqr_scale_shift(1 / pred_depth, 1 / gt_depth)
    if isinstance(mode, str) and mode == "median":
        return float(np.median(gt_depth) / np.median(pred_depth)), 0.0
    try:
        return float(mode), 0.0
    except (TypeError, ValueError):
        raise ValueError(f"unknown alignment '{mode}': expected 'lsqr', 'median' or a float scale") from None


def apply_alignment(pred_depth: np.ndarray, scale: float, shift: float, mode: str | float) -> np.ndarray:
    """Aligned depth of any array of predicted depths (> 0); 0 where an lsqr disparity is <= 0."""
    if isinstance(mode, str) and mode == "lsqr":
        disp = scale / pred_depth + shift
        return np.where(disp > 0, 1 / np.maximum(disp, 1e-12), 0.0)
    return pred_depth * scale


def align_depth(pred_depth: np.ndarray, gt_depth: np.ndarray, mode: str | float) -> tuple[np.ndarray, float, float]:
    """Aligned prediction over the valid pixels (1-D arrays in, same out) with (scale, shift)."""
    s, t = alignment(pred_depth, gt_depth, mode)
    return apply_alignment(pred_depth, s, t, mode), s, t
