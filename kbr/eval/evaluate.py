"""Per-image evaluation: upsample, convert, mask, align, clip, compute; dataset mean."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable, Iterable

import cv2
import numpy as np
import torch
import yaml

from kbr.augment import round_to_multiple
from kbr.data.base import resize_image
from kbr.eval.align import alignment, apply_alignment
from kbr.eval.edges import ibims_metrics
from kbr.eval.metrics import benchmark_metrics, eigen_metrics
from kbr.eval.pointcloud import pointcloud_metrics
from kbr.io import atomic_write_text

log = logging.getLogger(__name__)

METRIC_GROUPS: dict[str, Callable] = {"eigen": eigen_metrics, "benchmark": benchmark_metrics}
DENSE_GROUPS = {"pointcloud"}   # need the full-image maps and K, not only the valid pixels
ALL_GROUPS = sorted(METRIC_GROUPS) + sorted(DENSE_GROUPS) + ["ibims"]   # ibims: edge pass, needs GT edges
# Keys in the order of the published results files.
_BASE_KEYS = ["Scale", "Shift", "AbsRel", "SqRel", "RMSE", "LogRMSE", r"$\delta_{.05}$", r"$\delta_{.1}$",
             r"$\delta_{.25}$", r"$\delta_{.25^2}$", r"$\delta_{.25^3}$", "MAE", "InvMAE", "InvRMSE", "LogMAE",
             "LogSI", "Chamfer", "F-Score (5)", "IoU (5)", "F-Score (10)", "IoU (10)", "F-Score (20)", "IoU (20)"]
KEY_ORDER = _BASE_KEYS + [f"{k}-Edges" for k in _BASE_KEYS] + [
    f"{k}-Edges" for k in ("DirAcc", "Dir (-)", "Dir (+)", "EdgeAcc", "EdgeComp")]


def crop_mask(shape: tuple[int, int], crop: str | None) -> np.ndarray | None:
    """Evaluation crops, each applied to its own dataset.

    ``garg``: the Garg/Eigen crop of KITTI Eigen (fractions of the image size).
    ``nyud``: the NYU-D border crop rows 45:471, columns 41:601 (of the 480x640 images).
    Note: the official KBR/monodepth-benchmark code applies these the other way round (the NYU-D
    crop to KITTI and vice versa); we apply each to its own dataset, as the crops were defined.
    """
    if crop is None:
        return None
    h, w = shape
    m = np.zeros(shape, bool)
    if crop == "garg":
        m[int(0.40810811 * h):int(0.99189189 * h), int(0.03594771 * w):int(0.96405229 * w)] = True
    elif crop == "nyud":
        m[45:471, 41:601] = True
    else:
        raise ValueError(f"unknown evaluation crop '{crop}' (expected 'garg', 'nyud' or null)")
    return m


def upsample_disparity(disp: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    if disp.shape == tuple(shape):
        return disp.astype(np.float32)
    return cv2.resize(disp.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


def evaluate_image(pred_disp: np.ndarray, gt_depth: np.ndarray, align: str | float = "lsqr",
                   min_depth: float = 1e-3, max_depth: float = 100.0,
                   metrics: Iterable[str] = ("eigen", "benchmark"), K: np.ndarray | None = None,
                   crop: str | None = None, edge: np.ndarray | None = None) -> dict[str, float] | None:
    """Metrics of one scaleless disparity against ground-truth depth (0 = invalid).

    Upsample the disparity bilinearly to the ground-truth size, convert to depth, mask by
    min < gt < max and pred > 0 (and the crop), align, clip to [min, max], compute.
    With ``ibims`` among the metrics, every group is computed a second time on the ground-truth
    edge pixels only (alignment included), with the edge metrics, under ``<key>-Edges``.
    Returns None when the image has no valid pixel (the dataset mean skips it).
    """
    if not np.isfinite(pred_disp).all():
        raise ValueError("prediction contains NaN or inf values")
    metrics = list(metrics)
    unknown = [m for m in metrics if m not in ALL_GROUPS]
    if unknown:
        raise KeyError(f"unknown metric group(s) {unknown} (available: {ALL_GROUPS})")
    disp = upsample_disparity(pred_disp, gt_depth.shape)
    with np.errstate(divide="ignore"):
        pred = np.where(disp > 0, 1 / np.maximum(disp, 1e-12), 0)
    valid = (gt_depth > min_depth) & (gt_depth < max_depth) & (pred > 0)
    cm = crop_mask(gt_depth.shape, crop)
    if cm is not None:
        valid &= cm
    out = _masked_metrics(pred, gt_depth, valid, align, min_depth, max_depth,
                          [m for m in metrics if m != "ibims"], K)
    if out is None:
        return None
    if "ibims" in metrics:
        if edge is None:
            raise ValueError("the ibims metrics need the ground-truth depth edges ('edge' in the targets)")
        if edge.shape != gt_depth.shape:
            raise ValueError(f"edge map {edge.shape} and depth {gt_depth.shape} differ in size")
        edges = valid & edge.astype(bool)
        on_edges = _masked_metrics(pred, gt_depth, edges, align, min_depth, max_depth, metrics, K, valid)
        if on_edges is not None:
            out.update({f"{k}-Edges": v for k, v in on_edges.items()})
    return out


def _masked_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, align, min_depth: float, max_depth: float,
                    metrics: list[str], K, valid: np.ndarray | None = None) -> dict[str, float] | None:
    if not mask.any():
        return None
    p, g = pred[mask].astype(np.float64), gt[mask].astype(np.float64)
    scale, shift = alignment(p, g, align)
    p = np.clip(apply_alignment(p, scale, shift, align), min_depth, max_depth)
    out = {"Scale": scale, "Shift": shift}
    for m in metrics:
        if m == "pointcloud":
            full = np.zeros(gt.shape, np.float64)
            full[mask] = p
            out.update(pointcloud_metrics(full, gt, K, mask))
        elif m == "ibims":
            full = np.zeros(gt.shape, np.float64)
            full[pred > 0] = apply_alignment(pred[pred > 0], scale, shift, align)
            full[full > 0] = np.clip(full[full > 0], min_depth, max_depth)
            out.update(ibims_metrics(full, gt, mask, valid if valid is not None else mask))
        else:
            out.update(METRIC_GROUPS[m](p, g))
    return out


def mean_metrics(per_image: list[dict[str, float] | None]) -> dict[str, float]:
    """Mean of each key over the images that have it (edge keys can be absent on an image with
    no valid edge pixel), in the published key order."""
    valid = [m for m in per_image if m is not None]
    if not valid:
        raise ValueError("no image had a valid ground-truth pixel: nothing to average")
    seen: dict[str, None] = {}
    for m in valid:
        seen.update(dict.fromkeys(m))
    keys = [k for k in KEY_ORDER if k in seen] + [k for k in seen if k not in KEY_ORDER]
    return {k: float(np.mean([m[k] for m in valid if k in m])) for k in keys}


def network_input_shape(h: int, w: int, n_pixels: int) -> tuple[int, int]:
    """Keep the aspect ratio, about ``n_pixels`` pixels, sides multiples of 32."""
    r = w / h
    return round_to_multiple((n_pixels / r) ** 0.5), round_to_multiple((n_pixels * r) ** 0.5)


@torch.no_grad()
def predict_disparity(depth_net: torch.nn.Module, image: np.ndarray, n_pixels: int,
                      device: torch.device | str = "cpu") -> np.ndarray:
    """Scaleless disparity (h, w) for an RGB uint8 image at a network size with about n_pixels."""
    x, _, _ = resize_image(image, network_input_shape(*image.shape[:2], n_pixels))
    x = torch.from_numpy(x).permute(2, 0, 1)[None].float().div(255).to(device)
    return depth_net(x)[0][0, 0].float().cpu().numpy()


def evaluate_network(depth_net: torch.nn.Module, items: Iterable[dict], n_pixels: int, aligns=("lsqr", "median"),
                     min_depth: float = 1e-3, max_depth: float = 100.0, device="cpu",
                     metrics=("eigen", "benchmark"), progress: bool = True) -> dict[str, dict[str, float]]:
    """Mean metrics per alignment mode over ``items`` (dicts with image and depth)."""
    was_training = depth_net.training
    depth_net.eval()
    per = {a: [] for a in aligns}
    items = list(items)
    it = items
    if progress:
        from tqdm import tqdm
        it = tqdm(items, desc="evaluating", leave=False)
    for item in it:
        disp = predict_disparity(depth_net, item["image"], n_pixels, device)
        for a in aligns:
            per[a].append(evaluate_image(disp, item["depth"], a, min_depth, max_depth, metrics, K=item.get("K")))
    depth_net.train(was_training)
    return {str(a): mean_metrics(v) for a, v in per.items()}


def write_results(metrics: dict[str, float], path: str | Path) -> Path:
    """Flat YAML with the official key names, written atomically."""
    return atomic_write_text(path, yaml.safe_dump({k: float(v) for k, v in metrics.items()}, sort_keys=False,
                                                  allow_unicode=True))
