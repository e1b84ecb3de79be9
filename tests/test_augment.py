import random

import numpy as np
import pytest
import torch

from kbr.augment import PAPER_ASPECT_RATIOS, AspectRatioAug, PhotometricAug, sample_support_offset
from kbr.geometry import make_intrinsics, project


def test_paper_ratios():
    assert len(PAPER_ASPECT_RATIOS) == 16
    assert (16, 9) in PAPER_ASPECT_RATIOS and (6, 13) in PAPER_ASPECT_RATIOS and (18, 5) in PAPER_ASPECT_RATIOS


def _blob_batch(h, w, K, X):
    """An image with a single bright pixel where the 3-D point X projects."""
    pix, _ = project(X, K)
    u, v = pix[0, :, 0]
    img = torch.zeros(1, 1, 3, h, w)
    ui, vi = int(round(u.item())), int(round(v.item()))
    img[..., vi - 1:vi + 2, ui - 1:ui + 2] = 1.0
    return {"imgs": img, "imgs_aug": img.clone(), "K": K}


@pytest.mark.parametrize("seed", range(8))
def test_araug_keeps_projection_consistent_and_sides_multiple_of_32(seed):
    h, w = 192, 320
    K = make_intrinsics([200.0], [190.0], [161.0], [93.0])
    X = torch.tensor([[[0.3], [0.1], [4.0], [1.0]]])
    aug = AspectRatioAug(ref_shape=(192, 320), p=1.0)
    out = aug(_blob_batch(h, w, K, X), generator=random.Random(seed))
    oh, ow = out["imgs"].shape[-2:]
    assert oh % 32 == 0 and ow % 32 == 0
    assert abs(oh * ow - h * w) / (h * w) < 0.25
    pix, _ = project(X, out["K"])
    u, v = pix[0, :, 0]
    # The blob's intensity-weighted centre must be where the updated K projects the point.
    img = out["imgs"][0, 0, 0]
    ys, xs = torch.meshgrid(torch.arange(oh, dtype=torch.float32), torch.arange(ow, dtype=torch.float32), indexing="ij")
    # The point projects 16 px right of the centre: inside even the narrowest centre crop.
    assert img.sum() > 0
    cu, cv = (img * xs).sum() / img.sum(), (img * ys).sum() / img.sum()
    assert abs(cu - u.item()) < 1.0 and abs(cv - v.item()) < 1.0


def test_araug_crop_coverage_and_ratio():
    aug = AspectRatioAug(ref_shape=(384, 640))
    g = random.Random(0)
    for _ in range(200):
        y0, x0, ch, cw, oh, ow = aug.sample(384, 640, g)
        assert ch <= 384 and cw <= 640
        assert max(ch / 384, cw / 640) >= 0.5 - 1e-2
        r = cw / ch
        assert min(abs(r - a / b) / (a / b) for a, b in PAPER_ASPECT_RATIOS) < 0.05


def test_araug_probability_and_disabled():
    batch = {"imgs": torch.rand(2, 3, 3, 64, 96), "imgs_aug": torch.rand(2, 3, 3, 64, 96),
             "K": make_intrinsics([50.0] * 2, [50.0] * 2, [48.0] * 2, [32.0] * 2)}
    assert AspectRatioAug(ref_shape=(64, 96), enabled=False, p=1.0)(batch) is batch
    g = random.Random(1)
    aug = AspectRatioAug(ref_shape=(64, 96), p=0.7)
    changed = sum(aug(batch, generator=g) is not batch for _ in range(400))
    assert 0.6 < changed / 400 < 0.8


def test_photometric_aug_flip_updates_K_and_jitter_only_on_network_copy():
    imgs = (np.random.default_rng(0).random((3, 8, 12, 3)) * 255).astype(np.uint8)
    K = make_intrinsics([10.0], [10.0], [4.0], [3.0])[0].numpy()
    aug = PhotometricAug(p_flip=1.0, p_jitter=1.0)
    clean, jit, K2 = aug(imgs, K, np.random.default_rng(0))
    assert torch.allclose(clean, torch.from_numpy(imgs[:, :, ::-1].copy()).permute(0, 3, 1, 2).float() / 255)
    assert K2[0, 2] == 11 - 4
    assert not torch.allclose(clean, jit)
    # The same colour transform on every frame: the jittered frames are the same function of the clean.
    clean0, jit0, _ = PhotometricAug(p_flip=0.0, p_jitter=1.0)(np.repeat(imgs[:1], 3, 0), K, np.random.default_rng(1))
    assert torch.allclose(jit0[0], jit0[1]) and torch.allclose(jit0[1], jit0[2])


def test_support_offset_sampling():
    rng = np.random.default_rng(0)
    ks = {sample_support_offset(5, True, rng) for _ in range(300)}
    assert ks == {1, 2, 3, 4, 5}
    assert {sample_support_offset(5, False, rng) for _ in range(50)} == {1}
    with pytest.raises(ValueError):
        sample_support_offset(0, True, rng)


def test_araug_without_reference_keeps_the_batch_pixel_count():
    aug = AspectRatioAug(ref_shape=None, p=1.0)
    g = random.Random(3)
    for h, w in ((192, 640), (384, 640)):
        for _ in range(20):
            *_, oh, ow = aug.sample(h, w, g)
            assert abs(oh * ow - h * w) / (h * w) < 0.3 and oh % 32 == 0 and ow % 32 == 0
