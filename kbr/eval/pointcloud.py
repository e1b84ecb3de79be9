"""Point-cloud reconstruction metrics: Chamfer distance, F-Score and IoU at 5/10/20 cm."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

THRESHOLDS_CM = (5, 10, 20)


def backproject_valid(depth: np.ndarray, K: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N, 3) camera points of the masked pixels on the integer pixel grid (u = column, v = row)."""
    v, u = np.nonzero(mask)
    z = depth[v, u].astype(np.float64)
    K = np.asarray(K, dtype=np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], 1)


def nn_distances(query: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Exact nearest-neighbour distance from each query point to the reference cloud."""
    tree = cKDTree(ref, balanced_tree=False, compact_nodes=False)
    d, _ = tree.query(query, k=1, workers=1)
    return d


def pointcloud_metrics(pred: np.ndarray, gt: np.ndarray, K: np.ndarray, mask: np.ndarray,
                       thresholds_cm=THRESHOLDS_CM, subsample: int = 2) -> dict[str, float]:
    """Full-image depth maps (H, W), ground-truth K and the valid mask -> metrics.

    Distances are computed from every ``subsample``-th point of the querying cloud to the whole
    other cloud. Chamfer = mean(pred->gt) + mean(gt->pred); precision (recall) is the fraction of
    pred->gt (gt->pred) distances under the threshold.
    """
    if K is None or np.shape(K)[-2:] not in ((3, 3), (4, 4)):
        raise ValueError(f"point-cloud metrics need the ground-truth K (3x3 or 4x4), got {None if K is None else np.shape(K)}")
    p = backproject_valid(pred, K, mask)
    g = backproject_valid(gt, K, mask)
    d_pg = nn_distances(p[::subsample], g)
    d_gp = nn_distances(g[::subsample], p)
    out = {"Chamfer": float(d_pg.mean() + d_gp.mean())}
    for t in thresholds_cm:
        P = float((d_pg < t / 100).mean())
        R = float((d_gp < t / 100).mean())
        if P < 1e-3 and R < 1e-3:
            f = iou = 0.0
        else:
            f = 100 * 2 * P * R / (P + R + 1e-5)
            iou = 100 * P * R / (P + R - P * R + 1e-5)
        out[f"F-Score ({t})"] = f
        out[f"IoU ({t})"] = iou
    return out
