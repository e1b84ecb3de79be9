"""A video file of the procedural scenes with a known camera: a stand-in for a phone video whose
intrinsics the tests and ``benchmarks/own_video_K.py`` know (what training with learned K must find)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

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
