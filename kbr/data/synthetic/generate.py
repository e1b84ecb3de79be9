"""Render the embedded SlowTV-like dataset onto disk in the SlowTV layout.

    <root>/<seq>/<frame:010d>.png      kept frames (chunked numbering with gaps, as SlowTV)
    <root>/<seq>/intrinsics.txt        4x4 K of the stored frames
    <root>/<seq>/poses.txt             "<stem> <16 values>" camera-to-world per frame (ground truth)
    <root>/<seq>/depth/<frame>.npy     z-depth (float32, 0 = sky) for the test sequences
    <root>/categories.txt              one category per sequence, in sequence order
    <root>/splits/{all,natural,driving,<seq>}/{train,val,test}_files.txt   "<seq> <stem>" lines

Generation is deterministic from the seed and happens once: a finished dataset carries a
``meta.yaml`` with its parameters, and a mismatch triggers a clear error instead of silent reuse.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import os
import shutil
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from kbr.data.synthetic.scene import random_scene
from kbr.data.synthetic.trajectory import random_trajectory

log = logging.getLogger(__name__)

# (height, width) of the stored frames: landscape 16:9 and 4:3, portrait 2:3 and 9:16.
FRAME_SHAPES = ((144, 256), (144, 192), (192, 128), (224, 128))


@dataclass
class SyntheticConfig:
    seed: int = 0
    n_train_seqs: int = 12
    n_test_seqs: int = 4
    driving_fraction: float = 0.35
    frames_per_seq: int = 64      # kept frames per training sequence
    test_frames_per_seq: int = 12
    keep: int = 32                # keep the first `keep` of every `every` frames (SlowTV-style gaps)
    every: int = 40
    val_fraction: float = 0.1
    version: int = 7              # 7: camera sway (6: sharper clouds, 5: soft clouds, 4: plain gradient sky)


def _frame_numbers(n: int, keep: int, every: int) -> np.ndarray:
    """The first n original frame numbers that survive keeping `keep` of every `every`."""
    idx = np.arange(n)
    return (idx // keep) * every + idx % keep


def sequence_camera_path_scene(rng: np.random.Generator, kind: str, n_frames: int, keep: int, every: int,
                               sway_rng: np.random.Generator | None = None):
    """A sequence's frame size (h, w), K, kept frame numbers, camera-to-world poses of every original
    frame and world, drawn from ``rng`` in this order (the renders and ``kbr.data.synthetic.motion``
    depend on it)."""
    h, w = FRAME_SHAPES[rng.integers(len(FRAME_SHAPES))]
    f = rng.uniform(0.5, 1.2) * w
    K = np.eye(4)
    K[0, 0], K[1, 1] = f, f * rng.uniform(0.98, 1.02)
    K[0, 2] = (w - 1) / 2 + rng.uniform(-0.1, 0.1) * w
    K[1, 2] = (h - 1) / 2 + rng.uniform(-0.1, 0.1) * h
    numbers = _frame_numbers(n_frames, keep, every)
    poses_all = random_trajectory(rng, kind, int(numbers[-1]) + 1, sway_rng)
    scene = random_scene(rng, kind, float(poses_all[-1, 2, 3]) + 2)
    return (int(h), int(w)), K, numbers, poses_all, scene


def render_sequence(rng: np.random.Generator, kind: str, n_frames: int, keep: int, every: int,
                    sway_rng: np.random.Generator | None = None):
    (h, w), K, numbers, poses_all, scene = sequence_camera_path_scene(rng, kind, n_frames, keep, every, sway_rng)
    for n in numbers:
        rgb, depth = scene.render(K, poses_all[n], h, w)
        yield int(n), rgb, depth, poses_all[n], K


def _render_one(job) -> tuple[str, str, dict[str, list[str]]]:
    tmp, cfg, i, kind = job
    seq = f"{i:05d}"
    test = i >= cfg.n_train_seqs
    n = cfg.test_frames_per_seq if test else cfg.frames_per_seq
    (tmp / seq).mkdir()
    if test:
        (tmp / seq / "depth").mkdir()
    pose_lines, stems = [], []
    # Version 7's camera sway has its own stream: the worlds and paths stay those of version 6.
    sway_rng = np.random.default_rng([cfg.seed, i, 7]) if cfg.version >= 7 else None
    for num, rgb, depth, pose, K in render_sequence(np.random.default_rng([cfg.seed, i]), kind, n,
                                                     cfg.keep, cfg.every, sway_rng):
        stem = f"{num:010d}"
        cv2.imwrite(str(tmp / seq / f"{stem}.png"), (rgb[..., ::-1] * 255 + 0.5).astype(np.uint8))
        if test:
            np.save(tmp / seq / "depth" / f"{stem}.npy", depth.astype(np.float32))
        pose_lines.append(stem + " " + " ".join(f"{v:.8f}" for v in pose.ravel()))
        stems.append(stem)
    np.savetxt(tmp / seq / "intrinsics.txt", K, fmt="%.6f")
    (tmp / seq / "poses.txt").write_text("\n".join(pose_lines) + "\n")
    if test:
        parts = {"test": stems}
    else:
        n_val = max(1, int(round(cfg.val_fraction * len(stems))))
        # Val frames keep a neighbour on both sides; two frames separate them from training.
        parts = {"train": stems[: len(stems) - n_val - 3], "val": stems[len(stems) - n_val - 1:-1]}
    return seq, kind, parts


BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@contextmanager
def one_blas_thread_per_process():
    """Spawned render processes start with one BLAS thread each (they read the environment at
    start-up): one process per core, each with a BLAS pool as large as the machine, spun 4 threads on
    2 cores and took 39 s instead of 22 s to render the default dataset, with the same bytes."""
    saved = {k: os.environ.get(k) for k in BLAS_THREAD_VARS}
    os.environ.update({k: "1" for k in BLAS_THREAD_VARS})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def generate(root: str | Path, cfg: SyntheticConfig | None = None) -> Path:
    """Render the dataset into ``root`` (atomically: into a temporary folder, then renamed)."""
    cfg = cfg or SyntheticConfig()
    root = Path(root)
    tmp = root.with_name(root.name + f".tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    rng = np.random.default_rng(cfg.seed)
    n_seqs = cfg.n_train_seqs + cfg.n_test_seqs
    kinds = ["driving" if rng.random() < cfg.driving_fraction else "natural" for _ in range(n_seqs)]
    # Both kinds in both splits, whatever the draw.
    kinds[0], kinds[1] = "natural", "driving"
    kinds[cfg.n_train_seqs], kinds[cfg.n_train_seqs + 1] = "natural", "driving"
    t0 = time.time()
    jobs = [(tmp, cfg, i, kind) for i, kind in enumerate(kinds)]
    workers = min(len(jobs), os.cpu_count() or 1)
    if workers > 1:
        # Sequences are independent and seeded by (seed, index): rendering them in parallel
        # gives the same bytes as rendering them in order.
        ctx = mp.get_context("spawn")
        with one_blas_thread_per_process(), ctx.Pool(workers) as pool:
            results = pool.map(_render_one, jobs)
    else:
        results = [_render_one(j) for j in jobs]
    splits: dict[str, dict[str, list[str]]] = {}
    for seq, kind, parts in results:
        for mode, lst in parts.items():
            for group in ("all", kind, seq):
                splits.setdefault(group, {}).setdefault(mode, []).extend(f"{seq} {s}" for s in lst)
    log.info("rendered %d sequences in %.1fs", len(jobs), time.time() - t0)
    (tmp / "categories.txt").write_text("\n".join("Driving" if k == "driving" else "Natural" for k in kinds) + "\n")
    for group, modes in splits.items():
        d = tmp / "splits" / group
        d.mkdir(parents=True, exist_ok=True)
        for mode, lines in modes.items():
            (d / f"{mode}_files.txt").write_text("\n".join(lines) + "\n")
    (tmp / "meta.yaml").write_text(yaml.safe_dump(asdict(cfg)))
    if root.exists():
        shutil.rmtree(root)
    os.replace(tmp, root)
    return root


def ensure_synthetic_dataset(root: str | Path, cfg: SyntheticConfig | None = None, **params) -> Path:
    """Generate on first use; reuse afterwards. A folder made with other parameters is an error.

    ``params`` are SyntheticConfig fields (as given by the Hydra config).
    """
    from kbr.io import file_lock

    cfg = cfg or SyntheticConfig(**params)
    root = Path(root)
    if (root / "meta.yaml").is_file():   # rendered: no lock needed (the folder may be read-only)
        return _ensure(root, cfg)
    # Concurrent first runs (a SLURM array, DDP ranks) wait for one render instead of racing it.
    with file_lock(root):
        return _ensure(root, cfg)


def _ensure(root: Path, cfg: SyntheticConfig) -> Path:
    meta = root / "meta.yaml"
    if meta.is_file():
        have = yaml.safe_load(meta.read_text())
        if have != asdict(cfg):
            raise ValueError(f"Synthetic dataset at '{root}' was generated with {have}, but the config asks "
                             f"for {asdict(cfg)}. Delete the folder or point data.root elsewhere.")
        return root
    if root.exists() and any(root.iterdir()):
        raise ValueError(f"'{root}' exists but has no meta.yaml: not a finished synthetic dataset. "
                         "Remove it (it may be an interrupted generation) or choose another data.root.")
    log.info("Generating the embedded synthetic dataset into %s (one-off, about 20 s on 2 cores)", root)
    t = time.time()
    generate(root, cfg)
    log.info("Synthetic dataset ready in %.1fs", time.time() - t)
    return root
