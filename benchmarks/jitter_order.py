#!/usr/bin/env python
"""Colour jitter before or after AR-Aug: the network's input and the loss, side by side.

    python benchmarks/jitter_order.py [--batches 8] [--loss-batches 3] [--json] [--out F] [--quick]

The official loader jitters the 720p frames and AR-Aug then crops and resizes them; kbr jitters after
the resize, at the network size (``PhotometricAug.jitter_after_ar_aug``, 4-5x fewer pixels). Every
step of the jitter is a per-pixel colour map, so the two orders differ only where the bilinear resize
mixes neighbouring pixels of different colour and the map is not linear (the clamp to [0, 1], hue and
saturation). This script measures how much, with the real ``SlowTVDataset`` on the 720p JPEG fixture
of ``benchmarks/data_loading.py`` (rendered texture, ``kbr_mix`` settings, AR-Aug p = 0.7), on the same
keys (same supports, flip, AR draw and jitter seed), the jitter on every sample:

- ``pixels``: |official order - kbr order| of the jittered network input, in grey levels (0-255):
  mean, 99th percentile, max. For scale: 8-bit rounding alone is 0.25 grey levels on average, and
  ``interpolation_ref`` is the mean difference between two valid resizings of the same clean frames
  (bilinear as the official code vs. antialiased bilinear).
- ``distribution``: the 1-Wasserstein distance between the pooled per-channel histograms of the two
  orders' inputs (grey levels), and as the noise reference the same distance between the official
  order on two independent sets of keys of the same size (``sampling_ref``).
- ``loss``: the KBR training loss (``KBRModule.forward_losses``, ResNet-18 depth and pose networks at
  random init, seed 0, learned K) on ``--loss-batches`` fixed batches of 4 with either order's input:
  the relative difference, against the spread of the loss over 4 other jitter draws of the same
  batch (``jitter_draw_ref``: their standard deviation relative to the mean).

The jitter order is the default only while ``distribution`` is within ``sampling_ref`` and ``loss``
within ``jitter_draw_ref``; the last measurement is in docs/notes/2026-12-21-jitter-order.md.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

from bench_io import emit
from data_loading import BATCH_SIZE, build_dataset, build_sampler, ensure_fixture

ROOT = Path(__file__).resolve().parent.parent


def keys_of(ds, n_batches: int, seed: int) -> list[list]:
    return [list(b) for b in build_sampler(ds, n_batches, seed=seed)]


def histograms(imgs: list) -> np.ndarray:
    """(3, 256) pooled per-channel histograms of [0, 1] images (3, H, W), normalised."""
    h = np.zeros((3, 256))
    for x in imgs:
        q = np.clip((x.numpy() * 255).round(), 0, 255).astype(np.int64)
        for c in range(3):
            h[c] += np.bincount(q[c].ravel(), minlength=256)
    return h / h.sum(1, keepdims=True)


def wasserstein(h0: np.ndarray, h1: np.ndarray) -> float:
    """Mean over channels of the 1-Wasserstein distance of two 256-bin histograms, in grey levels."""
    return float(np.abs(np.cumsum(h0, 1) - np.cumsum(h1, 1)).sum(1).mean())


def load_all(ds, batches: list[list]) -> list[dict]:
    return [[ds[k] for k in b] for b in batches]


def loss_model(encoder: str = "resnet18"):
    import torch

    from kbr.module import KBRModule
    from kbr.nets import DepthNet, PoseNet

    torch.manual_seed(0)
    return KBRModule(DepthNet(encoder, pretrained=False), PoseNet(encoder, pretrained=False, learn_K=True),
                     lr=1e-4, weight_decay=1e-3, scheduler={"warmup": 0, "step_size": 0}, log_images_every_n_steps=0)


def batch_of(items: list[dict], aug=None) -> dict:
    import torch

    b = {k: torch.stack([it[k] for it in items]) for k in ("imgs", "imgs_aug", "K", "offsets")}
    if aug is not None:
        b["imgs_aug"] = aug
    return b


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batches", type=int, default=8, help="batches of 4 for the pixel and distribution statistics")
    p.add_argument("--loss-batches", type=int, default=3, help="batches for the loss comparison")
    p.add_argument("--texture", choices=("render", "noise"), default="render")
    p.add_argument("--cache-dir", type=Path, default=Path(tempfile.gettempdir()) / "kbr_bench_data_loading",
                   help="fixture frames, shared with benchmarks/data_loading.py")
    p.add_argument("--quick", action="store_true",
                   help="2 batches, 1 loss batch, noise texture, ResNet-10t: a smoke test, not the measurement")
    p.add_argument("--json", action="store_true")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    if args.quick:
        args.batches, args.loss_batches, args.texture = 2, 1, "noise"
    import torch
    import torch.nn.functional as F

    root = ensure_fixture(args.cache_dir, "slow_tv", args.texture)
    official, ours = (build_dataset("slowtv_jpg", root, jitter_after_ar_aug=late) for late in (False, True))
    for ds in (official, ours):
        ds.augment.p_jitter = 1.0
    batches = keys_of(ours, args.batches, seed=7)
    a, b = load_all(official, batches), load_all(ours, batches)
    diffs, interp, shapes = [], [], set()
    for ba, bb in zip(a, b):
        for ia, ib in zip(ba, bb):
            if not torch.equal(ia["imgs"], ib["imgs"]) or not torch.equal(ia["K"], ib["K"]):
                raise AssertionError("the two orders changed the clean frames or K: the draws differ")
            diffs.append((ia["imgs_aug"] - ib["imgs_aug"]).abs().flatten() * 255)
            shapes.add(tuple(ia["imgs"].shape[-2:]))
    d = torch.cat(diffs)
    # Two valid resizings of the same clean 720p frames, for scale.
    for k in [k for bt in batches for k in bt][:8]:
        i, _, ar = k
        if ar is None:
            continue
        full = official.load(i, np.random.default_rng(k[1]), None)   # the same draws, not resized
        x = full["imgs"]
        if ar.crop is not None:   # AR-Aug's own crop, without its resize
            x, _ = official.ar_aug.apply(x, full["K"], type(ar)(ar.crop, ar.crop))
        r0 = F.interpolate(x, size=ar.out_shape, mode="bilinear", align_corners=False)
        r1 = F.interpolate(x, size=ar.out_shape, mode="bilinear", align_corners=False, antialias=True)
        interp.append(float((r0 - r1).abs().mean() * 255))
    pixels = {"mean": float(d.mean()), "p99": float(np.quantile(d.numpy(), 0.99)),
              "max": float(d.max()), "interpolation_ref": statistics.mean(interp) if interp else None,
              "rounding_ref": 0.25, "samples": len(diffs), "shapes": sorted(shapes)}
    other = load_all(official, keys_of(official, args.batches, seed=8))
    flat = lambda bs: [it["imgs_aug"][j] for bt in bs for it in bt for j in range(it["imgs_aug"].shape[0])]
    distribution = {"w1_orders": wasserstein(histograms(flat(a)), histograms(flat(b))),
                    "sampling_ref": wasserstein(histograms(flat(a)), histograms(flat(other)))}

    model = loss_model("resnet10t" if args.quick else "resnet18")
    rel, spread = [], []
    with torch.no_grad():
        for ba, bb in zip(a[:args.loss_batches], b[:args.loss_batches]):
            la = float(model.forward_losses(batch_of(ba))[0])
            lb = float(model.forward_losses(batch_of(bb))[0])
            clean = torch.stack([it["imgs"] for it in bb])
            draws = [float(model.forward_losses(batch_of(bb, torch.stack(
                [ours.augment.jiggle(c, 1000 + s) for c in clean])))[0]) for s in range(4)]
            rel.append(abs(la - lb) / la)
            spread.append(statistics.stdev(draws) / statistics.mean(draws))
    loss = {"rel_diff_orders": statistics.mean(rel), "jitter_draw_ref": statistics.mean(spread),
            "batches": len(rel), "batch_size": BATCH_SIZE}
    result = {"pixels": pixels, "distribution": distribution, "loss": loss,
              "within_noise": bool(distribution["w1_orders"] <= distribution["sampling_ref"]
                                   and loss["rel_diff_orders"] <= loss["jitter_draw_ref"])}
    print(f"pixels (grey levels): mean {pixels['mean']:.3f}, p99 {pixels['p99']:.2f}, max {pixels['max']:.1f} "
          f"(two resizings differ by {pixels['interpolation_ref'] or float('nan'):.2f} on average)")
    print(f"distribution W1: orders {distribution['w1_orders']:.3f} vs sampling {distribution['sampling_ref']:.3f}")
    print(f"loss: orders differ by {loss['rel_diff_orders']:.2e} (relative) vs {loss['jitter_draw_ref']:.2e} "
          f"between jitter draws; within noise: {result['within_noise']}")
    emit(result, args.json, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
