import numpy as np
import pytest
import torch

from kbr.augment import (PAPER_ASPECT_RATIOS, ARParams, AspectRatioAug, PhotometricAug, fit_pixel_count,
                         sample_crop_shape, sample_support_offset)
from kbr.geometry import make_intrinsics, project


def test_paper_ratios():
    assert len(PAPER_ASPECT_RATIOS) == 16
    assert (16, 9) in PAPER_ASPECT_RATIOS and (6, 13) in PAPER_ASPECT_RATIOS and (18, 5) in PAPER_ASPECT_RATIOS


@pytest.mark.parametrize("shape,ref,fraction,expected", [
    ((376, 1242), (384, 640), 1.0, (256, 864)),   # KITTI full-resolution batches without a crop
    ((720, 1280), (384, 640), 1.0, (352, 640)),   # 360 rounds down to 352
    ((192, 640), (384, 640), 1.0, (256, 896)),    # the no-AR-Aug ablation upsamples KITTI
    ((360, 640), (384, 640), 0.8, (320, 608)),    # 384x672 -> 352x640 -> 320x608 fits 80% of the budget
])
def test_fit_pixel_count_hand_computed(shape, ref, fraction, expected):
    assert fit_pixel_count(shape, ref, fraction) == expected


def test_sample_crop_shape_ratios_and_coverage():
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(2000):
        ch, cw = sample_crop_shape(720, 1280, rng)
        assert 0 < ch <= 720 and 0 < cw <= 1280
        # One side is drawn in [50%, 100%) of the image; the other completes the ratio (truncated).
        assert 0.5 <= ch / 720 < 1 or 0.5 <= cw / 1280 < 1
        ratio = min(PAPER_ASPECT_RATIOS, key=lambda r: abs(r[0] / r[1] - cw / ch))
        assert abs(ratio[0] / ratio[1] - cw / ch) / (ratio[0] / ratio[1]) < 0.02
        seen.add(ratio)
    assert seen == set(PAPER_ASPECT_RATIOS)


def test_sample_probability_disabled_and_reference():
    aug = AspectRatioAug(ref_shape=(384, 640), p=0.7)
    rng = np.random.default_rng(1)
    draws = [aug.sample((720, 1280), rng) for _ in range(1000)]
    crops = [d for d in draws if d.crop is not None]
    assert 0.66 < len(crops) / 1000 < 0.74
    assert all(d.out_shape[0] * d.out_shape[1] <= 0.8 * 384 * 640 for d in crops)
    assert all(d.out_shape[0] % 32 == 0 and d.out_shape[1] % 32 == 0 for d in draws)
    assert {d.out_shape for d in draws if d.crop is None} == {(352, 640)}
    off = AspectRatioAug(ref_shape=(384, 640), enabled=False)
    assert off.sample((384, 640), rng) is None                                # nothing to do
    assert off.sample((192, 640), rng) == ARParams(None, (256, 896))          # still resized to the budget
    assert AspectRatioAug(ref_shape=None, p=0.0).sample((192, 640), rng) is None


def _blob(h, w, K, X):
    """An image with a single bright 3x3 blob where the 3-D point X projects."""
    pix, _ = project(X, K)
    u, v = (int(round(c.item())) for c in pix[0, :, 0])
    img = torch.zeros(1, 3, h, w)
    img[..., v - 1:v + 2, u - 1:u + 2] = 1.0
    return img


@pytest.mark.parametrize("seed", range(6))
def test_apply_keeps_projection_consistent_corrected(seed):
    h, w = 192, 320
    K = make_intrinsics([200.0], [190.0], [161.0], [93.0])[0]
    X = torch.tensor([[[0.3], [0.1], [4.0], [1.0]]])     # 16 px right of centre: inside every crop
    aug = AspectRatioAug(ref_shape=(192, 320), p=1.0, convention="corrected")
    params = aug.sample((h, w), np.random.default_rng(seed))
    out, K2 = aug.apply(_blob(h, w, K[None], X), K, params)
    oh, ow = out.shape[-2:]
    assert (oh, ow) == params.out_shape and oh % 32 == 0 and ow % 32 == 0
    img = out[0, 0]
    ys, xs = torch.meshgrid(torch.arange(oh, dtype=torch.float32), torch.arange(ow, dtype=torch.float32), indexing="ij")
    cu, cv = (img * xs).sum() / img.sum(), (img * ys).sum() / img.sum()
    pix, _ = project(X, K2[None])
    assert abs(cu - pix[0, 0, 0].item()) < 1.0 and abs(cv - pix[0, 1, 0].item()) < 1.0


def test_apply_official_K_rules_hand_computed():
    K = make_intrinsics([500.0], [500.0], [640.0], [360.0])[0]
    frames = torch.rand(2, 3, 720, 1280)
    aug = AspectRatioAug(ref_shape=(384, 640))
    out, K2 = aug.apply(frames, K, ARParams((540, 960), (320, 576)))
    # The crop starts at int(H/2 - h/2) = 90, int(W/2 - w/2) = 160: an exact slice before resizing.
    ref = torch.nn.functional.interpolate(frames[..., 90:630, 160:1120], size=(320, 576), mode="bilinear",
                                          align_corners=False)
    assert torch.equal(out, ref)
    # Official: principal point scaled by the crop ratio, then every row by the resize factor.
    sx, sy = 576 / 960, 320 / 540
    expected = torch.tensor([[500 * sx, 0, 640 * 960 / 1280 * sx], [0, 500 * sy, 360 * 540 / 720 * sy]])
    assert torch.allclose(K2[:2, :3], expected)


def test_photometric_aug_flip_and_jitter():
    imgs = (np.random.default_rng(0).random((3, 8, 12, 3)) * 255).astype(np.uint8)
    K = make_intrinsics([10.0], [10.0], [4.0], [3.0])[0].numpy()
    clean, jit, K2 = PhotometricAug(p_flip=1.0, p_jitter=1.0)(imgs, K, np.random.default_rng(0))
    assert torch.allclose(clean, torch.from_numpy(imgs[:, :, ::-1].copy()).permute(0, 3, 1, 2).float() / 255)
    assert torch.equal(K2, torch.from_numpy(K))                       # official: K unchanged
    assert not torch.allclose(clean, jit)
    _, _, Kc = PhotometricAug(p_flip=1.0, p_jitter=0.0, convention="corrected")(imgs, K, np.random.default_rng(0))
    assert Kc[0, 2] == 11 - 4
    # The same colour transform on every frame, and the same one again for the same seed.
    same = np.repeat(imgs[:1], 3, 0)
    _, j0, _ = PhotometricAug(p_flip=0.0, p_jitter=1.0)(same, K, np.random.default_rng(1))
    _, j1, _ = PhotometricAug(p_flip=0.0, p_jitter=1.0)(same, K, np.random.default_rng(1))
    assert torch.allclose(j0[0], j0[1]) and torch.allclose(j0[1], j0[2]) and torch.equal(j0, j1)
    # The jitter does not touch the global generator (its draw comes from the item's seed).
    torch.manual_seed(5)
    before = torch.rand(1)
    torch.manual_seed(5)
    PhotometricAug(p_flip=0.0, p_jitter=1.0)(same, K, np.random.default_rng(2))
    assert torch.equal(torch.rand(1), before)


def test_support_offset_sampling():
    rng = np.random.default_rng(0)
    ks = {sample_support_offset(5, True, rng) for _ in range(300)}
    assert ks == {1, 2, 3, 4, 5}
    assert {sample_support_offset(5, False, rng) for _ in range(50)} == {1}
    with pytest.raises(ValueError):
        sample_support_offset(0, True, rng)


def test_ratios_from_a_config_list():
    """`aug.aspect_ratio.ratios` set in a config arrives as a ListConfig, which numpy integers cannot
    index: the draw must still work and keep only the configured ratio."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    cfg = OmegaConf.create({"_target_": "kbr.augment.AspectRatioAug", "ref_shape": [96, 160], "p": 1.0,
                            "ratios": [[1, 1]], "crop_fraction": 1.0})
    aug = instantiate(cfg)
    rng = np.random.default_rng(0)
    for _ in range(20):
        ch, cw = aug.sample((96, 160), rng).crop
        assert abs(cw - ch) <= 1


WANDB_WORKER_SCRIPT = r"""
import sys, numpy as np, torch, wandb
from torch.utils.data import DataLoader, Dataset
from kbr.augment import PhotometricAug

class Frames(Dataset):
    def __init__(self):
        self.aug = PhotometricAug(p_flip=0.0, p_jitter=1.0)
    def __len__(self):
        return 2
    def __getitem__(self, i):
        imgs = np.random.default_rng(i).integers(0, 255, (3, 16, 24, 3), dtype=np.uint8)
        _, jittered, _ = self.aug(imgs, np.eye(4, dtype=np.float32), np.random.default_rng(i))
        return jittered

run = wandb.init(mode="offline", dir=sys.argv[1], project="kbr-test")
batches = list(DataLoader(Frames(), batch_size=1, num_workers=1, multiprocessing_context="fork"))
run.finish()
assert len(batches) == 2 and batches[0].shape == (1, 3, 3, 16, 24)
print("ok")
"""


def test_colour_jitter_in_a_forked_worker_under_a_live_wandb_run(tmp_path):
    """The default `python train.py` logs to W&B while forked workers jitter colours: the jitter's
    first kornia import must not happen in the worker (W&B's import hook raised ForkedError there)."""
    import os
    import subprocess
    import sys

    pytest.importorskip("wandb")
    # A fresh interpreter: in this one other tests may have imported kornia already.
    out = subprocess.run([sys.executable, "-c", WANDB_WORKER_SCRIPT, str(tmp_path)], capture_output=True, text=True,
                         timeout=300, env={**os.environ, "WANDB_SILENT": "true"})
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-3000:]
