"""The model behind ``kbr-predict``: a checkpoint's networks as a plain ``nn.Module``, and the official
quickstart's preprocessing (the float image in [0, 1] resized with ``F.interpolate(bilinear,
align_corners=False)``, no antialiasing, to :func:`network_shape`)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from kbr.checkpoints import load_checkpoint
from kbr.geometry import scale_intrinsics, sigmoid_to_depth


class KBRModel(nn.Module):
    """Depth (and optionally pose) network of a checkpoint, with the depth range it was trained for.

    ``model(images)`` maps (B, 3, h, w) images in [0, 1] (sides multiples of 32) to the finest
    sigmoid disparity (B, 1, h, w); :meth:`predict` also resizes it, :meth:`to_depth` maps it to
    depth in the network's units and :meth:`intrinsics` predicts K with the pose network's
    learned-intrinsics heads.
    """

    def __init__(self, depth: nn.Module, pose: nn.Module | None = None, min_depth: float = 0.1,
                 max_depth: float = 100.0, format: str = "kbr", path: str | Path | None = None,
                 config: dict | None = None):
        super().__init__()
        self.depth, self.pose = depth, pose
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.format, self.path, self.config = format, Path(path) if path else None, config or {}

    @property
    def learn_K(self) -> bool:
        return self.pose is not None and bool(getattr(self.pose, "learn_K", False))

    def forward(self, images: Tensor) -> Tensor:
        return self.depth(images)[0]

    @torch.no_grad()
    def predict(self, images: Tensor, size: tuple[int, int] | None = None) -> Tensor:
        """Finest sigmoid disparity, bilinearly resized (align_corners=False) to ``size`` if given."""
        disp = self(images).float()
        if size is not None and tuple(disp.shape[-2:]) != tuple(size):
            disp = F.interpolate(disp, size=tuple(size), mode="bilinear", align_corners=False)
        return disp

    def to_depth(self, sigmoid: Tensor | np.ndarray):
        """Sigmoid disparity -> depth in [min_depth, max_depth] (tensor or array)."""
        if isinstance(sigmoid, np.ndarray):
            return sigmoid_to_depth(torch.from_numpy(sigmoid), self.min_depth, self.max_depth).numpy()
        return sigmoid_to_depth(sigmoid, self.min_depth, self.max_depth)

    @torch.no_grad()
    def intrinsics(self, target: Tensor, support: Tensor, size: tuple[int, int] | None = None) -> Tensor:
        """K (B, 4, 4) predicted from consecutive frames (B, 3, h, w); for the input's pixel grid,
        or rescaled to an image of ``size`` (H, W) whose resized copies the inputs are."""
        if not self.learn_K:
            raise ValueError("this checkpoint's pose network does not predict intrinsics (learn_K=false)")
        _, K = self.pose(target, support)
        if size is not None:
            h, w = target.shape[-2:]
            K = scale_intrinsics(K, size[1] / w, size[0] / h, getattr(self.pose, "convention", "official"))
        return K


def load_model(path: str | Path, device: str | torch.device = "cpu", pose: bool = True) -> KBRModel:
    """A :class:`KBRModel` (eval mode, on ``device``) from a kbr or official KBR checkpoint.

    ``pose=False`` skips building the pose network; ``model.pose`` is None then, or when the
    checkpoint holds no pose weights.
    """
    ck = load_checkpoint(path, device, pose=pose)
    return KBRModel(ck.depth, ck.pose, ck.min_depth, ck.max_depth, ck.format, ck.path, ck.config).eval()


def network_shape(h: int, w: int, width: int = 640, height: int = 384) -> tuple[int, int]:
    """Network input (h, w) of an image: landscape (w >= h) to ``width``, portrait to ``height``,
    aspect ratio kept, each side rounded to the nearest multiple of 32 (the official quickstart's
    rule, Python's round-half-to-even included); at least 32."""
    new_h, new_w = (int(width * h / w), width) if w >= h else (height, int(height * w / h))
    return max(32, round(new_h / 32) * 32), max(32, round(new_w / 32) * 32)


def to_network_input(rgb: np.ndarray, shape: tuple[int, int]) -> Tensor:
    """RGB uint8 (H, W, 3) -> float (3, h, w) in [0, 1]: divided by 255 in float32, then bilinear
    ``F.interpolate`` with align_corners=False and no antialiasing, skipped at the same size."""
    x = torch.from_numpy(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0).permute(2, 0, 1)
    if tuple(x.shape[-2:]) != tuple(shape):
        x = F.interpolate(x[None], size=tuple(shape), mode="bilinear", align_corners=False)[0]
    return x
