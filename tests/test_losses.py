import numpy as np
import torch

from kbr.losses import photometric_loss, reconstruction_loss, smoothness_loss, ssim


def test_ssim_identical_is_one_and_constant_shift_hand_computed():
    x = torch.rand(1, 3, 8, 8)
    assert torch.allclose(ssim(x, x), torch.ones_like(x), atol=1e-5)
    # Constant images a and b: variances vanish, SSIM = (2ab + c1) / (a^2 + b^2 + c1).
    a, b, c1 = 0.2, 0.6, 0.01 ** 2
    s = ssim(torch.full((1, 1, 5, 5), a), torch.full((1, 1, 5, 5), b))
    assert torch.allclose(s, torch.full_like(s, (2 * a * b + c1) / (a * a + b * b + c1)), atol=1e-4)


def test_ssim_matches_numpy_reference_at_a_pixel():
    torch.manual_seed(0)
    x, y = torch.rand(1, 1, 6, 6), torch.rand(1, 1, 6, 6)
    s = ssim(x, y)[0, 0, 2, 3].item()
    px, py = x[0, 0, 1:4, 2:5].numpy().astype(np.float64), y[0, 0, 1:4, 2:5].numpy().astype(np.float64)
    mx, my = px.mean(), py.mean()
    vx, vy, cxy = (px ** 2).mean() - mx ** 2, (py ** 2).mean() - my ** 2, (px * py).mean() - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    ref = (2 * mx * my + c1) * (2 * cxy + c2) / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2))
    assert abs(s - ref) < 1e-5


def test_photometric_loss_hand_computed():
    a, b = 0.2, 0.6
    x, y = torch.full((1, 3, 5, 5), a), torch.full((1, 3, 5, 5), b)
    c1 = 0.01 ** 2
    s = (2 * a * b + c1) / (a * a + b * b + c1)
    expected = 0.85 * (1 - s) / 2 + 0.15 * abs(a - b)
    out = photometric_loss(x, y)
    assert out.shape == (1, 1, 5, 5)
    assert torch.allclose(out, torch.full_like(out, expected), atol=1e-4)


def test_minimum_reconstruction_picks_best_support():
    target = torch.rand(2, 3, 16, 16)
    good, bad = target.clone(), torch.rand(2, 3, 16, 16)
    loss, maps = reconstruction_loss(target, [bad, good], automask=False)
    assert loss.item() < 1e-4
    loss_mean, _ = reconstruction_loss(target, [bad, good], automask=False, use_min=False)
    assert loss_mean.item() > 0.05


def test_automask_masks_a_static_pair():
    """Supports identical to the target (no motion): the identity loss wins, nothing is trained on."""
    target = torch.rand(1, 3, 16, 16)
    static = [target.clone(), target.clone()]
    warped = [torch.roll(target, 1, dims=-1), torch.roll(target, -1, dims=-1)]  # any warp is worse
    loss, maps = reconstruction_loss(target, warped, static, automask=True)
    assert maps["automask"].mean().item() == 0.0
    assert loss.item() < 1e-4
    # A moving pair whose warp is exact keeps (almost) all pixels.
    moving = [torch.rand(1, 3, 16, 16), torch.rand(1, 3, 16, 16)]
    _, maps = reconstruction_loss(target, [target.clone(), target.clone()], moving, automask=True)
    assert maps["automask"].mean().item() > 0.99


def test_smoothness_edge_aware():
    disp = torch.zeros(1, 1, 8, 8)
    disp[..., 4:] = 1.0
    disp = disp + 1
    flat_img = torch.zeros(1, 3, 8, 8)
    edge_img = torch.zeros(1, 3, 8, 8)
    edge_img[..., 4:] = 1.0
    # A disparity edge costs less where the image has an edge too.
    assert smoothness_loss(disp, edge_img) < smoothness_loss(disp, flat_img)
    assert smoothness_loss(torch.ones(1, 1, 8, 8), flat_img) == 0
    # Scale invariance from the mean normalisation.
    assert torch.allclose(smoothness_loss(disp, flat_img), smoothness_loss(3 * disp, flat_img))
