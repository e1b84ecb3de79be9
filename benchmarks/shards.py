#!/usr/bin/env python
"""Shards against files (docs/data.md#files-or-shards): the per-worker loading rate at the paper's
sizes, the bytes a sample reads, the cost of the shard copy, and the start-up of a loader over a
large index.

    python benchmarks/shards.py [--workers 1 2] [--batches 12] [--rounds 3] [--startup-frames 1000000] [--json] [--out F]
    python benchmarks/shards.py --quick          # a smoke run: its numbers mean nothing

- ``rate``: the ``slowtv_jpg`` case of benchmarks/data_loading.py (720x1280 JPEG q95, AR-Aug, flips,
  jitter, randomised supports, the datamodule's sampler), once from the file tree and once from its
  shards (``kbr-prepare shards``), and once from the same shards behind a ``file://`` URL read through
  the node cache (emptied before each round, so every chunk is copied once: the first epoch on a node),
  in samples/s per worker; the three alternate for ``--rounds`` rounds and the median is reported (the
  rounds share the machine's noise);
- ``bytes``: per sample, what ``read()`` returns to the process (``rchar`` of /proc/self/io) with no
  worker, and the encoded bytes of its three frames (what the shards memory-map instead of reading);
- ``copy``: time and size of the shard copy against the file tree;
- ``startup``: a SlowTV-layout tree of N tiny frames (1000 per sequence, hard links to one 8x8 PNG
  per sequence) and its shards; in a fresh process each: the time to build the training dataset and load
  its first sample, the resident memory it adds, and its pickled size (what a spawned worker receives).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import data_loading as dl  # noqa: E402  (the same fixture, dataset settings and sampler)
from bench_io import emit  # noqa: E402

FRAMES_PER_SEQ_STARTUP = 1000


def jpg_tree(fixture: Path, out: Path) -> Path:
    """The fixture's JPEG frames only (hard links), so the file loader and the shards read the same files."""
    if (out / "done").is_file():
        return out
    shutil.rmtree(out, ignore_errors=True)
    for seq in sorted(p for p in fixture.iterdir() if p.is_dir() and p.name != "splits"):
        (out / seq.name).mkdir(parents=True)
        for f in seq.iterdir():
            if f.suffix in (".jpg", ".txt"):
                os.link(f, out / seq.name / f.name)
    shutil.copytree(fixture / "splits", out / "splits")
    shutil.copy(fixture / "categories.txt", out / "categories.txt")
    (out / "done").write_text("ok\n")
    return out


def shard_dataset(shards, like, shard_options: dict | None = None):
    from kbr.data.shards import SlowTVShardDataset

    ds = SlowTVShardDataset(shards, shard_options=shard_options, split="all", mode="train", shape=like.shape, val_shape=(384, 640),
                            convention="official", randomize_supports=True, augment=like.augment,
                            max_offset={"natural": 5, "underwater": 5, "driving": 1}, name="slow_tv")
    ds.ar_aug = like.ar_aug
    return ds


def rchar() -> int:
    for line in Path("/proc/self/io").read_text().splitlines():
        if line.startswith("rchar:"):
            return int(line.split()[1])
    return 0


def bytes_per_sample(ds, n: int) -> float:
    import torch

    ds[(0, 0, None)]                       # open the reader, build the jitter module
    torch.set_num_threads(1)
    before = rchar()
    for i in range(n):
        ds[(i % len(ds), i, None)]
    return (rchar() - before) / n


def copy_cost(root: Path, shards: Path) -> dict:
    from kbr.data.shard_writer import write_shards

    shutil.rmtree(shards, ignore_errors=True)
    s = write_shards(root, shards)
    return {"frames": s["frames"], "tree_mb": s["tree_bytes"] / 1e6, "shard_mb": s["bytes"] / 1e6,
            "chunks": s["chunks"], "seconds": s["seconds"], "mb_per_s": s["mb_per_s"]}


def rates(datasets: dict, workers: list[int], batches: int, rounds: int, node_cache: Path) -> dict:
    """Per kind, per worker count: the median over alternating rounds (and every round's rate)."""
    runs: dict = {kind: {w: [] for w in workers} for kind in datasets}
    for _ in range(rounds):
        for w in workers:
            for kind, ds in datasets.items():
                if kind == "url":
                    for f in node_cache.glob("chunk-*.bin"):
                        f.unlink()
                runs[kind][w].append(dl.loader_rate(ds, w, batches)["samples_per_s_per_worker"])
    return {kind: [{"workers": w, "samples_per_s_per_worker": float(np.median(r)), "rounds": r}
                   for w, r in per.items()] for kind, per in runs.items()}


# --- start-up over a large index ----------------------------------------------------------------
def tiny_tree(root: Path, n_frames: int) -> Path:
    import cv2

    if (root / "done").is_file():
        return root
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    one = root / "frame.png"
    cv2.imwrite(str(one), np.full((8, 8, 3), 127, np.uint8))
    lines, n_seq = [], -(-n_frames // FRAMES_PER_SEQ_STARTUP)
    K = np.array([[6.4, 0, 3.5, 0], [0, 6.4, 3.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    for s in range(n_seq):
        seq = root / f"{s:05d}"
        seq.mkdir()
        n = min(FRAMES_PER_SEQ_STARTUP, n_frames - s * FRAMES_PER_SEQ_STARTUP)
        first = seq / f"{0:010d}.png"
        shutil.copy(one, first)                 # ext4 allows 65000 links per file: one source per sequence
        for j in range(1, n):
            os.link(first, seq / f"{j:010d}.png")
        np.savetxt(seq / "intrinsics.txt", K)
        lines += [f"{s:05d} {j:010d}" for j in range(1, n - 1)]
    (root / "categories.txt").write_text("\n".join("Natural" for _ in range(n_seq)) + "\n")
    (root / "splits" / "all").mkdir(parents=True)
    (root / "splits" / "all" / "train_files.txt").write_text("\n".join(lines) + "\n")
    one.unlink()
    (root / "done").write_text("ok\n")
    return root


STARTUP_CHILD = r"""
import json, pickle, resource, sys, time
from pathlib import Path
import kbr.data.base, kbr.data.shards, kbr.augment
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * 4096
base = rss()
t0 = time.perf_counter()
kind, path = sys.argv[1], sys.argv[2]
kw = dict(split="all", mode="train", shape=(8, 8), convention="official", max_offset=1)
ds = kbr.data.base.SlowTVDataset(path, **kw) if kind == "files" else kbr.data.shards.SlowTVShardDataset(path, **kw)
t1 = time.perf_counter()
ds[(len(ds) // 2, 0, None)]
t2 = time.perf_counter()
print(json.dumps({"items": len(ds), "build_s": t1 - t0, "first_sample_s": t2 - t1, "rss_mb": (rss() - base) / 1e6,
                  "pickled_mb": len(pickle.dumps(ds)) / 1e6}))
"""


def startup(kind: str, path: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(dl.ROOT), LITDATA_DISABLE_VERSION_CHECK="1")
    r = subprocess.run([sys.executable, "-c", STARTUP_CHILD, kind, str(path)], capture_output=True, text=True,
                       env=env, timeout=1800, check=False)
    if r.returncode != 0:
        raise RuntimeError(f"start-up child ({kind}) failed: {r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="shards.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workers", nargs="+", type=int, default=[1, 2], help="loader workers (default: 1 2)")
    p.add_argument("--batches", type=int, default=12, help="timed batches of 4 per rate (default: 12)")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds of files, shards, URL (default: 3)")
    p.add_argument("--byte-samples", type=int, default=12, help="samples for the bytes per sample (default: 12)")
    p.add_argument("--startup-frames", type=int, default=1_000_000,
                   help="frames of the start-up index; 0: skip (default: 1000000)")
    p.add_argument("--texture", choices=("render", "noise"), default="noise",
                   help="fixture frames (default: noise, as fast to make and as large as rendered ones)")
    p.add_argument("--cache-dir", type=Path, default=Path(tempfile.gettempdir()) / "kbr_bench_shards",
                   help="fixtures and shards, made once and reused (default: a folder in the temp dir)")
    p.add_argument("--quick", action="store_true", help="smoke run: 1 worker, 1 batch, 2 samples, 5000 frames")
    p.add_argument("--json", action="store_true", help="print the results as JSON after the tables")
    p.add_argument("--out", type=Path, help="also write the JSON to this file (default: none)")
    a = p.parse_args(argv)
    if a.quick:
        a.workers, a.batches, a.rounds, a.byte_samples = [1], 1, 1, 2
        a.startup_frames = min(a.startup_frames, 5000)
    os.environ.setdefault("LITDATA_DISABLE_VERSION_CHECK", "1")
    cache = a.cache_dir
    root = jpg_tree(dl.ensure_fixture(cache, "slow_tv", a.texture), cache / "slowtv_jpg_only")
    res: dict = {"copy": copy_cost(root, cache / "slowtv_jpg_shards")}
    files = dl.build_dataset("slowtv_jpg", root)
    shards = shard_dataset(cache / "slowtv_jpg_shards", files)
    from kbr.data.shard_store import publish

    bucket, node_cache = cache / "slowtv_jpg_bucket", cache / "slowtv_jpg_node_cache"
    shutil.rmtree(bucket, ignore_errors=True)
    publish(cache / "slowtv_jpg_shards", f"file://{bucket}")
    url = shard_dataset(f"file://{bucket}", files, {"cache_dir": node_cache})
    res["rate"] = rates({"files": files, "shards": shards, "url": url}, a.workers, a.batches, a.rounds, node_cache)
    frame_bytes = np.mean([f.stat().st_size for f in root.glob("*/*.jpg")])
    res["bytes"] = {"encoded_per_sample": 3 * frame_bytes,
                    "rchar_files": bytes_per_sample(files, a.byte_samples),
                    "rchar_shards": bytes_per_sample(shards, a.byte_samples)}
    if a.startup_frames:
        t0 = time.perf_counter()
        tree = tiny_tree(cache / f"tiny_{a.startup_frames}", a.startup_frames)
        made = time.perf_counter() - t0
        big = cache / f"tiny_{a.startup_frames}_shards"
        if not (big / "kbr_index.npz").is_file():
            from kbr.data.shard_writer import write_shards

            write_shards(tree, big)
        res["startup"] = {"frames": a.startup_frames, "tree_s": made,
                          "files": startup("files", tree), "shards": startup("shards", big)}
    print_tables(res)
    emit(res, a.json, a.out)
    return 0


def print_tables(res: dict) -> None:
    c = res["copy"]
    print(f"shard copy: {c['frames']} frames, tree {c['tree_mb']:.1f} MB -> shards {c['shard_mb']:.1f} MB in "
          f"{c['chunks']} chunks, {c['seconds']:.1f} s ({c['mb_per_s']:.0f} MB/s)")
    print("samples/s per worker (slowtv_jpg, 720p, AR-Aug):")
    for kind, rows in res["rate"].items():
        print(f"  {kind:<7}" + "  ".join(f"{r['workers']} worker(s): {r['samples_per_s_per_worker']:.2f} (rounds "
                                         + " ".join(f"{v:.2f}" for v in r["rounds"]) + ")" for r in rows))
    b = res["bytes"]
    print(f"bytes per sample: encoded frames {b['encoded_per_sample'] / 1e3:.0f} kB; read() files "
          f"{b['rchar_files'] / 1e3:.0f} kB, shards {b['rchar_shards'] / 1e3:.0f} kB (mmap)")
    if "startup" in res:
        s = res["startup"]
        for kind in ("files", "shards"):
            r = s[kind]
            print(f"start-up, {s['frames']} frames, {kind:<6}: {r['items']} items, build {r['build_s']:.2f} s, first "
                  f"sample {r['first_sample_s']:.3f} s, +{r['rss_mb']:.0f} MB resident, pickled {r['pickled_mb']:.0f} MB")


if __name__ == "__main__":
    sys.exit(main())
