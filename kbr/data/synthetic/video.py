"""A video file of the procedural scenes with a known camera: a stand-in for a phone video whose
intrinsics the tests and ``benchmarks/own_video_K.py`` know (what training with learned K must find)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from kbr.data.synthetic.scene import random_scene
from kbr.data.synthetic.trajectory import random_trajectory


def video_clip(n_frames: int, seed: int = 0, kind: str = "natural"):
    """The scene and camera-to-world poses (n_frames, 4, 4) that ``render_video`` renders for
    ``seed``: the ground truth behind a rendered video."""
    rng = np.random.default_rng(seed)
    # The camera sway (a stream of its own) rotates the view between frames: the rotation is what
    # pins the focal length (under pure translation K and depth trade off).
    poses = random_trajectory(rng, kind, n_frames, np.random.default_rng([seed, 7]))
    return random_scene(rng, kind, float(poses[-1, 2, 3]) + 2), poses


def video_intrinsics(shape: tuple[int, int], focal: float) -> np.ndarray:
    """The 4x4 K of ``render_video``'s (h, w) frames: fx = fy = ``focal`` x w, centred."""
    h, w = shape
    K = np.eye(4)
    K[0, 0] = K[1, 1] = focal * w
    K[0, 2], K[1, 2] = (w - 1) / 2, (h - 1) / 2
    return K


def clip_triplets(n_frames: int, seed: int, shape: tuple[int, int], focal: float, targets,
                  sky_depth: float = 100.0) -> dict[str, torch.Tensor]:
    """Frames ``targets`` of ``render_video``'s clip and their neighbours t - 1, t + 1, rendered at
    ``shape`` (no video coding) with the ground truth: ``target`` (B, 3, H, W), ``supports`` (2, B, 3,
    H, W), true ``depth`` (B, 1, H, W) with the sky at ``sky_depth``, ``K`` (B, 4, 4; corrected
    convention) and target->support ``T`` (2, B, 4, 4)."""
    scene, poses = video_clip(n_frames, seed)
    K = video_intrinsics(shape, focal)
    h, w = shape
    ts = [int(t) for t in targets]
    frames = {}
    for t in sorted({t + o for t in ts for o in (-1, 0, 1)}):
        rgb, depth = scene.render(K, poses[t], h, w)
        frames[t] = (torch.from_numpy(rgb).float().permute(2, 0, 1),
                     torch.from_numpy(np.where(depth > 0, depth, sky_depth)).float())
    T = np.stack([[np.linalg.inv(poses[t + o]) @ poses[t] for t in ts] for o in (-1, 1)])
    return {"target": torch.stack([frames[t][0] for t in ts]),
            "supports": torch.stack([torch.stack([frames[t + o][0] for t in ts]) for o in (-1, 1)]),
            "depth": torch.stack([frames[t][1] for t in ts])[:, None], "T": torch.from_numpy(T).float(),
            "K": torch.from_numpy(K).float().expand(len(ts), 4, 4)}


def render_video(path: str | Path, n_frames: int = 40, shape: tuple[int, int] = (96, 160), focal: float = 0.8,
                 fps: float = 10.0, seed: int = 0, kind: str = "natural") -> np.ndarray:
    """Write ``n_frames`` consecutive frames of a hand-held walk (``kind`` 'natural') or a drive as an
    mp4v ``path`` at ``fps``; returns the 4x4 K of its (h, w) = ``shape`` frames: fx = fy = ``focal``
    x w, the principal point at the image centre. The renderer's pixel centres sit at integer
    coordinates (the corrected convention: normalised cx = (cx + 0.5) / w = 0.5)."""
    path = Path(path)
    h, w = shape
    scene, poses = video_clip(n_frames, seed, kind)
    K = video_intrinsics(shape, focal)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write the mp4v video '{path}'")
    try:
        for pose in poses:
            rgb, _ = scene.render(K, pose, h, w)
            writer.write((rgb[..., ::-1] * 255 + 0.5).astype(np.uint8))
    finally:
        writer.release()
    return K
