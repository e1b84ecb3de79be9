"""The LightningModule: composes networks, view synthesis and losses; logs.

Augmentations (flip, jitter, AR-Aug) happen in the data-loader workers (``kbr.data``); this module
sees batches ready for the networks: ``imgs`` (clean, for the losses) and ``imgs_aug`` (jittered,
for the networks) of shape (B, 1 + N, 3, H, W), ``K`` (B, 4, 4), support ``offsets`` (B, N).
"""
from __future__ import annotations

import logging
import random
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch import Tensor, nn
import torch.nn.functional as F

from kbr.callbacks import is_logging_step
from kbr.config import ConfigurationError
from kbr.geometry import invert_pose, sigmoid_to_depth, warp_supports
from kbr.losses import identity_photometric_loss, reconstruction_loss, smoothness_loss, stacked_photometric_loss
from kbr.profiling import region

log = logging.getLogger(__name__)


def parameter_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: no weight decay on biases and normalisation weights (1-D parameters)."""
    decay, no_decay = [], []
    for p in model.parameters():
        if p.requires_grad:
            (no_decay if p.ndim <= 1 else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def lr_factor(t: int, warmup: int = 4, warmup_start: float = 0.1, step_size: int = 40, gamma: float = 0.1) -> float:
    """The official schedule as a factor of the base lr at interval ``t`` (epoch or step): a linear
    warm-up from ``warmup_start`` reaching 1 at ``t = warmup``, times ``gamma`` every ``step_size``
    intervals (LinearLR chained with StepLR)."""
    f = warmup_start + (1 - warmup_start) * min(t, warmup) / warmup if warmup > 0 else 1.0
    return f * gamma ** (t // step_size) if step_size > 0 else f


class KBRModule(L.LightningModule):
    def __init__(self, depth_net: nn.Module, pose_net: nn.Module, fwd_pose: bool = False, min_depth: float = 0.1,
                 max_depth: float = 100.0, ssim_weight: float = 0.85, smooth_weight: float = 1e-3,
                 use_min: bool = True, automask: bool = True, mask_out_of_view: bool = False,
                 lr: float = 1e-4, weight_decay: float = 1e-3,
                 scheduler: dict | None = None, log_images_every_n_steps: int = 200,
                 viz_dir: str | None = None, channels_last: bool = False, convention: str = "official",
                 K_frozen_steps: int = 0, compile: bool = False, compile_backend: str = "inductor"):
        super().__init__()
        self.save_hyperparameters(ignore=["depth_net", "pose_net"])
        self.depth_net, self.pose_net = depth_net, pose_net
        if channels_last:  # faster convolutions on CPU (oneDNN) and on tensor cores
            self.depth_net.to(memory_format=torch.channels_last)
            self.pose_net.to(memory_format=torch.channels_last)
        self._photometric = stacked_photometric_loss
        if compile:
            # In place (nn.Module.compile): the state-dict keys stay the eager networks' (no
            # "_orig_mod."), so checkpoints load either way. The photometric loss (SSIM, L1) is the
            # loss's heavy part; view synthesis stays eager (grid_sample and the K inverse).
            self.depth_net.compile(backend=compile_backend)
            self.pose_net.compile(backend=compile_backend)
            self._photometric = torch.compile(stacked_photometric_loss, backend=compile_backend)
        self.viz_dir = Path(viz_dir) if viz_dir else None
        self._rng_to_restore: dict | None = None
        self._dataset_K_known = True   # False: some training sequence has no K (NaN), see setup()

    @property
    def learn_K(self) -> bool:
        return bool(getattr(self.pose_net, "learn_K", False))

    def setup(self, stage: str) -> None:
        """Before the first step (the datamodule has built its datasets): a pose network without the
        intrinsics heads warps with the dataset's K, which sequences built with ``kbr-slowtv build
        --intrinsics learned`` do not have (NaN): refuse with one line rather than train on NaN."""
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        ds = getattr(dm, "train_set", None)
        unknown = [(getattr(d, "root", d), seq) for d in getattr(ds, "datasets", [ds])
                   for seq in (d.unknown_intrinsics() if hasattr(d, "unknown_intrinsics") else [])]
        self._dataset_K_known = not unknown
        if unknown and not self.learn_K:
            root, seq = unknown[0]
            raise ConfigurationError(
                f"the dataset intrinsics of {len(unknown)} training sequence(s) are unknown (e.g. '{Path(root) / seq}', "
                f"built with kbr-slowtv build --intrinsics learned) but the pose network does not learn K "
                f"(method.learn_K=false): train with method.learn_K=true, or build the dataset with --intrinsics colmap")

    # --- checkpoint state ----------------------------------------------------------------------
    @staticmethod
    def rng_state() -> dict:
        return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}

    @staticmethod
    def set_rng_state(st: dict) -> None:
        torch.set_rng_state(st["torch"])
        np.random.set_state(st["numpy"])
        random.setstate(st["python"])
        cuda = st.get("cuda")
        if cuda is not None and torch.cuda.is_available():
            # A checkpoint of a 4-GPU process resumed where fewer (or more) GPUs are visible: restore
            # the streams of the devices both have (torch's set_rng_state_all would raise IndexError).
            n = torch.cuda.device_count()
            if len(cuda) != n:
                log.warning("the checkpoint holds CUDA RNG states of %d device(s), this process sees %d: "
                            "restoring the first %d", len(cuda), n, min(len(cuda), n))
            for i, state in enumerate(cuda[:n]):
                torch.cuda.set_rng_state(state, i)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        # The resolved training config travels with the weights: kbr-eval rebuilds the nets from it.
        if getattr(self, "kbr_config", None):
            checkpoint["kbr_config"] = self.kbr_config
        # Everything random in this process (automask noise, ...): a resumed run continues the
        # same streams. Batches carry their own seeds (kbr.data.sampler).
        checkpoint["kbr_rng"] = self.rng_state()

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self._rng_to_restore = checkpoint.get("kbr_rng")

    def on_train_batch_start(self, batch, batch_idx: int) -> None:
        # Restored as late as possible, so that nothing between loading and the first step draws.
        if self._rng_to_restore is not None:
            st, self._rng_to_restore = self._rng_to_restore, None
            self.set_rng_state(st)

    # Validation draws (automask noise) must not shift the training streams: whether a resumed run
    # repeats an epoch's validation or not, the next training step sees the same state.
    def on_validation_epoch_start(self) -> None:
        self._rng_before_val = self.rng_state()

    def on_validation_epoch_end(self) -> None:
        if getattr(self, "_rng_before_val", None) is not None:
            self.set_rng_state(self._rng_before_val)
            self._rng_before_val = None

    # --- the method ----------------------------------------------------------------------------
    def predict_poses(self, target: Tensor, supports: Tensor, offsets: Tensor) -> tuple[Tensor, Tensor | None]:
        """Target->support transforms (N, B, 4, 4) for supports (B, N, 3, H, W), all pairs in one
        pose-network call, and the learned K of the first pair (the official choice).

        With ``fwd_pose`` the pairs of backward supports are fed in forward order, (support, target),
        and their prediction inverted (the automotive convention).
        """
        b, n = supports.shape[:2]
        # Reading the offsets is a device->host sync: only the forward-pose ablation needs them.
        flip = [bool((offsets[:, j] < 0).all()) for j in range(n)] if self.hparams.fwd_pose else [False] * n
        first = torch.cat([supports[:, j] if flip[j] else target for j in range(n)])
        second = torch.cat([target if flip[j] else supports[:, j] for j in range(n)])
        T, K = self.pose_net(first, second)
        T = T.unflatten(0, (n, b))
        T = torch.stack([invert_pose(T[j]) if flip[j] else T[j] for j in range(n)])
        return T, (K[:b] if K is not None else None)

    def forward_losses(self, batch: dict) -> tuple[Tensor, dict]:
        imgs, imgs_aug, offsets = batch["imgs"], batch["imgs_aug"], batch["offsets"]
        hp = self.hparams
        target, supports = imgs[:, 0], imgs[:, 1:].transpose(0, 1)            # (B, 3, H, W), (N, B, 3, H, W)
        with region("depth_net"):
            disps = self.depth_net(imgs_aug[:, 0])
        with region("pose_net"):
            T, K_pred = self.predict_poses(imgs_aug[:, 0], imgs_aug[:, 1:], offsets)
        if K_pred is not None and self.training and self.global_step < hp.K_frozen_steps:
            # The learned-K heads wait: while depth and pose are still random their gradient drags the
            # focal short (the demo: fx/W 0.70 -> 0.44 within 50 steps); the warp uses their output.
            K_pred = K_pred.detach()
        K = K_pred if K_pred is not None else batch["K"]
        n, b, _, h, w = supports.shape
        scales = sorted(disps)
        with region("view_synthesis"):
            # Every scale's disparity upsampled to the input size: all scales and supports in one warp.
            disp_up = torch.stack([F.interpolate(disps[k], size=(h, w), mode="bilinear", align_corners=False)
                                   for k in scales])                                  # (S, B, 1, H, W)
            depth = sigmoid_to_depth(disp_up, hp.min_depth, hp.max_depth)
            if hp.mask_out_of_view:                                                  # (S, N, B, 3, H, W)
                warped, valid = warp_supports(supports, depth, K, T, hp.convention, return_valid=True)
            else:
                warped, valid = warp_supports(supports, depth, K, T, hp.convention), None
        identity = None
        if hp.automask:  # the unwarped supports do not depend on the scale: compute once
            identity = identity_photometric_loss(target, supports, hp.ssim_weight, hp.use_min, self._photometric)
        photo, maps = reconstruction_loss(target, warped, None, hp.ssim_weight, hp.use_min, hp.automask,
                                          identity_loss=identity, valid=valid, photometric=self._photometric)
        with region("smoothness"):
            smooth = torch.stack([smoothness_loss(disps[k], target) / 2 ** k for k in scales]).mean()
        total = photo + hp.smooth_weight * smooth
        mask = maps["automask"][0]
        out = {"loss/photo": photo.detach(), "loss/smooth": smooth.detach(), "automask": mask.mean(),
               "disp": disps[scales[0]].detach(), "mask": mask, "K": K.detach()}
        return total, out

    def training_step(self, batch: dict, batch_idx: int):
        loss, out = self.forward_losses(batch)
        # Every rank takes the same branch (DDP's gradient all-reduce needs all of them): each
        # backpropagates a zero that touches every parameter (never the non-finite graph: CPU
        # grid_sample's backward crashes on NaN coordinates), the update is skipped on every rank
        # (optimizer_step) and training stops. The flag is summed over the ranks on the device and read
        # once: one host synchronisation per step, with or without DDP.
        bad_here = (~torch.isfinite(loss.detach())).float()
        bad = bool(self.trainer.strategy.reduce(bad_here, reduce_op="sum") > 0)
        if bad:
            log.error("Non-finite loss (%s on this rank) at step %d: stopping all ranks; the weights of the "
                      "last good step are kept.", float(loss.detach()), self.global_step)
            self._skip_update = True
            self.trainer.should_stop = True
            return torch.stack([(p * 0).sum() for p in self.parameters() if p.requires_grad]).sum()
        bs = batch["imgs"].shape[0]
        self.log("train/loss", loss, prog_bar=True, batch_size=bs)
        self.log_dict({f"train/{k}": v for k, v in out.items() if k.startswith("loss/") or k == "automask"},
                      batch_size=bs)
        # All redraws (a support past a sequence's end is routine, as in the official loaders), and those
        # for a damaged file or chunk, which the loader also names once each.
        self.log("train/redraws", batch["redraws"].float().sum(), reduce_fx="sum", batch_size=bs)
        if "redraws_damaged" in batch:
            self.log("train/redraws_damaged", batch["redraws_damaged"].float().sum(), reduce_fx="sum", batch_size=bs)
        h, w = batch["imgs"].shape[-2:]
        if not self.learn_K:   # the fixed K it trains with, normalised (kbr-report draws it beside the learned ones)
            Kd = batch["K"]
            self.log_dict({"K_data/fx": Kd[:, 0, 0].mean() / w, "K_data/fy": Kd[:, 1, 1].mean() / h,
                           "K_data/cx": Kd[:, 0, 2].mean() / w, "K_data/cy": Kd[:, 1, 2].mean() / h}, batch_size=bs)
        else:
            K = out["K"]
            self.log_dict({"K/fx": K[:, 0, 0].mean() / w, "K/fy": K[:, 1, 1].mean() / h,
                           "K/cx": K[:, 0, 2].mean() / w, "K/cy": K[:, 1, 2].mean() / h}, batch_size=bs)
            # The dataset K is only a reference here (never used when learning K); unknown (NaN) for
            # sequences built with --intrinsics learned.
            if self._dataset_K_known:
                rel = (K[:, 0, 0] / batch["K"][:, 0, 0] - 1).abs().mean()
                self.log("K/fx_rel_err", rel, prog_bar=True, batch_size=bs)
        if is_logging_step(self.trainer):
            # A Python float becomes a device tensor in self.log: a blocking copy, so only when logged.
            self.log("lr", self.optimizers().param_groups[0]["lr"], batch_size=bs)
        every = self.hparams.log_images_every_n_steps
        if every and self.global_step % every == 0 and self.global_rank == 0:
            self.log_panel(batch["imgs"][:, 0], out["disp"], out["mask"])
        return loss

    def optimizer_step(self, epoch, batch_idx, optimizer, optimizer_closure=None):
        result = optimizer_closure() if optimizer_closure is not None else None
        if getattr(self, "_skip_update", False):
            self._skip_update = False
            optimizer.zero_grad(set_to_none=True)
            return None
        return optimizer.step(closure=lambda: result)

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
        groups = parameter_groups(self, hp.weight_decay)
        # The fused kernel: a third of the time of the default (foreach) step on CPU (P1: 23 against
        # 70 ms), parameters equal to 3e-8 after 8 steps. It exists for CPU and CUDA tensors only.
        fused = all(p.device.type in ("cpu", "cuda") for p in self.parameters())
        opt = torch.optim.AdamW(groups, lr=hp.lr, fused=fused or None)
        sch = dict(hp.scheduler or {})
        interval = sch.pop("interval", "epoch")
        if interval not in ("epoch", "step"):
            raise ValueError(f"model.scheduler.interval must be 'epoch' or 'step', got '{interval}'")
        unknown = set(sch) - {"warmup", "warmup_start", "step_size", "gamma"}
        if unknown:
            raise KeyError(f"unknown model.scheduler keys {sorted(unknown)} "
                           "(expected interval, warmup, warmup_start, step_size, gamma)")
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda t: lr_factor(t, **sch))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": interval}}
