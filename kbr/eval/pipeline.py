"""Evaluation, end to end: exported predictions against exported targets (:func:`evaluate_arrays`),
and a checkpoint on a dataset config (:func:`evaluate_checkpoint`: targets exported once and shared,
predictions cached next to the checkpoint, one results YAML per alignment).

PRED.npz holds ``pred`` (N, h, w) scaleless disparities; TARGETS.npz holds ``depth`` (N, H, W,
0 = invalid) and ``K`` (N, 4, 4), optionally ``shape`` (N, 2: each map's own size inside the
zero-padded array), ``edge`` (N, H, W: ground-truth depth boundaries, for ``ibims``) and ``names``.

Predictions written by kbr hold *scaled* disparities (the sigmoid mapped to 1/100..1/0.1, as the
official predictor stores them) and say so (``disparity: scaled``); files of older kbr runs hold the
raw sigmoid and no such key. lsqr results are the same either way; median and fixed-scale results
are not: :func:`prediction_disparity` with ``sigmoid`` scales such a file first (checkpoint mode
re-predicts them by itself).

Results go to ``<run>/results/<dataset>_<ckpt>_<align>.yaml`` next to
``<run>/checkpoints/<ckpt>.ckpt``; with ``protocol=corrected`` every such folder gets a
``_corrected`` suffix (``<run>/results_corrected/...``), so published-layout files are never
overwritten and ``kbr-aggregate`` never mixes the two. The mean metrics are written as a flat YAML
with the published key names.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from kbr.checkpoints import run_dir_of
from kbr.eval.evaluate import ALL_GROUPS as GROUPS
from kbr.eval.evaluate import DENSE_GROUPS, mean_metrics, write_results
from kbr.eval.pool import MIN_IMAGES_FOR_POOL, map_images
from kbr.eval.protocol import check_protocol, protocol_path
from kbr.geometry import sigmoid_to_disp
from kbr.io import available_cpus, use_allocated_cpus

log = logging.getLogger("kbr.eval")


def parse_align(s: str) -> str | float:
    """'lsqr', 'median' or a fixed float scale."""
    if s in ("lsqr", "median"):
        return s
    try:
        return float(s)
    except ValueError:
        raise ValueError(f"align must be lsqr, median or a float scale, got '{s}'") from None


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
        try:
            return {k: f[k] if v is None else v for k, v in out.items()}
        except ValueError as e:     # object arrays (e.g. the official exports' ragged KITTI maps)
            raise ValueError(f"'{p}': {e}; kbr-eval reads plain arrays (export targets with kbr)") from None


def prediction_disparity(preds: dict, mode: str, source: str) -> np.ndarray:
    """The stored disparities as the scaled disparities the metrics expect (module docstring).

    ``auto``: the file's own ``disparity`` key ("scaled" or "sigmoid"); a file without it (an
    older kbr run, or another method's export) is taken as it is, as the official evaluator does.
    """
    if mode not in ("auto", "scaled", "sigmoid"):
        raise ValueError(f"disparity must be auto, scaled or sigmoid, got '{mode}'")
    pred = preds["pred"]
    if mode == "auto":
        mode = str(preds["disparity"]) if "disparity" in preds else "scaled"
        if "disparity" not in preds:
            log.info("%s has no 'disparity' key: 'pred' taken as it is (kbr runs before the scaled-disparity "
                     "change stored the raw sigmoid: pass --disparity sigmoid for those)", source)
    if mode not in ("scaled", "sigmoid"):
        raise ValueError(f"'{source}': unknown 'disparity' value '{mode}' (expected scaled or sigmoid)")
    return np.asarray(sigmoid_to_disp(np.asarray(pred, np.float32))) if mode == "sigmoid" else pred


def evaluate_arrays(pred: np.ndarray, depth: np.ndarray, K: np.ndarray | None, align, min_depth: float,
                    max_depth: float, metrics: list[str], crop: str | None = None, workers: int | None = None,
                    progress: bool = True, names: tuple[str, str] = ("preds", "targets"),
                    edge: np.ndarray | None = None, shapes: np.ndarray | None = None,
                    protocol: str = "official") -> dict[str, float]:
    check_protocol(protocol)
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
             max_depth, metrics, crop, None if edge is None else np.asarray(view(edge, i)), protocol)
            for i in range(len(pred)))
    if workers is None:
        workers = available_cpus() if len(pred) >= MIN_IMAGES_FOR_POOL else 1
    from tqdm import tqdm

    bar = tqdm(total=len(pred), desc="kbr-eval", disable=not progress)
    results = map_images(jobs, len(pred), workers, bar.update)
    bar.close()
    return mean_metrics(results, protocol)


def results_path(cfg, run_dir: Path, dataset: str, ckpt: Path, align, protocol: str) -> Path:
    """``<results_dir or <run>/results>/<dataset>_<ckpt>_<align>.yaml``, in the ``_corrected`` folder
    for protocol=corrected."""
    base = Path(cfg.results_dir) if cfg.get("results_dir") else run_dir / "results"
    return protocol_path(base / f"{dataset}_{ckpt.stem}_{align}.yaml", protocol)


def network_shape(shape) -> tuple[int, int]:
    """An eval config's network input ``shape`` (h, w); under KBR_SMOKE=1 a third of it (multiples
    of 32, at least 64)."""
    from kbr.config import smoke_enabled

    shape = tuple(int(v) for v in shape)
    if smoke_enabled():
        shape = tuple(max(64, 32 * round(v / 96)) for v in shape)
    return shape


def dataset_eval_config(name: str, paths: dict, **keys):
    """What ``kbr-eval eval=<name>`` composes (conf/evaluate.yaml's defaults, conf/eval/<name>.yaml,
    ``paths``) with ``keys`` (``ckpt``, ``align``, ...) merged on, for use inside a training job.

    The files are read directly, not through a second Hydra compose, which would reset a running
    multirun's Hydra state. FileNotFoundError (naming the known datasets) for an unknown name.
    """
    from omegaconf import OmegaConf

    from kbr.config import CONFIG_DIR

    f = CONFIG_DIR / "eval" / f"{name}.yaml"
    if not f.is_file():
        raise FileNotFoundError(f"unknown evaluation dataset '{name}' (no {f}); available: "
                                f"{sorted(p.stem for p in (CONFIG_DIR / 'eval').glob('*.yaml'))}")
    defaults = OmegaConf.load(CONFIG_DIR / "evaluate.yaml")
    for key in ("defaults", "hydra"):
        defaults.pop(key)
    return OmegaConf.merge(defaults, {"paths": paths, "eval": OmegaConf.load(f), **keys})


def evaluate_checkpoint(cfg) -> dict[str, dict[str, float]]:
    """The checkpoint mode; returns {align: mean metrics} (also written to the results files).

    ``cfg`` is conf/evaluate.yaml composed with ``eval``/``paths`` (kbr-eval) or merged onto its
    values (training's zero-shot evaluation); ``protocol``/``export`` default to official/none.
    """
    import torch
    from omegaconf import OmegaConf

    from kbr.config import eval_limit
    from kbr.eval.cache import ensure_predictions, ensure_targets
    from kbr.eval.datasets import instantiate_dataset
    from kbr.eval.predict import load_depth_net_and_config, predict_dataset, prediction_depth_range

    protocol = check_protocol(str(cfg.get("protocol", "official") or "official"))
    use_allocated_cpus()
    export = cfg.get("export", None)
    if export not in (None, "challenge"):
        raise ValueError(f"export={export}: expected 'challenge' or null")
    ckpt = Path(cfg.ckpt)
    if not ckpt.is_file():
        raise FileNotFoundError(f"ckpt '{ckpt}' does not exist")
    ev = cfg.eval
    aligns = cfg.align if OmegaConf.is_list(cfg.align) else [cfg.align]
    aligns = [parse_align(str(a)) for a in aligns]
    run_dir = run_dir_of(ckpt)
    progress = bool(cfg.get("progress", True))
    reexport = bool(cfg.get("reexport", False))

    ds = instantiate_dataset(ev.dataset, protocol=protocol)
    limit = eval_limit(cfg.get("limit"))
    if limit is not None and limit < len(ds):
        # A prefix of the split: targets and predictions list other frames than a full run's, so
        # the caches of a full evaluation are rebuilt, never mistaken for these (and vice versa).
        log.warning("%s: evaluating the first %d of %d images (limit=%d%s)", ev.name, limit, len(ds), limit,
                    ", KBR_SMOKE=1" if cfg.get("limit") is None else "")
        ds.items = ds.items[:limit]
    targets_path = targets = None
    if export is None:
        targets_path = ensure_targets(ds, protocol_path(ev.targets, protocol), reexport, run_dir, progress)
        targets = load_npz(str(targets_path), ["depth", "K"], optional=("edge", "shape", "names"))
        if len(targets["depth"]) != len(ds):
            raise ValueError(f"targets '{targets_path}' hold {len(targets['depth'])} items but {ev.name} has "
                             f"{len(ds)}: rerun with reexport=true")
        names = [str(n) for n in targets["names"]] if "names" in targets else [ds.item_name(i) for i in range(len(ds))]
    else:
        names = [ds.item_name(i) for i in range(len(ds))]

    shape = network_shape(ev.shape)

    def predict():
        device = cfg.device if cfg.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
        net, train_cfg = load_depth_net_and_config(ckpt, device)
        depth_range = prediction_depth_range(protocol, train_cfg)
        workers = cfg.get("loader_workers", 0) or 0
        pred = predict_dataset(net, ds, shape, device, batch_size=int(cfg.batch_size), num_workers=int(workers),
                               progress=progress, protocol=protocol, depth_range=depth_range)
        return pred, {"min_depth": depth_range[0], "max_depth": depth_range[1]}

    preds_path = protocol_path(run_dir / "predictions" / f"{ev.name}_{ckpt.stem}.npz", protocol)
    ensure_predictions(preds_path, ckpt, protocol, shape, names, predict, rebuild=reexport)
    preds = load_npz(str(preds_path), ["pred"], optional=("names",))

    if export == "challenge":
        from kbr.eval.challenge import write_challenge_submission

        out = write_challenge_submission(preds["pred"], protocol_path(
            run_dir / "challenge" / f"{ev.name}_{ckpt.stem}.zip", protocol), ev.name, expected=len(ds))
        print(f"{ev.name}: MDEC submission -> {out}")
        return {}

    if "names" in targets and "names" in preds and not np.array_equal(targets["names"], preds["names"]):
        raise ValueError(f"'{preds_path}' and '{targets_path}' list different frames: rerun with reexport=true")
    written = {}
    metrics = list(ev.metrics)
    for align in aligns:
        res = evaluate_arrays(preds["pred"], targets["depth"], targets["K"], align, float(ev.min_depth),
                              float(ev.max_depth), metrics, ev.get("crop"), cfg.get("workers"),
                              progress=progress, names=(str(preds_path), str(targets_path)),
                              edge=targets.get("edge"), shapes=targets.get("shape"), protocol=protocol)
        out = write_results(res, results_path(cfg, run_dir, ev.name, ckpt, align, protocol))
        d25 = res[r"$\delta_{.25}$"]
        print(f"{ev.name} ({align}, {protocol}): AbsRel {res['AbsRel']:.3f}  δ.25 {d25:.3f}"
              + (f"  F-Score (10) {res['F-Score (10)']:.3f}" if "F-Score (10)" in res else "") + f"  -> {out}")
        written[str(align)] = res
    return written
