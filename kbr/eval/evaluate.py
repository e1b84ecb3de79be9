"""Per-image evaluation: upsample, convert, mask, align, clip, compute; dataset mean.

Every function that depends on the evaluation protocol takes ``protocol`` ("official" by
default, the published numbers; see kbr.eval.protocol for the list of differences).
"""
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
from kbr.eval.align import apply_alignment, fit_alignment, to_inv, working_dtype
from kbr.eval.edges import ibims_metrics
from kbr.eval.metrics import benchmark_metrics, eigen_metrics
from kbr.eval.pointcloud import pointcloud_metrics
from kbr.eval.protocol import check_protocol, is_official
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


def crop_mask(shape: tuple[int, int], crop: str | None, protocol: str = "official") -> np.ndarray | None:
    """The evaluation crop a dataset config names (``garg`` for KITTI Eigen, ``nyud`` for NYU-D).

    ``garg``: the Garg/Eigen crop (fractions of the image size); ``nyud``: the NYU-D border crop,
    rows 45:471 and columns 41:601 of the 480x640 images.
    Behaviour ``eval_crop``: the official evaluator swaps them (its Eigen-crop flag applies the NYU-D
    rows/columns, its NYU-D flag the Garg fractions), and its NYU-D config sets the NYU-D flag, so
    its NYU-D numbers use the Garg fractions. ``official`` reproduces the swap, ``corrected`` applies
    each crop to its own dataset.
    """
    if crop is None:
        return None
    if crop not in ("garg", "nyud"):
        raise ValueError(f"unknown evaluation crop '{crop}' (expected 'garg', 'nyud' or null)")
    applied = {"garg": "nyud", "nyud": "garg"}[crop] if is_official(protocol) else crop
    h, w = shape
    m = np.zeros(shape, bool)
    if applied == "garg":
        r0, r1, c0, c1 = np.array([0.40810811 * h, 0.99189189 * h, 0.03594771 * w, 0.96405229 * w]).astype(int)
        m[r0:r1, c0:c1] = True
    else:
        if tuple(shape) != (480, 640):
            raise ValueError(f"the NYU-D border crop is defined on 480x640 maps, got {tuple(shape)}"
                             + (f" (protocol=official applies it for crop '{crop}')" if crop != applied else ""))
        m[45:471, 41:601] = True
    return m


def upsample_disparity(disp: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear (OpenCV) resize of a float32 disparity to the ground-truth size, as the official code."""
    disp = np.asarray(disp, np.float32)
    if disp.shape == tuple(shape):
        return disp
    return cv2.resize(disp, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


def evaluate_image(pred_disp: np.ndarray, gt_depth: np.ndarray, align: str | float = "lsqr",
                   min_depth: float = 1e-3, max_depth: float = 100.0,
                   metrics: Iterable[str] = ("eigen", "benchmark"), K: np.ndarray | None = None,
                   crop: str | None = None, edge: np.ndarray | None = None,
                   protocol: str = "official") -> dict[str, float] | None:
    """Metrics of one scaleless disparity against ground-truth depth (0 = invalid).

    Upsample the disparity bilinearly to the ground-truth size, convert to depth, mask by
    min < gt < max and pred > 0 (and the crop), align on the valid pixels, clip to [min, max],
    compute. Groups are merged in the listed order (a later group's key wins). With ``ibims``
    among the metrics, every group is computed a second time on the ground-truth edge pixels only
    (alignment included), with the edge metrics, under ``<key>-Edges``.
    Returns None when the image has no valid pixel (the dataset mean skips it).
    """
    check_protocol(protocol)
    if not np.isfinite(pred_disp).all():
        raise ValueError("prediction contains NaN or inf values")
    metrics = list(metrics)
    unknown = [m for m in metrics if m not in ALL_GROUPS]
    if unknown:
        raise KeyError(f"unknown metric group(s) {unknown} (available: {ALL_GROUPS})")
    dtype = working_dtype(protocol)
    pred = to_inv(upsample_disparity(pred_disp, gt_depth.shape).astype(dtype))
    gt = np.asarray(gt_depth).astype(dtype)
    with np.errstate(invalid="ignore"):        # NaN ground truth (kept by protocol=official) is invalid
        valid = (gt > min_depth) & (gt < max_depth) & (pred > 0)
    cm = crop_mask(gt.shape, crop, protocol)
    if cm is not None:
        valid &= cm
    out = _masked_metrics(pred, gt, valid, align, min_depth, max_depth, [m for m in metrics if m != "ibims"],
                          K, valid, protocol)
    if out is None:
        return None
    if "ibims" in metrics:
        if edge is None:
            raise ValueError("the ibims metrics need the ground-truth depth edges ('edge' in the targets)")
        if edge.shape != gt.shape:
            raise ValueError(f"edge map {edge.shape} and depth {gt.shape} differ in size")
        edges = valid & edge.astype(bool)
        on_edges = _masked_metrics(pred, gt, edges, align, min_depth, max_depth, metrics, K, valid, protocol)
        if on_edges is not None:
            out.update({f"{k}-Edges": v for k, v in on_edges.items()})
    return out


def _masked_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, align, min_depth: float, max_depth: float,
                    metrics: list[str], K, valid: np.ndarray, protocol: str) -> dict[str, float] | None:
    """Align on ``mask`` and compute ``metrics`` there; ``valid`` is the image's valid mask (ibims)."""
    if not mask.any():
        return None
    p, g = pred[mask], gt[mask]
    scale, shift = fit_alignment(p, g, align, protocol)
    p = apply_alignment(p, scale, shift, align, min_depth, max_depth)
    out = {"Scale": scale, "Shift": shift}
    full = None
    for m in metrics:
        if m in ("pointcloud", "ibims") and full is None:
            # The whole aligned map (clipped everywhere): the point clouds use its masked pixels,
            # the edge metrics all of it.
            full = apply_alignment(pred, scale, shift, align, min_depth, max_depth)
        if m == "pointcloud":
            out.update(pointcloud_metrics(full, gt, K, mask))
        elif m == "ibims":
            out.update(ibims_metrics(full, gt, mask, valid, protocol))
        else:
            out.update(METRIC_GROUPS[m](p, g))
    return out


def mean_metrics(per_image: list[dict[str, float] | None], protocol: str = "official") -> dict[str, float]:
    """Mean of each key over the images that have it (edge keys can be absent on an image with
    no valid edge pixel), in the published key order.

    Behaviour ``mean_keys``: the official evaluator averages the keys of the first image only (an
    edge key missing there is dropped for the whole dataset); ``corrected`` every key any image has.
    """
    valid = [m for m in per_image if m is not None]
    if not valid:
        raise ValueError("no image had a valid ground-truth pixel: nothing to average")
    if is_official(protocol):
        seen = dict.fromkeys(valid[0])
    else:
        seen = {}
        for m in valid:
            seen.update(dict.fromkeys(m))
    keys = [k for k in KEY_ORDER if k in seen] + [k for k in seen if k not in KEY_ORDER]
    return {k: float(np.mean([m[k] for m in valid if k in m])) for k in keys}


def network_input_shape(h: int, w: int, n_pixels: int) -> tuple[int, int]:
    """Keep the aspect ratio, about ``n_pixels`` pixels, sides multiples of 32."""
    r = w / h
    return round_to_multiple((n_pixels / r) ** 0.5), round_to_multiple((n_pixels * r) ** 0.5)


def network_input(image: np.ndarray, n_pixels: int) -> torch.Tensor:
    """An RGB uint8 image (h, w, 3) as a network input (3, H, W) in [0, 1] at ``network_input_shape``."""
    x, _, _ = resize_image(image, network_input_shape(*image.shape[:2], n_pixels))
    # PIL hands back a read-only array: torch warns on those, so copy only then.
    return torch.from_numpy(np.require(x, requirements=("C", "W"))).permute(2, 0, 1).float().div(255)


@torch.no_grad()
def predict_disparity(depth_net: torch.nn.Module, image: np.ndarray, n_pixels: int,
                      device: torch.device | str = "cpu") -> np.ndarray:
    """Scaleless disparity (h, w) for an RGB uint8 image at a network size with about n_pixels: the
    sigmoid output scaled to [1/100, 1/0.1] as in the stored predictions (median alignment
    depends on it)."""
    from kbr.geometry import sigmoid_to_disp

    x = network_input(image, n_pixels)[None].to(device)
    return sigmoid_to_disp(depth_net(x)[0][0, 0].float()).cpu().numpy()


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
