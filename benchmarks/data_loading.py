#!/usr/bin/env python
"""Training data-loading throughput at the paper's sizes, through the real dataset classes.

    python benchmarks/data_loading.py [--cases slowtv_jpg slowtv_png kitti_png mannequin_jpg]
                                      [--workers 1 2] [--batches 12] [--gpu-step-s 0.25]
                                      [--jitter-order network|native] [--json] [--quick]

Each case stores fixture frames in the dataset's own on-disk layout and loads them with its real class,
exactly as ``data=kbr_mix`` with AR-Aug (conf/data/kbr_mix.yaml, conf/aug/default.yaml, preset=paper):

    slowtv_jpg     SlowTVDataset, 720x1280 JPEG (quality 95; the ``kbr-prepare slowtv`` layout), load 720x1280
    slowtv_png     SlowTVDataset, 720x1280 PNG (what ``kbr-slowtv build`` writes), load 720x1280
    kitti_png      KittiRawDataset, 375x1242 PNG (the most common raw-drive size), load 376x1242
    mannequin_jpg  MannequinDataset, 720x1280 JPEG with calibration.txt, load 720x1280

with randomised supports (SlowTV natural +-1..5, driving +-1; Mannequin 1..5; KITTI +-1), flip + colour
jitter ``PhotometricAug(p_flip=0.5, p_jitter=0.5)`` (after AR-Aug, at the network size; ``--jitter-order native``:
on the loaded frames, the official order), ``AspectRatioAug(ref_shape=(384, 640), p=0.7)``
drawn once per batch by the datamodule's ``GroupedBatchSampler(item_seeds=True, ar_aug=..., shapes=...)``
(batches of 4, every item an independent draw as the official loaders) and applied in the workers, and a
torch ``DataLoader(batch_sampler=...)`` with ``num_workers`` in ``--workers``. A sample is one target and
its two support frames: 3 decoded frames.

Reported per case:

- ``split``: one sample's time, measured in this process with one torch thread (what a worker has):
  ``decode`` (cv2.imread + BGR->RGB), ``resize`` (PIL bilinear to the load shape: a no-op for 720p
  frames loaded at 720p), ``to_float_flip`` (uint8 -> float tensors and the flip), ``jitter`` (kornia
  ColorJiggle, on half of the samples), ``ar_aug`` (AR crop + bilinear resize of the clean frames, and
  of the jittered ones under ``--jitter-order native``), ``other`` (support-file checks, intrinsics,
  stacking the frames, concatenating the clean and jittered frames for AR-Aug);
- ``loader``: samples/s delivered by the DataLoader to a main process that does nothing else, in total and
  per worker, over ``--batches`` batches after the first one (whose wait, ``first_batch_s``, holds the
  worker start-up);
- the arithmetic against the GPU: ``--gpu-step-s`` seconds per training step on a batch of 4 (the default
  0.25 s is an ASSUMPTION for the paper model on one modern GPU, not a measurement: pass a measured one)
  needs 4 / step samples/s; the paper's ``num_workers=8`` is extrapolated LINEARLY from the per-worker
  rate of the largest ``--workers`` run (assumes 8 free cores), also for the paper's epoch mix
  (15k KITTI + 15k Mannequin + 30k SlowTV: a mean sample costs 1/4 KITTI + 1/4 Mannequin + 1/2 SlowTV).

Fixture frames (rendered once into ``--cache-dir``, reused afterwards): ``--texture render`` ray-casts
textured scenes of the embedded synthetic dataset (``kbr.data.synthetic.scene``) at full size, two per
shape; ``--texture noise`` uses multi-octave 1/f^0.65 colour noise (much faster to make). Every stored
frame is a base frame shifted by a few pixels plus sensor noise (sigma 2 grey levels), so files differ
and compress like camera frames: about 300 KB (JPEG q95) and 1.5 MB (PNG) per 720p frame with either
texture, which is the size of real 720p video frames (the table prints the mean file size).

``--quick``: a smoke test (noise texture, slowtv_jpg only, one worker, 1 batch, 1 split sample): its
numbers are not representative.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from bench_io import emit

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

FIXTURE_VERSION = 2
FRAMES_PER_SEQ = 16            # stems 0..15; training items 5..10 keep every support (+-5) on disk
ITEM_STEMS = range(5, 11)
BATCH_SIZE = 4                 # conf/data/kbr_mix.yaml
FRAMES_PER_SAMPLE = 3          # target + 2 supports
REF_SHAPE = (384, 640)         # data.ref_shape
PAPER_WORKERS = 8              # conf/data/kbr_mix.yaml num_workers
MIX = {"kitti": 15000, "mannequin": 15000, "slow_tv": 30000}   # data.samples_per_epoch
JPEG_QUALITY = 95

CASES = {
    "slowtv_jpg": dict(dataset="slow_tv", ext=".jpg", native=(720, 1280), load=(720, 1280)),
    "slowtv_png": dict(dataset="slow_tv", ext=".png", native=(720, 1280), load=(720, 1280)),
    "kitti_png": dict(dataset="kitti", ext=".png", native=(375, 1242), load=(376, 1242)),
    "mannequin_jpg": dict(dataset="mannequin", ext=".jpg", native=(720, 1280), load=(720, 1280)),
}
SPLIT_KEYS = ("decode", "resize", "to_float_flip", "jitter", "ar_aug", "other")


# --- fixture frames ------------------------------------------------------------------------------
def noise_frame(rng: np.random.Generator, h: int, w: int, beta: float = 0.65) -> np.ndarray:
    """RGB uint8 1/f^beta colour noise: octaves of 1..128 px, colour channels correlated."""
    img = np.zeros((h, w, 3), np.float32)
    mix = (rng.normal(0, 1, (3, 3)) * 0.3 + np.eye(3)).astype(np.float32)
    for k in range(8):
        s = 2 ** k
        grid = rng.normal(0, 1, (h // s + 3, w // s + 3, 3)).astype(np.float32) @ mix.T
        img += cv2.resize(grid, None, fx=s, fy=s, interpolation=cv2.INTER_CUBIC)[:h, :w] * s ** beta
    img = (img - img.mean()) / img.std() * 45 + 110
    return np.clip(img, 0, 255).astype(np.uint8)


def rendered_frame(rng: np.random.Generator, h: int, w: int, kind: str) -> np.ndarray:
    """RGB uint8 ray-cast view of a random embedded-dataset scene ('natural' or 'driving')."""
    from kbr.data.synthetic.scene import random_scene
    from kbr.data.synthetic.trajectory import random_trajectory

    scene = random_scene(rng, kind, 10.0)
    pose = random_trajectory(rng, kind, 1)[0]
    f = 0.58 * w if kind == "driving" else 0.8 * w
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    rgb, _ = scene.render(K, pose, h, w)
    return (rgb * 255 + 0.5).clip(0, 255).astype(np.uint8)


def base_frames(texture: str, shape: tuple[int, int], kind: str, seed: int, n: int = 2) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    make = (lambda: noise_frame(rng, *shape)) if texture == "noise" else (lambda: rendered_frame(rng, *shape, kind))
    return [make() for _ in range(n)]


class CameraFrames:
    """Stored frames of one sequence: frame j is a base frame shifted 3 px per frame, plus sensor noise
    (sigma 2 grey levels; one noise field per sequence, shifted differently for every frame)."""

    def __init__(self, bases: list[np.ndarray], seed: int):
        self.bases = bases
        self.noise = np.random.default_rng(seed).normal(0, 2, bases[0].shape).round().astype(np.int16)

    def __call__(self, j: int) -> np.ndarray:
        noise = np.roll(self.noise, (7 * j, 11 * j), axis=(0, 1))
        img = np.roll(self.bases[j % len(self.bases)], 3 * j, axis=1).astype(np.int16) + noise
        return np.clip(img, 0, 255).astype(np.uint8)


def write_frame(path: Path, rgb: np.ndarray) -> None:
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if path.suffix == ".jpg" else []
    if not cv2.imwrite(str(path), bgr, params):
        raise OSError(f"could not write {path}")


def make_slowtv(root: Path, texture: str) -> None:
    """<root>/<seq>/<stem:010d>.{png,jpg} + intrinsics.txt, categories.txt, splits/all/train_files.txt."""
    lines = []
    for s, kind in enumerate(("natural", "driving")):
        seq = root / f"{s:05d}"
        seq.mkdir(parents=True)
        frames = CameraFrames(base_frames(texture, (720, 1280), kind, seed=10 + s), seed=s)
        for j in range(FRAMES_PER_SEQ):
            img = frames(j)
            for ext in (".png", ".jpg"):
                write_frame(seq / f"{j:010d}{ext}", img)
        f = 0.8 * 1280
        np.savetxt(seq / "intrinsics.txt", np.array([[f, 0, 639.5, 0], [0, f, 359.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))
        lines += [f"{s:05d} {j:010d}" for j in ITEM_STEMS]
    (root / "categories.txt").write_text("Natural\nDriving\n")
    (root / "splits" / "all").mkdir(parents=True)
    (root / "splits" / "all" / "train_files.txt").write_text("\n".join(lines) + "\n")


def make_kitti(root: Path, texture: str) -> None:
    """<root>/<date>/<drive>_sync/image_0{2,3}/data/<frame:010d>.png and a split file of both cameras."""
    drive = "2011_09_26/2011_09_26_drive_0001_sync"
    bases = base_frames(texture, CASES["kitti_png"]["native"], "driving", seed=20)
    for c, cam in enumerate(("image_02", "image_03")):
        d = root / drive / cam / "data"
        d.mkdir(parents=True)
        frames = CameraFrames(bases, seed=100 + c)
        for j in range(FRAMES_PER_SEQ):
            write_frame(d / f"{j:010d}.png", frames(j))
    lines = [f"{drive} {j} {side}" for side in ("l", "r") for j in ITEM_STEMS]
    (root / "train_files.txt").write_text("\n".join(lines) + "\n")


def make_mannequin(root: Path, texture: str) -> None:
    """<root>/train/<seq>/<frame:05d>.jpg + calibration.txt, and a split file."""
    lines = []
    for s in range(2):
        seq = root / "train" / f"seq{s}"
        seq.mkdir(parents=True)
        frames = CameraFrames(base_frames(texture, (720, 1280), "natural", seed=30 + s), seed=200 + s)
        calib = [f"{FRAMES_PER_SEQ} 0"]
        for j in range(FRAMES_PER_SEQ):
            write_frame(seq / f"{j:05d}.jpg", frames(j))
            calib += ["0 720 0 1280", "1000.0 1000.0 640.0 360.0", "1 0 0", "0 1 0", "0 0 1", f"0 0 {0.05 * j}"]
        (seq / "calibration.txt").write_text("\n".join(calib) + "\n")
        lines += [f"seq{s} {j}" for j in ITEM_STEMS]
    (root / "train_files.txt").write_text("\n".join(lines) + "\n")


MAKERS = {"slow_tv": make_slowtv, "kitti": make_kitti, "mannequin": make_mannequin}


def ensure_fixture(cache: Path, dataset: str, texture: str) -> Path:
    """The fixture root of one dataset, made once (into a temporary folder, then renamed)."""
    root = cache / f"{dataset}_{texture}_v{FIXTURE_VERSION}"
    if (root / "done").is_file():
        return root
    tmp = root.with_name(f"{root.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    t0 = time.perf_counter()
    MAKERS[dataset](tmp, texture)
    (tmp / "done").write_text("ok\n")
    shutil.rmtree(root, ignore_errors=True)
    os.replace(tmp, root)
    print(f"data_loading: made the {dataset} fixture ({texture}) in {time.perf_counter() - t0:.1f} s -> {root}",
          file=sys.stderr)
    return root


# --- datasets, sampler, loader as the datamodule builds them -------------------------------------
def build_dataset(case: str, root: Path, jitter_after_ar_aug: bool = True):
    """The case's dataset class with the kbr_mix settings (AR-Aug on: full-resolution load shapes)."""
    from kbr.augment import AspectRatioAug, PhotometricAug
    from kbr.data.base import SlowTVDataset
    from kbr.data.kitti import KittiRawDataset
    from kbr.data.mannequin import MannequinDataset

    spec = CASES[case]
    common = dict(shape=spec["load"], val_shape=(384, 640), convention="official", randomize_supports=True,
                  augment=PhotometricAug(p_flip=0.5, p_jitter=0.5, jitter_after_ar_aug=jitter_after_ar_aug,
                                         convention="official"), name=spec["dataset"])
    if spec["dataset"] == "slow_tv":
        ds = SlowTVDataset(root, split="all", mode="train", ext=spec["ext"],
                           max_offset={"natural": 5, "underwater": 5, "driving": 1}, **common)
    elif spec["dataset"] == "kitti":
        ds = KittiRawDataset(root, mode="train", split_file=root / "train_files.txt", **common)
    else:
        ds = MannequinDataset(root, mode="train", split_file=root / "train_files.txt", max_offset=5, **common)
    # conf/aug/default.yaml under preset=paper (ref_shape = data.ref_shape).
    ds.ar_aug = AspectRatioAug(ref_shape=REF_SHAPE, p=0.7, min_coverage=0.5, max_coverage=1.0, crop_fraction=0.8,
                               multiple=32, enabled=True, convention="official")
    return ds


def build_sampler(ds, n_batches: int, seed: int = 0):
    """The datamodule's training sampler: item seeds, one AR-Aug draw per batch, independent draws."""
    from kbr.data.sampler import GroupedBatchSampler

    n = len(ds)
    return GroupedBatchSampler([ds.group(i) for i in range(n)], BATCH_SIZE, shuffle=True, drop_last=True, seed=seed,
                               sources=[ds.name] * n, samples_per_source={ds.name: n_batches * BATCH_SIZE},
                               replacement=True, interleave="round_robin", item_seeds=True, ar_aug=ds.ar_aug,
                               shapes=[ds.item_shape(i) for i in range(n)])


def prebuild_jitter(ds) -> None:
    """Build kornia's ColorJiggle now (its import takes a second or two), not inside a timed sample."""
    import torch

    ds.augment.jiggle(torch.zeros(1, 3, 8, 8), 0)


def _worker_init(_: int) -> None:
    from torch.utils.data import get_worker_info

    prebuild_jitter(get_worker_info().dataset)


def loader_rate(ds, workers: int, batches: int) -> dict:
    """Samples/s over ``batches`` batches after the first one; the first one's wait separately (worker
    start-up, kornia's import in each worker, the first batch)."""
    import torch
    from torch.utils.data import DataLoader

    sampler = build_sampler(ds, batches + 1, seed=workers)
    loader = DataLoader(ds, batch_sampler=sampler, num_workers=workers, persistent_workers=False,
                        worker_init_fn=_worker_init, generator=torch.Generator().manual_seed(0))
    t0 = time.perf_counter()
    it = iter(loader)
    next(it)
    t1 = time.perf_counter()
    n = sum(1 for _ in it)
    t2 = time.perf_counter()
    del it
    rate = n * BATCH_SIZE / (t2 - t1)
    return {"workers": workers, "batches": n, "samples_per_s": rate, "samples_per_s_per_worker": rate / workers,
            "frames_per_s": rate * FRAMES_PER_SAMPLE, "first_batch_s": t1 - t0}


# --- the in-process split ----------------------------------------------------------------------
class Timer:
    """Accumulated wall time per key for wrapped callables."""

    def __init__(self):
        self.t: dict[str, float] = {}

    def wrap(self, key: str, fn):
        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.t[key] = self.t.get(key, 0.0) + time.perf_counter() - t0
        return timed


@contextlib.contextmanager
def instrumented(ds, timer: Timer):
    """Time the pieces of ``VideoDataset.load``: module functions and the dataset's own augmenters."""
    import kbr.data.base as base

    saved = base.read_image, base.resize_image
    base.read_image = timer.wrap("decode", base.read_image)
    base.resize_image = timer.wrap("resize", base.resize_image)
    aug = ds.augment
    aug.jiggle = timer.wrap("jitter", aug.jiggle)          # instance attributes shadow the methods
    aug.flip_and_draw = timer.wrap("to_float_flip", aug.flip_and_draw)
    ds.ar_aug.apply = timer.wrap("ar_aug", ds.ar_aug.apply)
    try:
        yield
    finally:
        base.read_image, base.resize_image = saved
        del aug.jiggle, aug.flip_and_draw, ds.ar_aug.apply


def sample_split(ds, n_samples: int) -> dict:
    """Mean ms per sample of each piece, over the keys the sampler hands out (one torch thread)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    keys = [k for batch in build_sampler(ds, -(-n_samples // BATCH_SIZE), seed=99) for k in batch][:n_samples]
    prebuild_jitter(ds)
    ds[keys[0]]                       # warm-up: file caches, first-call allocations
    timer, totals = Timer(), []
    try:
        with instrumented(ds, timer):
            for key in keys:
                t0 = time.perf_counter()
                ds[key]
                totals.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)
    t = timer.t
    split = {k: t.get(k, 0.0) for k in SPLIT_KEYS if k != "other"}
    split["other"] = sum(totals) - sum(split.values())
    ms = {k: 1000 * split[k] / len(keys) for k in SPLIT_KEYS}
    return {"split_ms": ms, "sample_ms": 1000 * statistics.mean(totals),
            "sample_ms_median": 1000 * statistics.median(totals),
            "split_samples": len(keys), "redraws": ds.n_redraws}


def frame_kb(ds) -> float:
    """Mean file size (KB) of the frames the dataset's items name."""
    sizes = [ds.image_path(*item).stat().st_size for item in ds.items]
    return statistics.mean(sizes) / 1000


# --- GPU arithmetic -------------------------------------------------------------------------------
def gpu_arithmetic(cases: list[dict], step_s: float, measured: bool) -> dict:
    """Samples/s the GPU consumes vs what PAPER_WORKERS workers would deliver, extrapolated linearly from
    the per-worker rate of the largest ``--workers`` run (``headroom``), and from every run
    (``paper_workers_from``: measured workers -> extrapolated samples/s)."""
    need = BATCH_SIZE / step_s
    rows = []
    for c in cases:
        best = max(c["loader"], key=lambda r: r["workers"])
        per_worker = best["samples_per_s_per_worker"]
        rows.append({"case": c["case"], "per_worker_samples_per_s": per_worker, "from_workers": best["workers"],
                     "paper_workers_samples_per_s": PAPER_WORKERS * per_worker,
                     "paper_workers_from": {str(r["workers"]): PAPER_WORKERS * r["samples_per_s_per_worker"]
                                            for r in c["loader"]},
                     "headroom": PAPER_WORKERS * per_worker / need, "workers_needed": need / per_worker})
    out = {"gpu_step_s": step_s, "gpu_step_s_measured": measured, "batch_size": BATCH_SIZE,
           "needed_batches_per_s": 1 / step_s, "needed_samples_per_s": need, "paper_workers": PAPER_WORKERS,
           "extrapolation": "linear in workers from the per-worker rate of the largest --workers run "
                            "(assumes that many free cores)",
           "cases": rows, "mix": []}
    by = {r["case"]: r for r in rows}
    for slowtv in ("slowtv_png", "slowtv_jpg"):
        if {slowtv, "kitti_png", "mannequin_jpg"} <= set(by):
            total = sum(MIX.values())
            # Mean seconds per sample of one worker over the epoch's mix of datasets.
            sec = (MIX["kitti"] / by["kitti_png"]["per_worker_samples_per_s"]
                   + MIX["mannequin"] / by["mannequin_jpg"]["per_worker_samples_per_s"]
                   + MIX["slow_tv"] / by[slowtv]["per_worker_samples_per_s"]) / total
            rate = PAPER_WORKERS / sec
            out["mix"].append({"slowtv_as": slowtv, "per_worker_samples_per_s": 1 / sec,
                               "paper_workers_samples_per_s": rate, "headroom": rate / need,
                               "workers_needed": need * sec})
    return out


# --- output ----------------------------------------------------------------------------------------
def print_tables(res: dict) -> None:
    print(f"one sample (3 frames) in-process, 1 thread, ms: texture={res['config']['texture']}")
    print(f"{'case':<14} {'KB/frame':>8} {'load':>9} " + " ".join(f"{k:>13}" for k in SPLIT_KEYS) + f" {'total':>8}")
    for c in res["cases"]:
        s = c["split_ms"]
        print(f"{c['case']:<14} {c['frame_kb']:8.0f} {'x'.join(map(str, c['load_shape'])):>9} "
              + " ".join(f"{s[k]:13.1f}" for k in SPLIT_KEYS) + f" {c['sample_ms']:8.1f}")
    print()
    print(f"{'case':<14} {'workers':>7} {'samples/s':>10} {'per worker':>10} {'frames/s':>9} {'first batch':>12}")
    for c in res["cases"]:
        for r in c["loader"]:
            print(f"{c['case']:<14} {r['workers']:7d} {r['samples_per_s']:10.2f} {r['samples_per_s_per_worker']:10.2f} "
                  f"{r['frames_per_s']:9.1f} {r['first_batch_s']:11.2f}s")
    g = res["gpu"]
    print()
    print(f"GPU: {g['gpu_step_s']:.3f} s per batch of {g['batch_size']} "
          f"({'measured' if g['gpu_step_s_measured'] else 'ASSUMED, pass --gpu-step-s'}) -> needs "
          f"{g['needed_batches_per_s']:.2f} batches/s = {g['needed_samples_per_s']:.1f} samples/s; "
          f"{g['paper_workers']} workers extrapolated linearly")
    print(f"{'case':<24} {'per worker':>10} {str(g['paper_workers']) + ' workers':>10} {'needed':>8} {'headroom':>9} "
          f"{'workers needed':>15}   {g['paper_workers']} workers from each run")
    rows = [(r["case"], r) for r in g["cases"]] + [(f"paper mix ({m['slowtv_as']})", m) for m in g["mix"]]
    for name, r in rows:
        each = ", ".join(f"{v:.1f} (from {w})" for w, v in r.get("paper_workers_from", {}).items())
        print(f"{name:<24} {r['per_worker_samples_per_s']:10.2f} {r['paper_workers_samples_per_s']:10.2f} "
              f"{g['needed_samples_per_s']:8.1f} {r['headroom']:8.2f}x {r['workers_needed']:15.1f}   {each}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES),
                   help=f"datasets/formats to measure (default: {' '.join(CASES)})")
    p.add_argument("--workers", nargs="+", type=int, default=[1, 2],
                   help="DataLoader num_workers values (default: 1 2)")
    p.add_argument("--batches", type=int, default=12,
                   help="timed batches per loader run, after the first (default: 12)")
    p.add_argument("--split-samples", type=int, default=12,
                   help="samples timed in-process for the split (default: 12)")
    p.add_argument("--gpu-step-s", type=float, default=None,
                   help="seconds per training step (batch of 4) on the GPU; give a measured value "
                        "(default: 0.25, an assumption for the paper model on one modern GPU)")
    p.add_argument("--texture", choices=("render", "noise"), default="render",
                   help="fixture frames: rendered scenes or 1/f colour noise (default: render)")
    p.add_argument("--cache-dir", type=Path, default=Path(tempfile.gettempdir()) / "kbr_bench_data_loading",
                   help="where the fixture frames are made once (default: <tmp>/kbr_bench_data_loading)")
    p.add_argument("--quick", action="store_true",
                   help="smoke test: noise texture, slowtv_jpg, 1 worker, 1 batch, 1 split sample (default: off)")
    p.add_argument("--jitter-order", choices=("network", "native"), default="network",
                   help="colour jitter after AR-Aug at the network size (the default) or on the loaded frames "
                        "(the official order: data.augment.jitter_after_ar_aug=false)")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object after the tables")
    p.add_argument("--out", type=Path, help="also write the JSON to this file (default: none)")
    args = p.parse_args(argv)
    if args.quick:
        args.texture, args.cases, args.workers, args.batches, args.split_samples = "noise", ["slowtv_jpg"], [1], 1, 1
    if min(args.workers) < 1 or args.batches < 1 or args.split_samples < 1:
        p.error("--workers, --batches and --split-samples must be >= 1")
    measured = args.gpu_step_s is not None
    step_s = args.gpu_step_s if measured else 0.25
    if step_s <= 0:
        p.error("--gpu-step-s must be > 0")

    cases = []
    for case in args.cases:
        root = ensure_fixture(args.cache_dir, CASES[case]["dataset"], args.texture)
        ds = build_dataset(case, root, args.jitter_order == "network")
        res = {"case": case, "dataset": type(ds).__name__, "format": CASES[case]["ext"][1:],
               "native_shape": list(CASES[case]["native"]), "load_shape": list(CASES[case]["load"]),
               "frame_kb": frame_kb(ds), "items": len(ds)}
        res["loader"] = [loader_rate(ds, w, args.batches) for w in args.workers]
        res.update(sample_split(ds, args.split_samples))   # after the loaders: the workers never see the wrappers
        cases.append(res)
        print(f"data_loading: {case} done", file=sys.stderr)
    import torch

    result = {"config": {"texture": args.texture, "batch_size": BATCH_SIZE, "frames_per_sample": FRAMES_PER_SAMPLE,
                         "ref_shape": list(REF_SHAPE), "ar_aug_p": 0.7, "p_flip": 0.5, "p_jitter": 0.5,
                         "jitter_order": args.jitter_order,
                         "workers": args.workers, "batches": args.batches, "cpus": os.cpu_count(),
                         "load_average": list(os.getloadavg()), "torch": torch.__version__, "opencv": cv2.__version__},
              "cases": cases, "gpu": gpu_arithmetic(cases, step_s, measured)}
    print_tables(result)
    emit(result, args.json, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
