import numpy as np
import torch

import pytest
import torch.nn.functional as F

from kbr.losses import photometric_loss, reconstruction_loss, reflect_box_mean3, smoothness_loss, ssim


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


@pytest.mark.parametrize("shape", [(2, 3, 7, 6), (1, 9, 2, 2), (3, 1, 2, 5), (1, 2, 11, 3)])
def test_reflect_box_mean3_values_and_gradient_equal_autograd_reference(shape):
    torch.manual_seed(0)
    x = torch.rand(shape, dtype=torch.float64, requires_grad=True)
    g = torch.rand(shape, dtype=torch.float64)
    ref = F.avg_pool2d(F.pad(x, (1, 1, 1, 1), mode="reflect"), 3, 1)
    (ref_grad,) = torch.autograd.grad(ref, x, g)
    out = reflect_box_mean3(x)
    (grad,) = torch.autograd.grad(out, x, g)
    assert torch.allclose(out, ref, atol=1e-12) and torch.allclose(grad, ref_grad, atol=1e-12)
    assert torch.autograd.gradcheck(reflect_box_mean3, (x,))
    # A hand case: reflection mirrors row/column 1 into the border, so a 1 at (1, 1) counts four
    # times in the corner's window, twice at (0, 1), once at (2, 2) and not at all at (3, 3).
    e = torch.zeros(1, 1, 4, 4)
    e[0, 0, 1, 1] = 1
    o = reflect_box_mean3(e)[0, 0] * 9
    assert [round(o[i, j].item(), 5) for i, j in [(0, 0), (0, 1), (2, 2), (3, 3)]] == [4, 2, 1, 0]


def test_reflect_box_mean3_rejects_a_side_below_two():
    with pytest.raises(ValueError, match="H, W >= 2"):
        reflect_box_mean3(torch.rand(1, 1, 1, 5))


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


def test_out_of_view_support_never_wins_the_minimum():
    """Support 0 reads the target's own colours (what a border-clamped sample reads on a flat sky),
    support 1 is a valid but imperfect view. Support 0 landing outside its image at the left half:
    with ``valid`` the minimum there is support 1's loss; where no support is in view the pixel
    falls to the identity loss (automask 0), or out of the loss without automasking."""
    torch.manual_seed(0)
    target = torch.rand(1, 3, 8, 8)
    clamped, other = target.clone(), (target + 0.2 * torch.rand(1, 3, 8, 8)).clamp(0, 1)
    valid = torch.ones(2, 1, 1, 8, 8, dtype=torch.bool)
    valid[0, ..., :4] = False                       # support 0 out of view on the left half
    valid[1, ..., :2, :] = False                    # support 1 out of view on the top two rows
    per_support = photometric_loss(torch.stack([clamped, other]), target)        # (2, 1, 1, 8, 8)
    _, plain = reconstruction_loss(target, [clamped, other], automask=False)
    assert plain["photo"].max().item() < 1e-6                                    # the clamped view wins
    _, masked = reconstruction_loss(target, [clamped, other], automask=False, valid=valid)
    photo, seen = masked["photo"][0, 0], masked["automask"][0, 0]
    assert torch.allclose(photo[2:, :4], per_support[1, 0, 0, 2:, :4])         # only support 1 is in view
    assert photo[:, 4:].max().item() < 1e-6                                      # support 0 in view: it wins
    assert seen[:2, :4].sum().item() == 0 and photo[:2, :4].abs().sum().item() == 0   # in no view
    assert seen.sum().item() == 64 - 8
    # With automasking, a pixel in no view takes the identity loss and is masked.
    supports = [torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8)]
    ident = photometric_loss(torch.stack(supports), target).min(0)[0][0, 0]
    _, am = reconstruction_loss(target, [clamped, other], supports, automask=True, valid=valid)
    assert torch.allclose(am["photo"][0, 0, :2, :4], ident[:2, :4], atol=1e-6)
    assert am["automask"][0, 0, :2, :4].sum().item() == 0
    # The mean over supports (use_min=False) averages the views in sight only.
    _, mean = reconstruction_loss(target, [clamped, other], automask=False, use_min=False, valid=valid)
    assert torch.allclose(mean["photo"][0, 0, 2:, :4], per_support[1, 0, 0, 2:, :4])
    assert torch.allclose(mean["photo"][0, 0, 2:, 4:], per_support[:, 0, 0, 2:, 4:].mean(0))
    # Gradients stay finite through the excluded entries.
    w = other.clone().requires_grad_(True)
    loss, _ = reconstruction_loss(target, [clamped, w], automask=False, valid=valid)
    loss.backward()
    assert torch.isfinite(w.grad).all() and w.grad[..., 2:, :4].abs().sum() > 0
