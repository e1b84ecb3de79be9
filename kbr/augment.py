"""Augmentations: aspect-ratio crop+resize (batch level), flip/colour jitter (sample level), supports."""
from __future__ import annotations

import math
import random
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
import torch.nn.functional as F

from kbr.geometry import crop_intrinsics, flip_intrinsics, scale_intrinsics

# Appendix "Aspect Ratio Augmentation" of the paper, as width:height.
PAPER_ASPECT_RATIOS: tuple[tuple[int, int], ...] = (
    (6, 13), (9, 16), (3, 5), (2, 3), (4, 5), (1, 1),                       # portrait
    (5, 4), (4, 3), (3, 2), (14, 9), (5, 3), (16, 9), (2, 1), (24, 10), (33, 10), (18, 5),  # landscape
)


def round_to_multiple(x: float, m: int = 32, minimum: int = 64) -> int:
    """Nearest multiple of m, at least ``minimum`` (the decoder's reflection padding needs the
    stride-32 features to be at least 2 pixels wide)."""
    return max(minimum, int(round(x / m)) * m)


@dataclass
class AspectRatioAug:
    """Centre-crop to a random aspect ratio covering 50-100% of the height or width, then resize to
    about the pixel count of ``ref_shape`` with sides that are multiples of ``multiple``.

    Applied to a whole batch at once (one shape per batch), so batches keep a single shape. Every
    image tensor listed in ``image_keys`` and the intrinsics ``K`` are updated consistently.
    """

    ref_shape: tuple[int, int] | None = (384, 640)   # None: keep the input's own pixel count
    p: float = 0.7
    ratios: tuple[tuple[int, int], ...] = PAPER_ASPECT_RATIOS
    min_coverage: float = 0.5
    multiple: int = 32
    enabled: bool = True

    def sample(self, h: int, w: int, generator: random.Random) -> tuple[int, int, int, int, int, int]:
        """(y0, x0, crop_h, crop_w, out_h, out_w) for an (h, w) image."""
        rw, rh = self.ratios[generator.randrange(len(self.ratios))]
        r = rw / rh
        s = generator.uniform(self.min_coverage, 1.0)
        if r >= w / h:   # wider than the image: the width bounds the crop
            cw = s * w
            ch = cw / r
        else:
            ch = s * h
            cw = ch * r
        cw, ch = max(1, int(round(cw))), max(1, int(round(ch)))
        x0, y0 = (w - cw) // 2, (h - ch) // 2
        n = h * w if self.ref_shape is None else self.ref_shape[0] * self.ref_shape[1]
        out_h = round_to_multiple(math.sqrt(n / r), self.multiple, 2 * self.multiple)
        out_w = round_to_multiple(math.sqrt(n * r), self.multiple, 2 * self.multiple)
        return y0, x0, ch, cw, out_h, out_w

    def __call__(self, batch: dict, image_keys: tuple[str, ...] = ("imgs", "imgs_aug"),
                 generator: random.Random | None = None) -> dict:
        g = generator or random
        if not self.enabled or g.random() >= self.p:
            return batch
        h, w = batch[image_keys[0]].shape[-2:]
        y0, x0, ch, cw, oh, ow = self.sample(h, w, g)
        out = dict(batch)
        for k in image_keys:
            x = batch[k]
            shape = x.shape
            x = x.reshape(-1, *shape[-3:])[..., y0:y0 + ch, x0:x0 + cw]
            x = F.interpolate(x, size=(oh, ow), mode="bilinear", align_corners=False, antialias=True)
            out[k] = x.reshape(*shape[:-2], oh, ow)
        out["K"] = scale_intrinsics(crop_intrinsics(batch["K"], x0, y0), ow / cw, oh / ch)
        return out


@dataclass
class PhotometricAug:
    """Horizontal flip and colour jitter, each with probability ``p``, identical for the target and
    its supports. The jittered copy feeds the networks; the losses use the clean images."""

    p_flip: float = 0.5
    p_jitter: float = 0.5
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05

    def __call__(self, imgs: np.ndarray, K: np.ndarray, rng: np.random.Generator) -> tuple[Tensor, Tensor, Tensor]:
        """imgs (N, H, W, 3) uint8 [target, supports...] -> clean (N, 3, H, W), jittered, K."""
        x = torch.from_numpy(np.ascontiguousarray(imgs)).permute(0, 3, 1, 2).float() / 255
        K = torch.from_numpy(K).float()
        if rng.random() < self.p_flip:
            x = x.flip(-1)
            K = flip_intrinsics(K, x.shape[-1])
        x_aug = x
        if rng.random() < self.p_jitter:
            x_aug = colour_jitter(x, rng, self.brightness, self.contrast, self.saturation, self.hue)
        return x, x_aug, K


def colour_jitter(x: Tensor, rng: np.random.Generator, brightness: float, contrast: float,
                  saturation: float, hue: float) -> Tensor:
    """One random colour transform applied identically to every image of ``x`` (N, 3, H, W)."""
    import torchvision.transforms.v2.functional as TF

    b = rng.uniform(1 - brightness, 1 + brightness)
    c = rng.uniform(1 - contrast, 1 + contrast)
    s = rng.uniform(1 - saturation, 1 + saturation)
    h = rng.uniform(-hue, hue)
    ops = [(TF.adjust_brightness, b), (TF.adjust_contrast, c), (TF.adjust_saturation, s), (TF.adjust_hue, h)]
    for i in rng.permutation(len(ops)):
        fn, v = ops[i]
        x = fn(x, v)
    return x.clamp(0, 1)


def sample_support_offset(max_offset: int, randomize: bool, rng: np.random.Generator) -> int:
    """The k of the (-k, +k) support pair: uniform in 1..max_offset when randomised, else 1."""
    if max_offset < 1:
        raise ValueError(f"max_offset must be >= 1, got {max_offset}")
    return int(rng.integers(1, max_offset + 1)) if randomize else 1
