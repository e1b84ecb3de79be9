"""Self-supervised losses: SSIM, photometric, minimum reconstruction with automasking, smoothness."""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor
import torch.nn.functional as F

from kbr.profiling import region

__all__ = ["reflect_box_mean3", "ssim", "photometric_loss", "stacked_photometric_loss", "identity_photometric_loss",
           "reconstruction_loss", "smoothness_loss"]


def _sum3x3(x: Tensor) -> Tensor:
    """Sums over every 3x3 window of (..., H+2, W+2) -> (..., H, W), as separable sums of shifted
    views (well under half the CPU cost of ``avg_pool2d``)."""
    y = x[..., :-2] + x[..., 1:-1]
    y += x[..., 2:]
    z = y[..., :-2, :] + y[..., 1:-1, :]
    z += y[..., 2:, :]
    return z


class ReflectBoxMean3(torch.autograd.Function):
    """3x3 mean with reflection padding, (B, C, H, W) -> (B, C, H, W): the numbers of
    ``avg_pool2d(F.pad(x, (1, 1, 1, 1), mode="reflect"), 3, 1)``.

    A hand-written backward because autograd's is most of SSIM's cost: each shifted view's
    gradient is a zero-filled full-size copy, and the reflection pad's backward another pass. The
    adjoint is the same window sum over the zero-padded gradient, with the padded border folded
    back onto the rows and columns it mirrors (the second and the second-to-last).
    """

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        return _sum3x3(F.pad(x, (1, 1, 1, 1), mode="reflect")).div_(9)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        gp = _sum3x3(F.pad(grad / 9, (2, 2, 2, 2)))        # gradient of the padded input
        # Fold the mirrored border back: padded row 0 is input row 1 (padded row 2), the last padded
        # row is input row H-2 (padded row -3); rows first, so the corners travel with the columns.
        gp[..., 2, :] += gp[..., 0, :]
        gp[..., -3, :] += gp[..., -1, :]
        gp[..., :, 2] += gp[..., :, 0]
        gp[..., :, -3] += gp[..., :, -1]
        return gp[..., 1:-1, 1:-1]


def reflect_box_mean3(x: Tensor) -> Tensor:
    """3x3 reflection-padded mean of (B, C, H, W), H and W at least 2."""
    if x.shape[-1] < 2 or x.shape[-2] < 2:
        raise ValueError(f"reflect_box_mean3 needs H, W >= 2 (reflection padding), got shape {tuple(x.shape)}")
    return ReflectBoxMean3.apply(x)


def pooled(*maps: Tensor) -> list[Tensor]:
    """3x3 reflection-padded means of same-shaped maps (..., C, H, W), in one pass over all of them."""
    x = torch.cat(maps, -3)
    lead, (c, h, w) = x.shape[:-3], x.shape[-3:]
    return list(reflect_box_mean3(x.reshape(-1, c, h, w)).reshape(*lead, c, h, w).chunk(len(maps), dim=-3))


def ssim(x: Tensor, y: Tensor, c1: float = 0.01 ** 2, c2: float = 0.03 ** 2) -> Tensor:
    """Per-pixel SSIM (..., C, H, W) with a 3x3 mean window and reflection padding. fp32 always.

    ``y`` may broadcast against ``x`` (one target for many warped views): its moments are then
    pooled once, not once per view.
    """
    with torch.autocast(device_type=x.device.type, enabled=False), region("ssim"):
        x, y = x.float(), y.float()
        mu_y, yy = pooled(y, y * y)
        mu_x, xx, xy = pooled(x, x * x, x * y)
        sig_x, sig_y, sig_xy = xx - mu_x ** 2, yy - mu_y ** 2, xy - mu_x * mu_y
        num = (2 * mu_x * mu_y + c1) * (2 * sig_xy + c2)
        den = (mu_x ** 2 + mu_y ** 2 + c1) * (sig_x + sig_y + c2)
        return (num / den).clamp(-1, 1)


def photometric_loss(pred: Tensor, target: Tensor, ssim_weight: float = 0.85) -> Tensor:
    """alpha * (1 - SSIM) / 2 + (1 - alpha) * L1, averaged over channels -> (..., 1, H, W).
    ``target`` may broadcast against ``pred``."""
    with region("photometric"):
        l1 = (pred.float() - target.float()).abs().mean(-3, keepdim=True)
        if ssim_weight == 0:
            return l1
        s = ((1 - ssim(pred, target)) / 2).clamp(0, 1).mean(-3, keepdim=True)
        return ssim_weight * s + (1 - ssim_weight) * l1


def stacked_photometric_loss(target: Tensor, images: Tensor | list[Tensor], ssim_weight: float = 0.85) -> Tensor:
    """Photometric loss of each of the images (..., B, C, H, W) against the target (B, C, H, W),
    in one batch -> (..., B, 1, H, W)."""
    images = torch.stack(list(images)) if isinstance(images, (list, tuple)) else images
    return photometric_loss(images, target, ssim_weight)


def identity_photometric_loss(target: Tensor, supports: Tensor | list[Tensor], ssim_weight: float = 0.85,
                              use_min: bool = True, photometric: Callable = stacked_photometric_loss) -> Tensor:
    """Automasking's identity loss: the unwarped supports (N, B, C, H, W) against the target, reduced
    over supports as the reprojection is (min or mean) -> (B, 1, H, W). ``photometric``: the
    ``stacked_photometric_loss`` to use (a compiled one)."""
    with region("automask"):
        identity = photometric(target, supports, ssim_weight)
        return identity.min(0)[0] if use_min else identity.mean(0)


def reconstruction_loss(target: Tensor, warped: Tensor | list[Tensor], supports: Tensor | list[Tensor] | None = None,
                        ssim_weight: float = 0.85, use_min: bool = True, automask: bool = True,
                        identity_loss: Tensor | None = None, valid: Tensor | None = None,
                        photometric: Callable = stacked_photometric_loss) -> tuple[Tensor, dict[str, Tensor]]:
    """Minimum reprojection loss over support frames with Monodepth2 automasking.

    ``warped`` are the N supports synthesised into the target view, (N, B, C, H, W), optionally with
    leading dimensions (e.g. (S, N, B, C, H, W) for all decoder scales at once); ``supports`` the raw
    (unwarped) supports (N, B, C, H, W), used for the identity loss of automasking (or pass
    ``identity_loss`` (B, 1, H, W), their min photometric loss, to reuse it). Returns the scalar loss
    (the mean over every leading index and pixel) and per-pixel maps (..., B, 1, H, W): ``photo`` the
    selected loss and ``automask`` 1 where a warped view won.

    ``valid`` (shaped as the warped views' loss, (..., N, B, 1, H, W), bool): where each support's
    sample landed inside it. Given, an out-of-view sample never competes: the border-clamped colour
    it reads costs nothing on textureless regions (the sky at the image's top edge) whatever the
    depth, so it would win the minimum and leave those pixels untrained. A pixel outside every
    support falls to the identity loss with automasking, and out of the loss without.

    ``photometric``: the ``stacked_photometric_loss`` to use (``KBRModule(compile=True)`` passes a
    compiled one).
    """
    warped = torch.stack(list(warped)) if isinstance(warped, (list, tuple)) else warped
    reproj = photometric(target, warped, ssim_weight)                        # (..., N, B, 1, H, W)
    with region("min_reprojection"):
        if valid is not None:
            if use_min:
                reproj = reproj.masked_fill(~valid, float("inf")).min(-5)[0]
            else:
                n_valid = valid.sum(-5)
                reproj = (reproj * valid).sum(-5) / n_valid.clamp(min=1)
                reproj = reproj.masked_fill(n_valid == 0, float("inf"))
        else:
            reproj = reproj.min(-5)[0] if use_min else reproj.mean(-5)
    out = {}
    if automask:
        if identity_loss is None:
            if supports is None:
                raise ValueError("automask=True needs the unwarped 'supports' or their 'identity_loss'")
            identity_loss = identity_photometric_loss(target, supports, ssim_weight, use_min, photometric)
        with region("automask"):
            # Noise at float resolution breaks exact ties (e.g. a perfectly static pair), drawn afresh
            # for each scale as the official code does.
            ident = identity_loss.expand_as(reproj)
            ident = ident + torch.finfo(ident.dtype).eps * torch.randn_like(ident)
            out["automask"] = (reproj <= ident).float().detach()   # ties go to the warp (min's first index)
            loss_map = torch.minimum(reproj, ident)
    else:
        seen = torch.isfinite(reproj)          # all True unless ``valid`` excluded a pixel
        loss_map = torch.where(seen, reproj, torch.zeros_like(reproj))
        out["automask"] = seen.to(reproj.dtype)
    out["photo"] = loss_map
    return loss_map.mean(), out


def image_gradients(x: Tensor) -> tuple[Tensor, Tensor]:
    """Absolute forward differences |x[j] - x[j+1]| along width and height, zero-padded at the last
    column/row so both keep the input's shape (and means count every pixel)."""
    dx = F.pad((x[..., :, :-1] - x[..., :, 1:]).abs(), (0, 1, 0, 0))
    dy = F.pad((x[..., :-1, :] - x[..., 1:, :]).abs(), (0, 0, 0, 1))
    return dx, dy


def smoothness_loss(disp: Tensor, image: Tensor) -> Tensor:
    """Edge-aware first-order smoothness of the mean-normalised disparity (B, 1, h, w); ``image``
    (B, 3, H, W) is resized bilinearly to the disparity's size when they differ."""
    if image.shape[-2:] != disp.shape[-2:]:
        image = F.interpolate(image, size=disp.shape[-2:], mode="bilinear", align_corners=False)
    disp = disp / disp.mean(dim=(2, 3), keepdim=True).clamp(min=torch.finfo(disp.dtype).eps)
    ddx, ddy = image_gradients(disp)
    idx, idy = image_gradients(image)
    return (ddx * torch.exp(-idx.mean(1, keepdim=True))).mean() + (ddy * torch.exp(-idy.mean(1, keepdim=True))).mean()
