"""Self-supervised losses: SSIM, photometric, minimum reconstruction with automasking, smoothness."""
from __future__ import annotations

import torch
from torch import Tensor
import torch.nn.functional as F

__all__ = ["ssim", "photometric_loss", "stacked_photometric_loss", "reconstruction_loss", "smoothness_loss"]


def box_filter3(x: Tensor) -> Tensor:
    """3x3 mean of a padded (B, C, H+2, W+2) tensor -> (B, C, H, W). Separable sums of shifted
    views: the same numbers as ``avg_pool2d(x, 3, 1)`` at well under half its CPU cost."""
    y = x[..., :-2] + x[..., 1:-1] + x[..., 2:]
    return (y[..., :-2, :] + y[..., 1:-1, :] + y[..., 2:, :]) / 9


def ssim(x: Tensor, y: Tensor, c1: float = 0.01 ** 2, c2: float = 0.03 ** 2) -> Tensor:
    """Per-pixel SSIM (B, C, H, W) with a 3x3 mean window and reflection padding. fp32 always."""
    with torch.autocast(device_type=x.device.type, enabled=False):
        x, y = x.float(), y.float()
        # One pooling call over all five moments: pooling dominates the loss cost on CPU.
        stats = F.pad(torch.cat([x, y, x * x, y * y, x * y], 1), (1, 1, 1, 1), mode="reflect")
        mu_x, mu_y, xx, yy, xy = box_filter3(stats).chunk(5, dim=1)
        sig_x, sig_y, sig_xy = xx - mu_x ** 2, yy - mu_y ** 2, xy - mu_x * mu_y
        num = (2 * mu_x * mu_y + c1) * (2 * sig_xy + c2)
        den = (mu_x ** 2 + mu_y ** 2 + c1) * (sig_x + sig_y + c2)
        return (num / den).clamp(-1, 1)


def photometric_loss(pred: Tensor, target: Tensor, ssim_weight: float = 0.85) -> Tensor:
    """alpha * (1 - SSIM) / 2 + (1 - alpha) * L1, averaged over channels -> (B, 1, H, W)."""
    l1 = (pred.float() - target.float()).abs().mean(1, keepdim=True)
    if ssim_weight == 0:
        return l1
    s = ((1 - ssim(pred, target)) / 2).clamp(0, 1).mean(1, keepdim=True)
    return ssim_weight * s + (1 - ssim_weight) * l1


def stacked_photometric_loss(target: Tensor, images: list[Tensor], ssim_weight: float = 0.85) -> Tensor:
    """Photometric loss of each image against the target, computed in one batch -> (B, N, H, W)."""
    n = len(images)
    loss = photometric_loss(torch.cat(images, 0), target.repeat(n, 1, 1, 1), ssim_weight)
    return torch.cat(loss.chunk(n, 0), 1)


def reconstruction_loss(target: Tensor, warped: list[Tensor], supports: list[Tensor] | None = None,
                        ssim_weight: float = 0.85, use_min: bool = True, automask: bool = True,
                        identity_loss: Tensor | None = None) -> tuple[Tensor, dict[str, Tensor]]:
    """Minimum reprojection loss over support frames with Monodepth2 automasking.

    ``warped`` are the supports synthesised into the target view, ``supports`` the raw (unwarped)
    supports, used for the identity loss of automasking (pass ``identity_loss``, the min over
    supports of their photometric loss, to reuse it across scales). Returns the scalar loss and
    per-pixel maps (``photo`` the selected loss, ``automask`` 1 where a warped view won).
    """
    reproj = stacked_photometric_loss(target, warped, ssim_weight)
    reproj = reproj.min(1, keepdim=True)[0] if use_min else reproj.mean(1, keepdim=True)
    out = {}
    if automask:
        if identity_loss is None:
            if supports is None:
                raise ValueError("automask=True needs the unwarped 'supports' or their 'identity_loss'")
            identity_loss = stacked_photometric_loss(target, supports, ssim_weight).min(1, keepdim=True)[0]
        ident = identity_loss
        # Tiny noise breaks exact ties (e.g. a perfectly static pair) in favour of neither side.
        ident = ident + 1e-5 * torch.randn_like(ident)
        mask = (reproj < ident).float()
        loss_map = torch.minimum(reproj, ident)
        out["automask"] = mask.detach()
    else:
        loss_map = reproj
        out["automask"] = torch.ones_like(reproj)
    out["photo"] = loss_map
    return loss_map.mean(), out


def smoothness_loss(disp: Tensor, image: Tensor) -> Tensor:
    """Edge-aware first-order smoothness of the mean-normalised disparity."""
    disp = disp / (disp.mean(dim=(2, 3), keepdim=True) + 1e-7)
    dx = (disp[..., :, :-1] - disp[..., :, 1:]).abs()
    dy = (disp[..., :-1, :] - disp[..., 1:, :]).abs()
    ix = (image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, keepdim=True)
    iy = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()
