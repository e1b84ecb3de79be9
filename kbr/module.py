"""The LightningModule: composes networks, view synthesis, losses and augmentations; logs."""
from __future__ import annotations

import logging
import math
import random
from pathlib import Path

import lightning as L
import torch
from torch import Tensor, nn
import torch.nn.functional as F

from kbr.augment import AspectRatioAug
from kbr.geometry import invert_pose, sigmoid_to_depth, warp_image
from kbr.losses import reconstruction_loss, smoothness_loss, stacked_photometric_loss

log = logging.getLogger(__name__)


def parameter_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: no weight decay on biases and normalisation weights (1-D parameters)."""
    decay, no_decay = [], []
    for p in model.parameters():
        if p.requires_grad:
            (no_decay if p.ndim <= 1 else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


class KBRModule(L.LightningModule):
    def __init__(self, depth_net: nn.Module, pose_net: nn.Module, ar_aug: AspectRatioAug | None = None,
                 fwd_pose: bool = False, min_depth: float = 0.1, max_depth: float = 100.0,
                 ssim_weight: float = 0.85, smooth_weight: float = 1e-3, use_min: bool = True,
                 automask: bool = True, lr: float = 1e-4, weight_decay: float = 1e-3, warmup_steps: int = 1000,
                 decay_fraction: float = 1 / 3, decay_factor: float = 0.1, log_images_every_n_steps: int = 200,
                 viz_dir: str | None = None, channels_last: bool = False):
        super().__init__()
        self.save_hyperparameters(ignore=["depth_net", "pose_net", "ar_aug"])
        self.depth_net, self.pose_net, self.ar_aug = depth_net, pose_net, ar_aug
        if channels_last:  # faster convolutions on CPU (oneDNN) and on tensor cores
            self.depth_net.to(memory_format=torch.channels_last)
            self.pose_net.to(memory_format=torch.channels_last)
        self.viz_dir = Path(viz_dir) if viz_dir else None
        self._aug_rng = random.Random(0)

    @property
    def learn_K(self) -> bool:
        return bool(getattr(self.pose_net, "learn_K", False))

    # ------------------------------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        # The resolved training config travels with the weights: kbr-eval rebuilds the nets from it.
        if getattr(self, "kbr_config", None):
            checkpoint["kbr_config"] = self.kbr_config

    def on_fit_start(self) -> None:
        # AR-Aug shapes must follow the run's seed, yet differ across ranks.
        self._aug_rng = random.Random(torch.initial_seed() + self.global_rank)

    def predict_poses(self, target: Tensor, supports: Tensor, offsets: Tensor) -> tuple[list[Tensor], Tensor | None]:
        """Target->support transforms for each support (B, N, 3, H, W) and the mean learned K."""
        poses, Ks = [], []
        for j in range(supports.shape[1]):
            sup = supports[:, j]
            backward = bool((offsets[:, j] < 0).all())
            if self.hparams.fwd_pose and backward:
                # Automotive convention: always feed the pair in forward order, invert the result.
                T, K = self.pose_net(sup, target)
                T = invert_pose(T)
            else:
                T, K = self.pose_net(target, sup)
            poses.append(T)
            if K is not None:
                Ks.append(K)
        return poses, (torch.stack(Ks).mean(0) if Ks else None)

    def forward_losses(self, batch: dict) -> tuple[Tensor, dict]:
        imgs, imgs_aug, offsets = batch["imgs"], batch["imgs_aug"], batch["offsets"]
        target, supports = imgs[:, 0], imgs[:, 1:]
        disps = self.depth_net(imgs_aug[:, 0])
        poses, K_pred = self.predict_poses(imgs_aug[:, 0], imgs_aug[:, 1:], offsets)
        K = K_pred if K_pred is not None else batch["K"]
        h, w = target.shape[-2:]
        hp = self.hparams
        total, photo_sum, smooth_sum, mask = 0.0, 0.0, 0.0, None
        identity = None
        if hp.automask:  # the unwarped supports do not depend on the scale: compute once
            identity = stacked_photometric_loss(target, list(supports.unbind(1)), hp.ssim_weight).min(1, keepdim=True)[0]
        for s in sorted(disps):
            disp = disps[s]
            disp_full = F.interpolate(disp, size=(h, w), mode="bilinear", align_corners=False)
            depth = sigmoid_to_depth(disp_full, hp.min_depth, hp.max_depth)
            warped = [warp_image(supports[:, j], depth, K, poses[j])[0] for j in range(supports.shape[1])]
            photo, maps = reconstruction_loss(target, warped, None, hp.ssim_weight, hp.use_min, hp.automask,
                                              identity_loss=identity)
            img_s = F.interpolate(target, size=disp.shape[-2:], mode="area") if s else target
            smooth = smoothness_loss(disp, img_s)
            total = total + photo + hp.smooth_weight / 2 ** s * smooth
            photo_sum, smooth_sum = photo_sum + photo.detach(), smooth_sum + smooth.detach()
            if s == 0:
                mask = maps["automask"]
        n = len(disps)
        out = {"loss/photo": photo_sum / n, "loss/smooth": smooth_sum / n, "automask": mask.mean(),
               "disp": disps[0].detach(), "mask": mask, "K": K.detach()}
        return total / n, out

    def training_step(self, batch: dict, batch_idx: int):
        if self.ar_aug is not None:
            batch = self.ar_aug(batch, generator=self._aug_rng)
        loss, out = self.forward_losses(batch)
        if not torch.isfinite(loss):
            log.error("Non-finite loss (%s) at step %d: stopping; the last good checkpoint is kept.",
                      loss.item(), self.global_step)
            self.trainer.should_stop = True
            return None
        bs = batch["imgs"].shape[0]
        self.log("train/loss", loss, prog_bar=True, batch_size=bs)
        self.log_dict({f"train/{k}": v for k, v in out.items() if k.startswith("loss/") or k == "automask"},
                      batch_size=bs)
        self.log("train/redraws", batch["redraws"].float().sum(), reduce_fx="sum", batch_size=bs)
        h, w = batch["imgs"].shape[-2:]
        if self.learn_K:
            K = out["K"]
            self.log_dict({"K/fx": K[:, 0, 0].mean() / w, "K/fy": K[:, 1, 1].mean() / h,
                           "K/cx": K[:, 0, 2].mean() / w, "K/cy": K[:, 1, 2].mean() / h}, batch_size=bs)
            # The dataset K is only a reference here (never used when learning K).
            rel = (K[:, 0, 0] / batch["K"][:, 0, 0] - 1).abs().mean()
            self.log("K/fx_rel_err", rel, prog_bar=True, batch_size=bs)
        self.log("lr", self.optimizers().param_groups[0]["lr"], batch_size=bs)
        every = self.hparams.log_images_every_n_steps
        if every and self.global_step % every == 0 and self.global_rank == 0:
            self.log_panel(batch["imgs"][:, 0], out["disp"], out["mask"])
        return loss

    def validation_step(self, batch: dict, batch_idx: int):
        loss, out = self.forward_losses(batch)
        self.log("val/loss", loss, prog_bar=True, batch_size=batch["imgs"].shape[0], sync_dist=True)
        return loss

    # ------------------------------------------------------------------------------------------
    def log_panel(self, image: Tensor, disp: Tensor, mask: Tensor) -> None:
        from kbr.viz import make_panel

        panel = make_panel(image[:4], disp[:4], mask[:4])
        if self.viz_dir is not None:
            from kbr.viz import save_png

            save_png(panel, self.viz_dir / f"step_{self.global_step:07d}.png")
        logger = self.logger
        if logger is not None and hasattr(logger, "log_image"):
            try:
                logger.log_image(key="train/panel", images=[panel], caption=["image | disparity | automask"],
                                 step=self.global_step)
            except Exception as e:  # noqa: BLE001 - logging must never kill training
                log.warning("could not log the image panel: %s", e)

    def configure_optimizers(self):
        hp = self.hparams
        opt = torch.optim.AdamW(parameter_groups(self, hp.weight_decay), lr=hp.lr)
        total = max(1, int(self.trainer.estimated_stepping_batches))
        max_epochs = max(1, self.trainer.max_epochs or 1)
        steps_per_epoch = max(1, total // max_epochs)
        decay_epoch = math.ceil(max_epochs * (1 - hp.decay_fraction))
        warmup = max(0, int(hp.warmup_steps))

        def factor(step: int) -> float:
            f = min(1.0, (step + 1) / warmup) if warmup else 1.0
            if step // steps_per_epoch >= decay_epoch:
                f *= hp.decay_factor
            return f

        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
