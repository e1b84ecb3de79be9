"""`kbr-eval`: metrics of exported predictions against exported targets.

    kbr-eval --preds PRED.npz --targets TARGETS.npz --align {lsqr,median,<float>}
             [--min-depth 0.001] [--max-depth 100] [--metrics eigen,benchmark,pointcloud]
             [--crop garg|nyud] [--out FILE.yaml] [--workers N]

PRED.npz holds ``pred`` (N, h, w) scaleless disparities; TARGETS.npz holds ``depth`` (N, H, W,
0 = invalid) and ``K`` (N, 4, 4). The mean metrics are written as a flat YAML with the published
key names.
"""
from __future__ import annotations

import argparse
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from kbr.eval.evaluate import DENSE_GROUPS, METRIC_GROUPS, evaluate_image, mean_metrics, write_results


def parse_align(s: str) -> str | float:
    if s in ("lsqr", "median"):
        return s
    try:
        return float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--align must be lsqr, median or a float scale, got '{s}'") from None


def load_npz(path: str, keys: list[str], optional: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"'{p}' does not exist")
    with np.load(p, allow_pickle=False) as f:
        missing = [k for k in keys if k not in f.files]
        if missing:
            raise KeyError(f"'{p}' has no key(s) {missing} (it has {f.files})")
        return {k: f[k] for k in list(keys) + [k for k in optional if k in f.files]}


def _worker(args):
    i, pred, depth, K, align, lo, hi, metrics, crop = args
    return i, evaluate_image(pred, depth, align, lo, hi, metrics, K=K, crop=crop)


def evaluate_arrays(pred: np.ndarray, depth: np.ndarray, K: np.ndarray | None, align, min_depth: float,
                    max_depth: float, metrics: list[str], crop: str | None = None, workers: int | None = None,
                    progress: bool = True, names: tuple[str, str] = ("preds", "targets")) -> dict[str, float]:
    if pred.ndim != 3 or depth.ndim != 3:
        raise ValueError(f"'{names[0]}' pred must be (N, h, w) and '{names[1]}' depth (N, H, W); "
                         f"got {pred.shape} and {depth.shape}")
    if len(pred) != len(depth):
        raise ValueError(f"count mismatch: {len(pred)} predictions in '{names[0]}' vs {len(depth)} targets in '{names[1]}'")
    bad = np.flatnonzero(~np.isfinite(pred).reshape(len(pred), -1).all(1))
    if len(bad):
        raise ValueError(f"'{names[0]}': pred has NaN/inf values in {len(bad)} images, e.g. index {bad[:5].tolist()}")
    if any(m in DENSE_GROUPS for m in metrics):
        if K is None:
            raise KeyError(f"'{names[1]}' has no 'K': the pointcloud metrics need the ground-truth intrinsics")
        if len(K) != len(depth) or K.shape[-2:] not in ((3, 3), (4, 4)):
            raise ValueError(f"'{names[1]}': K must be (N, 4, 4) with N = {len(depth)}, got {K.shape}")
    unknown = [m for m in metrics if m not in METRIC_GROUPS and m not in DENSE_GROUPS]
    if unknown:
        raise KeyError(f"unknown metric group(s) {unknown} (available: {sorted(METRIC_GROUPS) + sorted(DENSE_GROUPS)})")
    jobs = [(i, pred[i], depth[i], None if K is None else K[i], align, min_depth, max_depth, metrics, crop)
            for i in range(len(pred))]
    workers = workers or os.cpu_count() or 1
    from tqdm import tqdm

    results = [None] * len(jobs)
    bar = tqdm(total=len(jobs), desc="kbr-eval", disable=not progress)
    if workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(workers) as ex:
            for i, r in ex.map(_worker, jobs, chunksize=max(1, len(jobs) // (8 * workers))):
                results[i] = r
                bar.update()
    else:
        for j in jobs:
            i, r = _worker(j)
            results[i] = r
            bar.update()
    bar.close()
    return mean_metrics(results)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kbr-eval", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preds", required=True)
    p.add_argument("--targets", required=True)
    p.add_argument("--align", type=parse_align, default="lsqr")
    p.add_argument("--min-depth", type=float, default=1e-3)
    p.add_argument("--max-depth", type=float, default=100.0)
    p.add_argument("--metrics", default="eigen,benchmark")
    p.add_argument("--crop", choices=["garg", "nyud"], default=None)
    p.add_argument("--out")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        preds = load_npz(args.preds, ["pred"])
        targets = load_npz(args.targets, ["depth"], optional=("K",))
        metrics = [m.strip() for m in args.metrics.split(",") if m.strip()]
        res = evaluate_arrays(preds["pred"], targets["depth"], targets.get("K"), args.align, args.min_depth,
                              args.max_depth, metrics, args.crop, args.workers, names=(args.preds, args.targets))
    except (FileNotFoundError, KeyError, ValueError) as e:
        print(f"kbr-eval: error: {e.args[0] if e.args else e}", file=sys.stderr)
        return 2
    width = max(map(len, res))
    for k, v in res.items():
        print(f"{k:<{width}}  {v:.4f}")
    if args.out:
        write_results(res, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
