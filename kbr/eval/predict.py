"""Predictions of a trained depth network on an evaluation dataset, and loading it from a
``kbr-train`` checkpoint (framework-free: plain torch + the saved config).

Stored predictions are *scaled* disparities, as the official predictor stores them: the sigmoid
output s mapped to ``(1/min_depth - 1/max_depth) * s + 1/max_depth`` (0.01..10 for 0.1..100 m).
lsqr alignment is unaffected by this affine map, median alignment is not.

Protocol behaviours (kbr.eval.protocol): ``input_resize`` (official: PIL's antialiased bilinear
filter, as every official evaluation loader; corrected: the training loader's resize,
``kbr.data.base.resize_image``, so the network sees test images as it saw training frames) and
``depth_range`` (official: 0.1..100 m whatever the model was trained with, as the official
predictor hard-codes; corrected: the checkpoint's ``model.min_depth``/``model.max_depth``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from kbr.data.base import resize_image
from kbr.eval.datasets.base import EvalDataset
from kbr.eval.protocol import is_official
from kbr.geometry import sigmoid_to_disp

OFFICIAL_DEPTH_RANGE = (0.1, 100.0)


def prediction_depth_range(protocol: str, train_cfg: dict | None = None) -> tuple[float, float]:
    """The (min, max) depth used to scale the stored disparities (behaviour ``depth_range``)."""
    if is_official(protocol):
        return OFFICIAL_DEPTH_RANGE
    model = (train_cfg or {}).get("model") or {}
    lo, hi = float(model.get("min_depth", 0.1)), float(model.get("max_depth", 100.0))
    if not 0 < lo < hi:
        raise ValueError(f"depth range must satisfy 0 < min_depth < max_depth, got ({lo}, {hi})")
    return lo, hi


def resize_network_input(img: np.ndarray, shape: tuple[int, int], protocol: str) -> np.ndarray:
    """RGB uint8 (H, W, 3) -> (h, w, 3) network input (behaviour ``input_resize``)."""
    h, w = shape
    if tuple(img.shape[:2]) == (h, w):
        return img
    if is_official(protocol):
        from PIL import Image

        return np.asarray(Image.fromarray(img).resize((w, h), resample=Image.Resampling.BILINEAR))
    return resize_image(img, (h, w))[0]


def load_depth_net(ckpt: str | Path, device: str | torch.device = "cpu") -> torch.nn.Module:
    """The depth network of a checkpoint (kbr or official KBR format), in eval mode (no pretrained
    download: weights come from it)."""
    return load_depth_net_and_config(ckpt, device)[0]


def load_depth_net_and_config(ckpt: str | Path, device: str | torch.device = "cpu") -> tuple[torch.nn.Module, dict]:
    """The depth network (eval mode) and the training config of a checkpoint (for an official
    checkpoint: ``{"model": {"min_depth", "max_depth"}, "official_cfg": ...}``)."""
    from kbr.checkpoints import load_checkpoint

    loaded = load_checkpoint(ckpt, device, pose=False)
    return loaded.depth, loaded.config


class _Images(Dataset):
    """Decoded network inputs, resized per the protocol."""

    def __init__(self, ds: EvalDataset, shape: tuple[int, int], protocol: str):
        self.ds, self.shape, self.protocol = ds, tuple(shape), protocol

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> torch.Tensor:
        img = resize_network_input(self.ds.load_image(i), self.shape, self.protocol)
        return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)


@torch.no_grad()
def predict_dataset(depth_net: torch.nn.Module, ds: EvalDataset, shape: tuple[int, int], device="cpu",
                    batch_size: int = 8, num_workers: int = 0, progress: bool = True, protocol: str = "official",
                    depth_range: tuple[float, float] = OFFICIAL_DEPTH_RANGE) -> np.ndarray:
    """(N, h, w) float32 scaled disparities (the finest decoder scale) at the network ``shape``."""
    from tqdm import tqdm

    h, w = shape
    if h % 32 or w % 32:
        raise ValueError(f"network input shape must have sides divisible by 32, got {tuple(shape)}")
    loader = DataLoader(_Images(ds, shape, protocol), batch_size=batch_size, num_workers=num_workers, shuffle=False)
    depth_net.eval()
    out = np.zeros((len(ds), h, w), np.float32)
    i = 0
    for x in tqdm(loader, desc=f"predict {ds.name}", disable=not progress):
        x = x.to(device).float().div(255)
        disp = sigmoid_to_disp(depth_net(x)[0][:, 0].float(), *depth_range).cpu().numpy()
        out[i:i + len(disp)] = disp
        i += len(disp)
    return out
