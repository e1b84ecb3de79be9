"""How much the embedded dataset's camera moves the image, from the renderer's own truth.

The flow of a target pixel into a support splits into the part that the rotation makes (the same
at every depth) and the part that the translation makes (parallax: zero at infinity, the part that
carries depth and the direction of travel). ``flow_split`` computes both from the true depth, K and
target->support pose; ``sequence_motion`` renders one sequence's frames and reports the medians per
support offset, the numbers that say whether a pose network has motion to see.
"""
from __future__ import annotations

import numpy as np


def flow_split(depth: np.ndarray, K: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel magnitudes (px) of the rotation's and the translation's flow (h, w) for z-depth
    ``depth`` (0 = sky at infinity: no translation flow), pixel centres at integer coordinates.
    ``T`` maps target camera coordinates to the support's."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    Ki = np.linalg.inv(K[:3, :3])
    rays = np.einsum("ij,jhw->ihw", Ki, np.stack([u, v, np.ones_like(u)]))   # z = 1
    R, t = T[:3, :3], T[:3, 3]

    def project(p):
        q = np.einsum("ij,jhw->ihw", K[:3, :3], p)
        return q[:2] / np.where(np.abs(q[2:]) > 1e-9, q[2:], 1e-9)

    rotated = np.einsum("ij,jhw->ihw", R, rays)
    base = np.stack([u, v])
    rot = project(rotated) - base
    finite = depth > 0
    full = project(rotated * np.where(finite, depth, 1.0) + t[:, None, None]) - base
    trans = np.where(finite, full - rot, 0.0)
    return np.linalg.norm(rot, axis=0), np.linalg.norm(trans, axis=0)


def sequence_motion(seed: int, index: int, kind: str, offsets=(1, 3, 5), shape: tuple[int, int] | None = None,
                    n_targets: int = 3, n_frames: int = 64, keep: int = 32, every: int = 40, version: int = 7) -> dict:
    """Median rotation and translation flow (px) over ``n_targets`` frames of the embedded dataset's
    sequence ``index`` (rendered as ``kbr.data.synthetic.generate`` renders it, at ``shape`` or the
    stored size), per offset k (support t + k), and the share of pixels whose translation flow
    exceeds 1 px. ``n_frames``, ``keep``, ``every``: the sequence's (``SyntheticConfig``), which fix the
    length of its path and so its world."""
    from kbr.data.synthetic.generate import sequence_camera_path_scene

    sway = np.random.default_rng([seed, index, 7]) if version >= 7 else None
    (h, w), K, _, poses, scene = sequence_camera_path_scene(np.random.default_rng([seed, index]), kind, n_frames,
                                                            keep, every, sway)
    n = len(poses)
    if shape is not None:
        sy, sx = shape[0] / h, shape[1] / w
        K = K.copy()
        K[0, 0], K[0, 2] = K[0, 0] * sx, (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1], K[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
        h, w = shape
    out = {"shape": (int(h), int(w)), "fx_over_w": float(K[0, 0] / w), "offsets": {}}
    targets = range(max(offsets), max(offsets) + n_targets)
    if targets[-1] + max(offsets) >= n:
        raise ValueError(f"sequence {index}: {n} frames on its path, too few for {n_targets} targets with supports "
                         f"{max(offsets)} frames on either side")
    depths = {t: scene.render(K, poses[t], h, w)[1] for t in targets}
    for k in offsets:
        rot, trans = [], []
        for t in targets:
            T = np.linalg.inv(poses[t + k]) @ poses[t]
            r, tr = flow_split(depths[t], K, T)
            rot.append(r.ravel())
            trans.append(tr[depths[t] > 0])
        rot, trans = np.concatenate(rot), np.concatenate(trans)
        out["offsets"][k] = {"rotation_px": float(np.median(rot)), "translation_px": float(np.median(trans)),
                             "translation_over_1px": float((trans > 1).mean())}
    return out
