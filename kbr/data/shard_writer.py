"""``kbr-prepare shards slowtv``: a SlowTV-layout root (the embedded synthetic dataset included) -> LitData
shards that ``kbr.data.shards`` trains from (the format is described there).

One litdata ``BinaryWriter`` per sequence (group g), frames in sequence then frame order, each item the
file's own encoded bytes (never re-encoded). A group is finished when ``groups/{g}.index.json`` (moved
there atomically after its chunks) exists: a rerun skips it; an unfinished group's leftover chunks are
removed and rewritten. The merged ``index.json`` and ``kbr_index.npz`` are written (temp + rename) only
after every frame was read back and checked: a folder with ``kbr_index.npz`` is complete and verified.
"""
from __future__ import annotations

import json
import os
import shutil
import time
import zlib
from pathlib import Path

import cv2
import numpy as np

from kbr.data.base import read_intrinsics
from kbr.io import atomic_write_bytes, save_npz
from kbr.data.shards import DATA_FORMAT, FORMAT_VERSION, INDEX_NAME, ShardFrames

os.environ.setdefault("LITDATA_DISABLE_VERSION_CHECK", "1")

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
DEFAULT_CHUNK_BYTES = 64_000_000


def slowtv_sequences(root: Path) -> list[tuple[str, list[Path]]]:
    """(sequence, frame files sorted by frame number) of a SlowTV-layout root."""
    if not root.is_dir():
        raise FileNotFoundError(f"dataset root '{root}' does not exist")
    if not (root / "splits").is_dir():
        raise FileNotFoundError(f"'{root}' is not a SlowTV-layout root (no splits/ folder)")
    seqs = []
    for d in sorted(p for p in root.iterdir() if p.is_dir() and (p / "intrinsics.txt").is_file()):
        frames = sorted((f for f in d.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and f.stem.isdigit()),
                        key=lambda f: int(f.stem))
        if frames:
            seqs.append((d.name, frames))
    if not seqs:
        raise FileNotFoundError(f"no sequence folders with intrinsics.txt and frames under '{root}'")
    for seq, frames in seqs:
        if len({f.suffix for f in frames}) != 1 or len({len(f.stem) for f in frames}) != 1:
            raise ValueError(f"sequence '{root / seq}' mixes frame suffixes or stem widths: one of each per sequence")
    return seqs


def _group_done(groups: Path, g: int) -> bool:
    try:
        json.loads((groups / f"{g}.index.json").read_text())
        np.load(groups / f"{g}.kbr.npz").close()
        return True
    except (OSError, ValueError):
        return False


def write_group(out: Path, g: int, seq: str, frames: list[Path], chunk_bytes: int) -> int:
    """Write one sequence's chunks; returns the bytes of its frames."""
    from litdata.streaming.writer import BinaryWriter

    groups = out / "groups"
    for f in [*out.glob(f"chunk-{g}-*.bin"), out / f"{g}.index.json"]:
        f.unlink(missing_ok=True)   # an interrupted earlier try
    w = BinaryWriter(str(out), chunk_bytes=chunk_bytes)
    w._rank = g   # chunk-{g}-{i}.bin and {g}.index.json, as litdata's DataProcessor names its workers' files
    crc, nbytes, shape = np.zeros(len(frames), np.uint32), 0, None
    for i, f in enumerate(frames):
        data = f.read_bytes()
        if shape is None:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                raise ValueError(f"unreadable frame '{f}'")
            shape = img.shape[:2]
        crc[i] = zlib.crc32(data)
        nbytes += len(data)
        w.add_item(i, {"key": f"{seq}/{f.stem}", "data": np.frombuffer(data, np.uint8)})
    w.done()
    save_npz(groups / f"{g}.kbr.npz", crc=crc, shape=np.array(shape, np.int64))
    os.replace(out / f"{g}.index.json", groups / f"{g}.index.json")   # last: the group is finished
    return nbytes


def merge_index(out: Path, n_groups: int) -> dict:
    """litdata's index.json from the groups' indexes in group order (as ``_merge_no_wait``, but keeping
    the group files, the resume record), written atomically."""
    from litdata.streaming.writer import _config_body, fuse_schema_json

    chunks, config = [], None
    for g in range(n_groups):
        data = json.loads((out / "groups" / f"{g}.index.json").read_text())
        if config is None:
            config = data["config"]
        elif _config_body(config) != _config_body(data["config"]):
            raise RuntimeError(f"group {g}'s litdata config differs from group 0's: {data['config']} vs {config}")
        else:
            config["types"] = fuse_schema_json(config.get("types"), data["config"].get("types"))
        chunks.extend(data["chunks"])
    index = {"chunks": chunks, "config": config, "updated_at": str(time.time())}
    atomic_write_bytes(out / "index.json", json.dumps(index, sort_keys=True).encode())
    return index


def verify(out: Path, index: dict, kbr: dict, n_frames: int) -> None:
    """Counts, litdata's item format, every chunk's size and header item count, and every frame's key
    and CRC32 read back through the training reader. RuntimeError on the first problem."""
    fmt = index["config"]["data_format"]
    if fmt != DATA_FORMAT:
        raise RuntimeError(f"litdata stored the items as {fmt}, expected {DATA_FORMAT}")
    total = sum(int(c["chunk_size"]) for c in index["chunks"])
    if total != n_frames or len(kbr["stems"]) != n_frames:
        raise RuntimeError(f"the shards hold {total} frames, the file tree {n_frames}")
    for c in index["chunks"]:
        p = out / c["filename"]
        if p.stat().st_size != int(c["chunk_bytes"]):
            raise RuntimeError(f"chunk '{p}' has {p.stat().st_size} bytes, index.json says {c['chunk_bytes']}")
        with open(p, "rb") as f:
            n = int(np.frombuffer(f.read(4), np.uint32)[0])
        if n != int(c["chunk_size"]):
            raise RuntimeError(f"chunk '{p}' header counts {n} items, index.json {c['chunk_size']}")
    frames = ShardFrames(out, index=kbr)
    for q, seq in enumerate(frames.seqs):
        w = int(frames.widths[q])
        for st in frames.stems[frames.seq_start[q]:frames.seq_start[q + 1]]:
            frames.read(seq, f"{int(st):0{w}d}")   # FrameError on a bad key, chunk or CRC


def write_shards(root: str | Path, out: str | Path, chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> dict:
    """Write (or resume) the shards of a SlowTV-layout ``root`` into the local folder ``out``."""
    t0 = time.perf_counter()
    root, out = Path(root), Path(out)
    seqs = slowtv_sequences(root)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"output '{out}' exists and is not a folder")
    os.environ.pop("DATA_OPTIMIZER_GLOBAL_RANK", None)   # it would override the writers' ranks
    (out / "groups").mkdir(parents=True, exist_ok=True)
    for f in (out / INDEX_NAME, out / "index.json"):
        f.unlink(missing_ok=True)   # written again last; litdata's writer refuses a folder with index.json
    written = resumed = 0
    tree_bytes = 0
    for g, (seq, frames) in enumerate(seqs):
        if _group_done(out / "groups", g):
            resumed += 1
        else:
            write_group(out, g, seq, frames, chunk_bytes)
            written += 1
        tree_bytes += sum(f.stat().st_size for f in frames)
    index = merge_index(out, len(seqs))
    groups = [np.load(out / "groups" / f"{g}.kbr.npz") for g in range(len(seqs))]
    cats = root / "categories.txt"
    sizes = np.array([int(c["chunk_size"]) for c in index["chunks"]], np.int64)
    kbr = dict(
        version=np.array(FORMAT_VERSION), seqs=np.array([s for s, _ in seqs]),
        seq_start=np.concatenate([[0], np.cumsum([len(f) for _, f in seqs])]).astype(np.int64),
        stems=np.concatenate([[int(f.stem) for f in fr] for _, fr in seqs]).astype(np.int64),
        widths=np.array([len(fr[0].stem) for _, fr in seqs], np.int64),
        exts=np.array([fr[0].suffix for _, fr in seqs]),
        shapes=np.stack([z["shape"] for z in groups]).astype(np.int64),
        K=np.stack([read_intrinsics(root / s / "intrinsics.txt") for s, _ in seqs]),
        crc=np.concatenate([z["crc"] for z in groups]).astype(np.uint32),
        chunk_start=np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        chunk_bytes=np.array([int(c["chunk_bytes"]) for c in index["chunks"]], np.int64),
        chunk_files=np.array([c["filename"] for c in index["chunks"]]),
        categories=np.array(cats.read_text() if cats.is_file() else ""))
    # Split files and categories travel with the shards: training needs nothing from the file tree.
    tmp = out / f"splits.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(root / "splits", tmp)
    shutil.rmtree(out / "splits", ignore_errors=True)
    os.replace(tmp, out / "splits")
    if cats.is_file():
        atomic_write_bytes(out / "categories.txt", cats.read_bytes())
    n_frames = sum(len(f) for _, f in seqs)
    verify(out, index, kbr, n_frames)
    save_npz(out / INDEX_NAME, **kbr)   # last: the folder is complete and verified
    seconds = time.perf_counter() - t0
    shard_bytes = int(kbr["chunk_bytes"].sum())
    return {"frames": n_frames, "sequences": len(seqs), "written": written, "resumed": resumed,
            "bytes": shard_bytes, "tree_bytes": tree_bytes, "chunks": len(sizes), "seconds": seconds,
            "mb_per_s": shard_bytes / 1e6 / max(seconds, 1e-9)}
