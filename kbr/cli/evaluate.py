"""`kbr-eval`: metrics of predictions against ground truth, in two modes.

Arrays (exported predictions against exported targets)::

    kbr-eval --preds PRED.npz --targets TARGETS.npz --align {lsqr,median,<float>}
             [--min-depth 0.001] [--max-depth 100] [--metrics eigen,benchmark,pointcloud]
             [--crop garg|nyud] [--out FILE.yaml] [--workers N]

PRED.npz holds ``pred`` (N, h, w) scaleless disparities; TARGETS.npz holds ``depth`` (N, H, W,
0 = invalid) and ``K`` (N, 4, 4), optionally ``shape`` (N, 2: each map's own size inside the
zero-padded array), ``edge`` (N, H, W: ground-truth depth boundaries, for ``ibims``) and ``names``.

Checkpoint (Hydra overrides of conf/evaluate.yaml; datasets in conf/eval/)::

    kbr-eval ckpt=PATH eval=syns_val align=lsqr [device=cuda] [paths.data_dir=...]

exports the dataset's targets (once) and the checkpoint's predictions, then writes
``<run>/results/<dataset>_<ckpt>_<align>.yaml`` next to ``<run>/checkpoints/<ckpt>.ckpt``.
The mean metrics are written as a flat YAML with the published key names.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from kbr.eval.evaluate import ALL_GROUPS as GROUPS
from kbr.eval.evaluate import DENSE_GROUPS, evaluate_image, mean_metrics, write_results

log = logging.getLogger("kbr.eval")


def parse_align(s: str) -> str | float:
    if s in ("lsqr", "median"):
        return s
    try:
        return float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--align must be lsqr, median or a float scale, got '{s}'") from None


def load_npz(path: str, keys: list[str], optional: tuple[str, ...] = (),
             mmap: tuple[str, ...] = ("pred", "depth", "edge")) -> dict[str, np.ndarray]:
    """The named arrays; the big ones memory-mapped when stored uncompressed (workers then read only
    their own images)."""
    from kbr.io import npz_memmap

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"'{p}' does not exist")
    try:
        f = np.load(p, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise ValueError(f"'{p}' is not a readable .npz file ({e})") from None
    with f:
        missing = [k for k in keys if k not in f.files]
        if missing:
            raise KeyError(f"'{p}' has no key(s) {missing} (it has {f.files})")
        wanted = list(keys) + [k for k in optional if k in f.files]
        out = {k: npz_memmap(p, k) if k in mmap else None for k in wanted}
        return {k: f[k] if v is None else v for k, v in out.items()}


def _worker(args):
    i, pred, depth, K, align, lo, hi, metrics, crop, edge = args
    return i, evaluate_image(pred, depth, align, lo, hi, metrics, K=K, crop=crop, edge=edge)


def evaluate_arrays(pred: np.ndarray, depth: np.ndarray, K: np.ndarray | None, align, min_depth: float,
                    max_depth: float, metrics: list[str], crop: str | None = None, workers: int | None = None,
                    progress: bool = True, names: tuple[str, str] = ("preds", "targets"),
                    edge: np.ndarray | None = None, shapes: np.ndarray | None = None) -> dict[str, float]:
    if pred.ndim != 3 or depth.ndim != 3:
        raise ValueError(f"'{names[0]}' pred must be (N, h, w) and '{names[1]}' depth (N, H, W); "
                         f"got {pred.shape} and {depth.shape}")
    if len(pred) != len(depth):
        raise ValueError(f"count mismatch: {len(pred)} predictions in '{names[0]}' vs {len(depth)} targets in '{names[1]}'")
    bad = np.flatnonzero(~np.isfinite(pred).reshape(len(pred), -1).all(1))
    if len(bad):
        raise ValueError(f"'{names[0]}': pred has NaN/inf values in {len(bad)} images, e.g. index {bad[:5].tolist()}")
    unknown = [m for m in metrics if m not in GROUPS]
    if unknown:
        raise KeyError(f"unknown metric group(s) {unknown} (available: {GROUPS})")
    if any(m in DENSE_GROUPS for m in metrics):
        if K is None:
            raise KeyError(f"'{names[1]}' has no 'K': the pointcloud metrics need the ground-truth intrinsics")
        if len(K) != len(depth) or K.shape[-2:] not in ((3, 3), (4, 4)):
            raise ValueError(f"'{names[1]}': K must be (N, 4, 4) with N = {len(depth)}, got {K.shape}")
    if "ibims" in metrics:
        if edge is None:
            raise KeyError(f"'{names[1]}' has no 'edge': the ibims metrics need ground-truth depth edges")
        if edge.shape != depth.shape:
            raise ValueError(f"'{names[1]}': edge {edge.shape} and depth {depth.shape} must have the same shape")
    if shapes is not None:
        shapes = np.asarray(shapes)
        if shapes.shape != (len(depth), 2) or (shapes > np.array(depth.shape[1:])).any() or (shapes < 1).any():
            raise ValueError(f"'{names[1]}': shape must be (N, 2) sizes within {depth.shape[1:]}, got {shapes.shape}")

    def view(a, i):
        if a is None:
            return None
        return a[i] if shapes is None else a[i, :shapes[i, 0], :shapes[i, 1]]

    jobs = ((i, np.asarray(pred[i]), np.asarray(view(depth, i)), None if K is None else K[i], align, min_depth,
             max_depth, metrics, crop, None if edge is None else np.asarray(view(edge, i))) for i in range(len(pred)))
    workers = workers or os.cpu_count() or 1
    from tqdm import tqdm

    results = [None] * len(pred)
    bar = tqdm(total=len(pred), desc="kbr-eval", disable=not progress)
    if workers > 1 and len(pred) > 1:
        # A bounded number of images in flight: Executor.map would pickle every image up front.
        from concurrent.futures import FIRST_COMPLETED, wait

        with ProcessPoolExecutor(workers) as ex:
            pending, todo = set(), iter(jobs)
            for job in todo:
                pending.add(ex.submit(_worker, job))
                if len(pending) >= 4 * workers:
                    done, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in done:
                        i, results[i] = fut.result()
                        bar.update()
            for fut in pending:
                i, results[i] = fut.result()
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
    p.add_argument("--metrics", default="eigen,benchmark", help=f"comma-separated groups of {GROUPS}")
    p.add_argument("--crop", choices=["garg", "nyud"], default=None)
    p.add_argument("--out")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    return p


def print_metrics(res: dict[str, float]) -> None:
    width = max(map(len, res))
    for k, v in res.items():
        print(f"{k:<{width}}  {v:.4f}")


def arrays_main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    try:
        preds = load_npz(args.preds, ["pred"])
        targets = load_npz(args.targets, ["depth"], optional=("K", "edge", "shape"))
        metrics = [m.strip() for m in args.metrics.split(",") if m.strip()]
        res = evaluate_arrays(preds["pred"], targets["depth"], targets.get("K"), args.align, args.min_depth,
                              args.max_depth, metrics, args.crop, args.workers, names=(args.preds, args.targets),
                              edge=targets.get("edge"), shapes=targets.get("shape"))
    except (FileNotFoundError, KeyError, ValueError) as e:
        print(f"kbr-eval: error: {e.args[0] if e.args else e}", file=sys.stderr)
        return 2
    print_metrics(res)
    if args.out:
        write_results(res, args.out)
    return 0


def evaluate_checkpoint(cfg) -> dict[str, dict[str, float]]:
    """The checkpoint mode; returns {align: mean metrics} (also written to the results files)."""
    import torch
    from omegaconf import OmegaConf

    from kbr.eval.datasets import instantiate_dataset, save_npz
    from kbr.eval.datasets.base import export_targets
    from kbr.eval.predict import load_depth_net, predict_dataset, run_dir_of

    ckpt = Path(cfg.ckpt)
    if not ckpt.is_file():
        raise FileNotFoundError(f"ckpt '{ckpt}' does not exist")
    ev = cfg.eval
    aligns = cfg.align if OmegaConf.is_list(cfg.align) else [cfg.align]
    aligns = [parse_align(str(a)) for a in aligns]
    run_dir = run_dir_of(ckpt)
    results_dir = Path(cfg.results_dir) if cfg.get("results_dir") else run_dir / "results"

    ds = instantiate_dataset(ev.dataset)
    targets_path = Path(ev.targets)
    if targets_path.is_file() and not cfg.reexport:
        cached = load_npz(str(targets_path), [], optional=("source",))
        if "source" in cached and str(cached["source"]) != ds.source:
            log.warning("targets %s were exported from %s, not %s: exporting again", targets_path,
                        cached["source"], ds.source)
            targets_path.unlink()
    if cfg.reexport or not targets_path.is_file():
        log.info("exporting %d %s targets to %s", len(ds), ev.name, targets_path)
        export_targets(ds, targets_path, progress=cfg.progress)
    targets = load_npz(str(targets_path), ["depth", "K"], optional=("edge", "shape", "names"))
    if len(targets["depth"]) != len(ds):
        raise ValueError(f"targets '{targets_path}' hold {len(targets['depth'])} items but {ev.name} has {len(ds)}: "
                         "rerun with reexport=true")

    preds_path = run_dir / "predictions" / f"{ev.name}_{ckpt.stem}.npz"
    shape = tuple(int(v) for v in ev.shape)
    stale = preds_path.is_file() and preds_path.stat().st_mtime < ckpt.stat().st_mtime
    if cfg.reexport or stale or not preds_path.is_file():
        device = cfg.device if cfg.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
        net = load_depth_net(ckpt, device)
        pred = predict_dataset(net, ds, shape, device, batch_size=int(cfg.batch_size), progress=cfg.progress)
        save_npz(preds_path, pred=pred, names=np.array([str(n) for n in targets.get("names", range(len(pred)))]))
        log.info("wrote %s", preds_path)
    preds = load_npz(str(preds_path), ["pred"], optional=("names",))
    if preds["pred"].shape[1:] != shape:
        raise ValueError(f"'{preds_path}' holds {preds['pred'].shape[1:]} predictions, eval.shape is {shape}: "
                         "rerun with reexport=true")
    if "names" in targets and "names" in preds and not np.array_equal(targets["names"], preds["names"]):
        raise ValueError(f"'{preds_path}' and '{targets_path}' list different frames: rerun with reexport=true")

    written = {}
    metrics = list(ev.metrics)
    for align in aligns:
        res = evaluate_arrays(preds["pred"], targets["depth"], targets["K"], align, float(ev.min_depth),
                              float(ev.max_depth), metrics, ev.get("crop"), cfg.get("workers"),
                              progress=cfg.progress, names=(str(preds_path), str(targets_path)),
                              edge=targets.get("edge"), shapes=targets.get("shape"))
        out = write_results(res, results_dir / f"{ev.name}_{ckpt.stem}_{align}.yaml")
        d25 = res[r"$\delta_{.25}$"]
        print(f"{ev.name} ({align}): AbsRel {res['AbsRel']:.3f}  δ.25 {d25:.3f}"
              + (f"  F-Score (10) {res['F-Score (10)']:.3f}" if "F-Score (10)" in res else "") + f"  -> {out}")
        written[str(align)] = res
    return written


def checkpoint_main(overrides: list[str]) -> int:
    from omegaconf.errors import MissingMandatoryValue

    from kbr.config import compose_config
    from kbr.eval.datasets import DatasetNotFound

    logging.basicConfig(level=logging.INFO, format="[%(name)s] %(message)s")
    try:
        cfg = compose_config(overrides, config_name="evaluate")
        if cfg.get("ckpt", None) is None:
            raise MissingMandatoryValue("ckpt")
        evaluate_checkpoint(cfg)
    except MissingMandatoryValue:
        print("kbr-eval: error: ckpt=PATH is required (e.g. kbr-eval ckpt=outputs/.../checkpoints/last.ckpt "
              "eval=syns_val align=lsqr)", file=sys.stderr)
        return 2
    except (DatasetNotFound, FileNotFoundError, KeyError, ValueError) as e:
        print(f"kbr-eval: error: {e.args[0] if e.args else e}", file=sys.stderr)
        return 2
    except Exception as e:   # Hydra composition errors (unknown eval=NAME, bad override)
        if type(e).__module__.startswith(("hydra", "omegaconf")):
            print(f"kbr-eval: error: {e}", file=sys.stderr)
            return 2
        raise
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    overrides = [a for a in argv if "=" in a and not a.startswith("-")]
    if overrides and len(overrides) == len(argv):
        return checkpoint_main(overrides)
    if overrides:
        print(f"kbr-eval: error: mix of Hydra overrides {overrides} and --options: use either "
              "'kbr-eval ckpt=PATH eval=NAME ...' or 'kbr-eval --preds ... --targets ...'", file=sys.stderr)
        return 2
    return arrays_main(argv)


if __name__ == "__main__":
    sys.exit(main())
