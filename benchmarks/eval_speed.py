"""Evaluation speed: point-cloud metrics on one dense 376x1242 image (one core), the full
SYNS-Patches protocol (every group twice, the second time on edges, + iBims edge metrics) on one
such image, and kbr-eval on 100 such images with all cores.

    python benchmarks/eval_speed.py [--images 100]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def synthetic_pair(rng, h=376, w=1242):
    v = np.arange(h)[:, None].repeat(w, 1)
    gt = np.where(v > h * 0.45, 1.6 * 720 / np.maximum(v - h * 0.45, 1), 80.0).clip(1, 80)
    gt = gt * rng.uniform(0.9, 1.1, (h, w))
    pred_disp = 1 / (gt * rng.uniform(0.9, 1.1, (h, w)))
    return pred_disp, gt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=100)
    args = ap.parse_args()
    from kbr.cli.evaluate import main as eval_main
    from kbr.eval.evaluate import evaluate_image

    rng = np.random.default_rng(0)
    K = np.array([[720.0, 0, 620, 0], [0, 720, 187, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    pred, gt = synthetic_pair(rng)
    evaluate_image(pred, gt, "lsqr", metrics=("pointcloud",), K=K)
    times = []
    for _ in range(5):
        t = time.perf_counter()
        evaluate_image(pred, gt, "lsqr", metrics=("pointcloud",), K=K)
        times.append(time.perf_counter() - t)
    n_pts = int((gt > 0).sum())
    print(f"pointcloud metrics, dense 376x1242 ({n_pts} points), one core: "
          f"median {np.median(times):.3f}s, min {min(times):.3f}s per image")

    edge = np.zeros(gt.shape, bool)   # ~4 % boundary pixels, about SYNS-Patches' density
    edge[:, ::30] = True
    edge[::60, :] = True
    times = []
    for _ in range(3):
        t = time.perf_counter()
        evaluate_image(pred, gt, "lsqr", metrics=("eigen", "benchmark", "pointcloud", "ibims"), K=K, edge=edge)
        times.append(time.perf_counter() - t)
    print(f"SYNS protocol (all groups + -Edges pass + ibims, {int(edge.sum())} edge px), one core: "
          f"median {np.median(times):.3f}s per image")

    with tempfile.TemporaryDirectory() as d:
        preds, gts = zip(*(synthetic_pair(rng) for _ in range(args.images)))
        np.savez(Path(d) / "p.npz", pred=np.stack(preds)[:, ::2, ::2].astype(np.float32))
        np.savez(Path(d) / "t.npz", depth=np.stack(gts).astype(np.float32), K=np.tile(K, (args.images, 1, 1)))
        for workers in (1, os.cpu_count()):
            t = time.perf_counter()
            eval_main(["--preds", f"{d}/p.npz", "--targets", f"{d}/t.npz", "--metrics", "eigen,benchmark,pointcloud",
                       "--workers", str(workers), "--out", f"{d}/r.yaml"])
            print(f"kbr-eval, {args.images} images, eigen+benchmark+pointcloud, {workers} workers: "
                  f"{time.perf_counter() - t:.1f}s")


if __name__ == "__main__":
    main()
