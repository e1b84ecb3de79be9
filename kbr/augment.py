"""Augmentations: aspect-ratio crop+resize (one draw per batch), flip/colour jitter (per sample), supports.

The batch sampler draws one ``ARParams`` per batch (``AspectRatioAug.sample``) and every item of the
batch applies it in the data-loader worker (``AspectRatioAug.apply``), after flip and jitter, exactly
where the official code applies it to the whole batch: frames are loaded at full resolution, the
aspect-ratio crop is taken there and the result is resized down. Doing it in the workers keeps the
full-resolution frames out of the collate/transfer path and makes each batch's draw a pure function
of (seed, epoch, batch index), so a resumed run draws the same crops.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
import torch.nn.functional as F

from kbr.geometry import check_convention, crop_intrinsics, flip_intrinsics, scale_intrinsics

# Appendix "Aspect Ratio Augmentation" of the paper, as width:height.
PAPER_ASPECT_RATIOS: tuple[tuple[int, int], ...] = (
    (6, 13), (9, 16), (3, 5), (2, 3), (4, 5), (1, 1),                       # portrait
    (5, 4), (4, 3), (3, 2), (14, 9), (5, 3), (16, 9), (2, 1), (24, 10), (33, 10), (18, 5),  # landscape
)


def round_to_multiple(x: float, m: int = 32, minimum: int = 64) -> int:
    """Nearest multiple of m, at least ``minimum`` (the decoder's reflection padding needs the
    stride-32 features to be at least 2 pixels wide)."""
    return max(minimum, int(round(x / m)) * m)


@dataclass(frozen=True)
class ARParams:
    """One batch's draw: an optional centre crop ``(h, w)`` of the loaded frames, then a resize to
    ``out_shape`` ``(h, w)``."""

    crop: tuple[int, int] | None
    out_shape: tuple[int, int]


def sample_crop_shape(h: int, w: int, rng: np.random.Generator, ratios=PAPER_ASPECT_RATIOS,
                      crop_min: float = 0.5, crop_max: float = 1.0, n: int = 10) -> tuple[int, int]:
    """A centre-crop shape with a random paper aspect ratio (w:h).

    As the official sampler: ``n`` random heights and ``n`` random widths in [min, max) of the image
    size, each completed by the ratio (truncated), and one of the candidates that fit drawn at
    random. Sampling from both sides keeps the ratio distribution uniform whatever the image shape;
    only one of the crop's sides is guaranteed to lie in [min, max).
    """
    rw, rh = ratios[rng.integers(len(ratios))]
    r = rw / rh
    hs = rng.integers(int(h * crop_min), max(int(h * crop_max), int(h * crop_min) + 1), n)
    ws = rng.integers(int(w * crop_min), max(int(w * crop_max), int(w * crop_min) + 1), n)
    # float32 products, as the official torch arithmetic (int64 tensor x Python float): float64
    # truncates 1 px differently for a few sides.
    r32 = np.float32(r)
    cand_h = np.concatenate([hs, (ws.astype(np.float32) / r32).astype(np.int64)])
    cand_w = np.concatenate([(r32 * hs.astype(np.float32)).astype(np.int64), ws])
    ok = np.flatnonzero((cand_h > 0) & (cand_h <= h) & (cand_w > 0) & (cand_w <= w))
    if not len(ok):
        raise ValueError(f"no {rw}:{rh} crop of a {h}x{w} image covers {crop_min:.0%}-{crop_max:.0%} of a side")
    i = ok[rng.integers(len(ok))]
    return int(cand_h[i]), int(cand_w[i])


def fit_pixel_count(shape: tuple[int, int], ref_shape: tuple[int, int], fraction: float = 1.0,
                    multiple: int = 32) -> tuple[int, int]:
    """Sides (multiples of ``multiple``) for ``shape``'s aspect ratio with at most ``fraction`` of the
    pixels of ``ref_shape``: scale to the reference pixel count, round each side, then shrink both
    sides a step at a time until it fits (the official resize rule).

    Sides never go below ``2 * multiple``, which the depth decoder's reflection padding needs; the
    clamp only acts on small reference shapes (never at the paper's 384x640 budget).
    """
    h, w = shape
    n_ref = ref_shape[0] * ref_shape[1]
    s = math.sqrt(n_ref / (h * w))
    oh, ow = (int(round(s * x / multiple)) * multiple for x in (h, w))
    while oh * ow > n_ref * fraction and min(oh, ow) > 2 * multiple:
        oh, ow = oh - multiple, ow - multiple
    return max(oh, 2 * multiple), max(ow, 2 * multiple)


@dataclass
class AspectRatioAug:
    """The paper's aspect-ratio augmentation, as the official code runs it.

    With probability ``p``: a centre crop with one of the 16 paper ratios (``sample_crop_shape``),
    resized to at most ``crop_fraction`` (0.8) of the pixels of ``ref_shape``. Otherwise, and always
    when disabled (the no-AR-Aug ablation), frames whose shape differs from ``ref_shape`` are resized
    to at most its pixel count, keeping their aspect ratio (KITTI's 376x1242 frames become 256x864).
    ``ref_shape=None`` keeps each batch's own pixel count. Sides are multiples of ``multiple``.
    """

    ref_shape: tuple[int, int] | None = (384, 640)
    p: float = 0.7
    ratios: tuple[tuple[int, int], ...] = PAPER_ASPECT_RATIOS
    min_coverage: float = 0.5
    max_coverage: float = 1.0
    crop_fraction: float = 0.8
    multiple: int = 32
    enabled: bool = True
    convention: str = "official"

    def __post_init__(self):
        check_convention(self.convention)
        if self.ref_shape is not None:
            self.ref_shape = tuple(int(v) for v in self.ref_shape)
        # Plain tuples: a config's ListConfig cannot be indexed by numpy integers.
        self.ratios = tuple((int(rw), int(rh)) for rw, rh in self.ratios)

    def sample(self, shape: tuple[int, int], rng: np.random.Generator) -> ARParams | None:
        """The draw for a batch of frames of ``shape``; None when they pass unchanged."""
        shape = tuple(int(v) for v in shape)
        ref = self.ref_shape or shape
        if self.enabled and rng.random() < self.p:
            crop = sample_crop_shape(*shape, rng, self.ratios, self.min_coverage, self.max_coverage)
            return ARParams(crop, fit_pixel_count(crop, ref, self.crop_fraction, self.multiple))
        if ref != shape:
            return ARParams(None, fit_pixel_count(shape, ref, 1.0, self.multiple))
        return None

    def apply(self, frames: Tensor, K: Tensor, params: ARParams | None) -> tuple[Tensor, Tensor]:
        """Crop and resize (N, C, H, W) float frames and their (4, 4) K by one batch draw."""
        if params is None:
            return frames, K
        h, w = frames.shape[-2:]
        if params.crop is not None:
            ch, cw = params.crop
            # The centre window starts at int(H/2 - h/2) (kornia's centre crop, an exact slice).
            y0, x0 = int(h / 2 - ch / 2), int(w / 2 - cw / 2)
            frames = frames[..., y0:y0 + ch, x0:x0 + cw]
            K = crop_intrinsics(K, x0, y0, (ch, cw), (h, w), self.convention)
            h, w = ch, cw
        oh, ow = params.out_shape
        if (oh, ow) != (h, w):
            # Plain bilinear (no antialiasing), as the official batch resize.
            frames = F.interpolate(frames, size=(oh, ow), mode="bilinear", align_corners=False)
            K = scale_intrinsics(K, ow / w, oh / h, self.convention)
        return frames, K


@dataclass
class PhotometricAug:
    """Horizontal flip and colour jitter, each with probability ``p``, identical for the target and
    its supports. The jittered copy feeds the networks; the losses use the clean images.

    The jitter is kornia's ``ColorJiggle`` with the official ranges (additive brightness, contrast,
    saturation and hue factors, in a random order). Each of its steps is a per-pixel colour map, so
    ``jitter_after_ar_aug=True`` (the default) applies it after AR-Aug's crop and resize, to the
    frames at the network's size: about 4x fewer pixels than 720p frames, and the distribution of
    the network's input equal to the official order's within resampling noise
    (docs/notes/2026-12-21-jitter-order.md). ``False`` jitters the loaded frames, as the official
    loader. Either way the draws (flip, jitter, its seed) are the same, in the same order.
    """

    p_flip: float = 0.5
    p_jitter: float = 0.5
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.1
    jitter_after_ar_aug: bool = True
    convention: str = "official"

    def __post_init__(self):
        check_convention(self.convention)
        self._jiggle = None
        if self.p_jitter > 0:
            # Imported here, in the process that builds the dataset, not first inside a forked
            # data-loader worker: W&B's import hooks report a new import to the live run, which
            # raises wandb's ForkedError in a worker (the default `python train.py` crashed so).
            import kornia.augmentation  # noqa: F401

    def __getstate__(self):
        return {**self.__dict__, "_jiggle": None}   # rebuilt in each worker

    def jiggle(self, x: Tensor, seed: int) -> Tensor:
        """One random colour transform, from ``seed``, applied to every image of ``x`` (N, 3, H, W)."""
        if self._jiggle is None:
            import kornia.augmentation as ka

            b, c, s = self.brightness, self.contrast, self.saturation
            self._jiggle = ka.ColorJiggle(brightness=(1 - b, 1 + b), contrast=(1 - c, 1 + c),
                                          saturation=(1 - s, 1 + s), hue=(-self.hue, self.hue),
                                          p=1.0, same_on_batch=True, keepdim=True)
        # kornia draws from torch's global generator: fork it so the draw depends on the seed only.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return self._jiggle(x)

    def flip_and_draw(self, imgs: np.ndarray, K: np.ndarray,
                      rng: np.random.Generator) -> tuple[Tensor, Tensor, int | None]:
        """imgs (N, H, W, 3) uint8 -> (N, 3, H, W) float frames, flipped or not, their K, and the
        seed of the jitter to apply (None: no jitter)."""
        x = torch.from_numpy(np.ascontiguousarray(imgs)).permute(0, 3, 1, 2).float() / 255
        K = torch.from_numpy(K).float()
        if rng.random() < self.p_flip:
            x = x.flip(-1)
            K = flip_intrinsics(K, x.shape[-1], self.convention)
        seed = int(rng.integers(2 ** 31 - 1)) if rng.random() < self.p_jitter else None
        return x, K, seed

    def __call__(self, imgs: np.ndarray, K: np.ndarray, rng: np.random.Generator) -> tuple[Tensor, Tensor, Tensor]:
        """imgs (N, H, W, 3) uint8 [target, supports...] -> clean (N, 3, H, W), jittered, K (no resize
        in between: the order does not matter here)."""
        x, K, seed = self.flip_and_draw(imgs, K, rng)
        return x, (x if seed is None else self.jiggle(x, seed)), K


def sample_support_offset(max_offset: int, randomize: bool, rng: np.random.Generator) -> int:
    """The k of the (-k, +k) support pair: uniform in 1..max_offset when randomised, else 1."""
    if max_offset < 1:
        raise ValueError(f"max_offset must be >= 1, got {max_offset}")
    return int(rng.integers(1, max_offset + 1)) if randomize else 1
