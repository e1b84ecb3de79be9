"""Files ``kbr-predict`` writes, each atomically (a uniquely named temporary file renamed into place)."""
from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from kbr.geometry import backproject, make_intrinsics
from kbr.io import atomic_output

DEPTH_PNG_SCALE = 256.0   # 16-bit depth PNGs hold depth * 256 (the KITTI convention), 0 = invalid


def save_npy(path: Path, arr: np.ndarray) -> None:
    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        np.save(f, arr)


def write_text(path: Path, text: str) -> None:
    with atomic_output(path) as tmp:
        tmp.write_text(text)


def save_image(path: Path, img: np.ndarray) -> None:
    """RGB uint8 (H, W, 3) or uint16 (H, W) as PNG."""
    import cv2

    with atomic_output(path, keep_suffix=True) as tmp:
        if not cv2.imwrite(str(tmp), img[..., ::-1] if img.ndim == 3 else img):
            raise OSError(f"could not write '{path}'")


def depth_png16(depth: np.ndarray, scale: float = DEPTH_PNG_SCALE) -> np.ndarray:
    """Depth -> uint16 ``round(depth * scale)``, clipped to [1, 65535] (0 is kept for invalid)."""
    return np.clip(np.rint(depth * scale), 1, 65535).astype(np.uint16)


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray, binary: bool = True,
              comments: Iterable[str] = ()) -> None:
    """A coloured point cloud: float32 x, y, z and uchar red, green, blue per vertex."""
    xyz = np.asarray(xyz, dtype="<f4").reshape(-1, 3)
    rgb = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
    if len(xyz) != len(rgb):
        raise ValueError(f"{len(xyz)} points but {len(rgb)} colours")
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
              *(f"comment {c}" for c in comments), f"element vertex {len(xyz)}",
              "property float x", "property float y", "property float z",
              "property uchar red", "property uchar green", "property uchar blue", "end_header"]

    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            rec = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                            ("r", "u1"), ("g", "u1"), ("b", "u1")])
            rec["x"], rec["y"], rec["z"] = xyz.T
            rec["r"], rec["g"], rec["b"] = rgb.T
            f.write(rec.tobytes())
        else:
            for (x, y, z), (r, g, b) in zip(xyz.tolist(), rgb.tolist()):
                f.write(f"{x:.6g} {y:.6g} {z:.6g} {r} {g} {b}\n".encode("ascii"))


def backproject_image(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) depth and fx, fy, cx, cy -> (H*W, 3) camera points, row-major (``kbr.geometry``)."""
    K4 = make_intrinsics(*[float(v) for v in K]).double()
    pts = backproject(torch.from_numpy(np.asarray(depth, np.float64))[None, None], torch.linalg.inv(K4))
    return pts[0, :3].T.numpy()
