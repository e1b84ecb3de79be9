#!/usr/bin/env python
"""Evaluation speed: the metric groups per image on one core, and ``kbr-eval`` end to end.

    python benchmarks/eval_speed.py [--images 100] [--repeats 5] [--shape 376 1242] [--json] [--quick]

1. Per image, one core (a subprocess pinned to one CPU, one BLAS/OpenMP/torch thread), lsqr alignment,
   on a dense ``--shape`` case (default 376x1242, KITTI's size, every pixel valid: the worst case of the
   point clouds), prediction at the ground truth's size: ``evaluate_image`` with

       align only        no metric group: upsample, mask, lsqr fit (every row below includes it)
       eigen             AbsRel, SqRel, RMSE, LogRMSE, delta
       benchmark         MAE, InvMAE, InvRMSE, LogMAE, LogSI, delta_.05/.1
       pointcloud        Chamfer, F-Score, IoU at 5/10/20 cm (exact nearest neighbours, every 2nd point)
       ibims (edges)     the -Edges pass alone: alignment on the edge pixels + DirAcc, Dir (-/+), EdgeAcc,
                         EdgeComp (about 4 % edge pixels, SYNS-Patches' density)
       kitti protocol    eigen + benchmark + pointcloud (what kbr-eval runs for KITTI, Mannequin, DDAD...)
       SYNS protocol     eigen + benchmark + pointcloud + ibims: every group twice, the second time on the
                         edge pixels, + the iBims edge metrics (syns_val / syns_test)

   reported as median and min seconds per image over ``--repeats`` runs after one warm-up, and images/s
   (1 / median).
2. ``kbr-eval-arrays --preds P.npz --targets T.npz --metrics eigen,benchmark,pointcloud`` (in this
   process, its output silenced) on ``--images`` such images (predictions stored at half size, as the
   networks predict them, upsampled by kbr-eval), with 1 worker and with all CPUs this job may use:
   wall time (npz reading and the process pool's start included) and images/s.

``--quick``: a smoke test at a quarter of the size (94x311), 1 repeat, 4 images: not representative.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_io import emit, print_worker_result, run_worker

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

FULL = ("eigen", "benchmark", "pointcloud", "ibims")
GROUPS = {
    "align only": (),
    "eigen": ("eigen",),
    "benchmark": ("benchmark",),
    "pointcloud": ("pointcloud",),
    "ibims (edges)": ("ibims",),
    "kitti protocol": ("eigen", "benchmark", "pointcloud"),
    "SYNS protocol": FULL,
}
E2E_METRICS = "eigen,benchmark,pointcloud"
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


def synthetic_pair(rng: np.random.Generator, h: int = 376, w: int = 1242) -> tuple[np.ndarray, np.ndarray]:
    """A dense road-like depth map (ground plane below the horizon, 80 m above) with 10 % noise, and a
    disparity prediction with another 10 % noise."""
    v = np.arange(h)[:, None].repeat(w, 1)
    gt = np.where(v > h * 0.45, 1.6 * 720 / np.maximum(v - h * 0.45, 1), 80.0).clip(1, 80)
    gt = gt * rng.uniform(0.9, 1.1, (h, w))
    pred_disp = 1 / (gt * rng.uniform(0.9, 1.1, (h, w)))
    return pred_disp, gt


def intrinsics(h: int, w: int) -> np.ndarray:
    """KITTI-like 4x4 K for an (h, w) map (f = 720 px at 376x1242)."""
    f = 720.0 * w / 1242
    return np.array([[f, 0, w / 2, 0], [0, f, h / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def edge_grid(shape: tuple[int, int]) -> np.ndarray:
    """Boundary pixels every 30 columns and 60 rows: about 4 % of the image, SYNS-Patches' density."""
    edge = np.zeros(shape, bool)
    edge[:, ::30] = True
    edge[::60, :] = True
    return edge


def pin_one_core() -> int:
    """Pin this process to one CPU it may use; returns that CPU."""
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return cpu


def time_groups(shape: tuple[int, int], repeats: int) -> dict:
    """Seconds per image of each metric group (this process: expected to run pinned)."""
    import torch

    from kbr.eval.evaluate import evaluate_image

    torch.set_num_threads(1)
    pred, gt = synthetic_pair(np.random.default_rng(0), *shape)
    K, edge = intrinsics(*shape), edge_grid(shape)
    out = {}
    for name, metrics in GROUPS.items():
        kw = dict(metrics=metrics, K=K, edge=edge if "ibims" in metrics else None)
        evaluate_image(pred, gt, "lsqr", **kw)     # warm-up (lazy imports, allocator)
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            evaluate_image(pred, gt, "lsqr", **kw)
            times.append(time.perf_counter() - t)
        med = statistics.median(times)
        out[name] = {"metrics": list(metrics), "s_median": med, "s_min": min(times), "images_per_s": 1 / med,
                     "repeats": repeats}
    return {"shape": list(shape), "valid_points": int((gt > 0).sum()), "edge_pixels": int(edge.sum()),
            "groups": out}


def run_groups_subprocess(shape: tuple[int, int], repeats: int) -> dict:
    """``time_groups`` in a child pinned to one CPU with one thread everywhere."""
    env = {**os.environ, **{k: "1" for k in THREAD_ENV}}
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--shape", *map(str, shape),
           "--repeats", str(repeats)]
    rc, result = run_worker(cmd, env=env, cwd=ROOT)
    if result is None:
        raise RuntimeError(f"eval_speed: the one-core worker failed (exit {rc})")
    return result


def time_kbr_eval(shape: tuple[int, int], n_images: int, workers: list[int]) -> list[dict]:
    """kbr-eval-arrays wall time on n_images images, per worker count."""
    from kbr.cli.evaluate_arrays import main as eval_main

    rng = np.random.default_rng(1)
    out = []
    with tempfile.TemporaryDirectory() as d:
        h, w = shape
        pred = np.empty((n_images, (h + 1) // 2, (w + 1) // 2), np.float32)
        depth = np.empty((n_images, h, w), np.float32)
        for i in range(n_images):
            p, depth[i] = synthetic_pair(rng, h, w)
            pred[i] = p[::2, ::2]
        # Uncompressed: kbr-eval memory-maps them, as it does exported targets.
        np.savez(Path(d) / "p.npz", pred=pred)
        np.savez(Path(d) / "t.npz", depth=depth, K=np.tile(intrinsics(h, w), (n_images, 1, 1)))
        del pred, depth
        for w in workers:
            argv = ["--preds", f"{d}/p.npz", "--targets", f"{d}/t.npz", "--metrics", E2E_METRICS,
                    "--workers", str(w), "--out", f"{d}/r.yaml"]
            with open(os.devnull, "w") as null, contextlib.redirect_stdout(null), contextlib.redirect_stderr(null):
                t = time.perf_counter()
                rc = eval_main(argv)
                dt = time.perf_counter() - t
            if rc != 0:
                raise RuntimeError(f"kbr-eval {' '.join(argv)} exited {rc}")
            out.append({"workers": w, "images": n_images, "metrics": E2E_METRICS, "seconds": dt,
                        "images_per_s": n_images / dt})
    return out


def print_tables(res: dict) -> None:
    g = res["per_image"]
    print(f"metric groups per image, one core, dense {g['shape'][0]}x{g['shape'][1]} ({g['valid_points']} points, "
          f"{g['edge_pixels']} edge px), lsqr:")
    print(f"{'group':<16} {'median s':>9} {'min s':>8} {'images/s':>9}")
    for name, r in g["groups"].items():
        print(f"{name:<16} {r['s_median']:9.4f} {r['s_min']:8.4f} {r['images_per_s']:9.2f}")
    print()
    print(f"kbr-eval arrays mode, {E2E_METRICS}:")
    print(f"{'workers':>7} {'images':>7} {'seconds':>8} {'images/s':>9}")
    for r in res["kbr_eval"]:
        print(f"{r['workers']:7d} {r['images']:7d} {r['seconds']:8.2f} {r['images_per_s']:9.2f}")


def main(argv: list[str] | None = None) -> int:
    from kbr.io import available_cpus

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--images", type=int, default=100, help="images for the kbr-eval runs (default: 100)")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per metric group, after a warm-up (default: 5)")
    p.add_argument("--shape", type=int, nargs=2, default=(376, 1242), metavar=("H", "W"),
                   help="ground-truth size (default: 376 1242)")
    p.add_argument("--workers", type=int, nargs="+", default=None,
                   help=f"kbr-eval worker counts (default: 1 and all CPUs this job may use, here {available_cpus()})")
    p.add_argument("--quick", action="store_true", help="smoke test: 94x311, 1 repeat, 4 images (default: off)")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object after the tables")
    p.add_argument("--out", type=Path, help="also write the JSON to this file (default: none)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.quick:
        args.shape, args.repeats, args.images = (94, 311), 1, 4
    shape = tuple(args.shape)
    if args.worker:
        cpu = pin_one_core()
        print_worker_result({**time_groups(shape, args.repeats), "cpu": cpu})
        return 0
    if args.images < 1 or args.repeats < 1 or min(shape) < 16:
        p.error("--images and --repeats must be >= 1 and --shape sides >= 16")
    workers = args.workers or sorted({1, available_cpus()})
    res = {"config": {"shape": list(shape), "images": args.images, "repeats": args.repeats, "cpus": available_cpus(),
                      "load_average": list(os.getloadavg())},
           "per_image": run_groups_subprocess(shape, args.repeats),
           "kbr_eval": time_kbr_eval(shape, args.images, workers)}
    print_tables(res)
    emit(res, args.json, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
