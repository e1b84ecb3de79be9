"""``kbr-prepare shards {slowtv,mannequin,kitti}``: a dataset root -> LitData shards that ``kbr.data.shards``
(SlowTV, the embedded synthetic dataset) and ``kbr.data.shard_datasets`` (Mannequin, KITTI) train from.

One litdata ``BinaryWriter`` per sequence (group g), frames in sequence then frame order, each item the
file's own encoded bytes (never re-encoded). A group is finished when ``groups/{g}.index.json`` (moved
there atomically after its chunks) exists: a rerun skips it; an unfinished group's leftover chunks are
removed and rewritten. The merged ``index.json`` and ``kbr_index.npz`` are written (temp + rename) only
after every frame was read back and checked: a folder with ``kbr_index.npz`` is complete and verified.

What each layout contributes (a ``Tree``):

- ``slowtv``: every ``<root>/<seq>/`` with ``intrinsics.txt``; K per sequence; ``splits/`` and
  ``categories.txt`` copied as they are;
- ``mannequin``: every frame of every sequence folder of ``<root>/{train,val}`` (supports reach +-5
  frames beyond the split's), shard sequences named ``<mode>/<seq>``; K per frame from each
  ``calibration.txt`` (optional keys ``frame_K``: fx fy cx cy per frame, NaN without an entry, and
  ``calib_error``: why a sequence's file could not be parsed, so the reader redraws as the file loader);
  the split files (the package's unless ``--splits``) copied to ``splits/{train,val}_files.txt``;
- ``kitti``: every frame of the camera folders (``<date>/<drive>_sync:<l|r>``, as KittiRawDataset) the
  split's train/val files name (supports are +-1 frame); no K (the reader derives it from the stored
  native shape, by its convention, as the file loader); split files copied to ``splits/<split>/``.

Mannequin and KITTI shards carry the optional key ``kind``; a folder without it holds SlowTV shards, so
SlowTV shard folders are unchanged and FORMAT_VERSION stays 1.
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
import zlib
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from kbr.data import kitti, mannequin
from kbr.data.intrinsics import INTRINSICS_FILE, UNKNOWN_MARKER, sequence_intrinsics
from kbr.data.shards import DATA_FORMAT, FORMAT_VERSION, INDEX_NAME, ShardFrames
from kbr.io import atomic_write_bytes, save_npz

os.environ.setdefault("LITDATA_DISABLE_VERSION_CHECK", "1")

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
DEFAULT_CHUNK_BYTES = 64_000_000
KINDS = ("slowtv", "mannequin", "kitti")
TRAIN_MODES = ("train", "val")   # the test split's ground truth is always read from the file tree


@dataclasses.dataclass
class Tree:
    """What a dataset root puts into the shards, besides the frames' bytes."""

    seqs: list[tuple[str, list[Path]]]   # shard sequence name, its frame files sorted by frame number
    K: np.ndarray                        # (S, 4, 4) per sequence; NaN where the reader derives K itself
    splits: dict[str, Path]              # file under <out>/splits/ -> the file copied there
    categories: Path | None = None       # copied to <out>/categories.txt and kept in the index
    extra: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)   # optional kbr_index.npz keys


def _frames(folder: Path, suffixes: tuple[str, ...], exact: bool = False) -> list[Path]:
    """A sequence folder's frames sorted by number. ``exact``: the suffix as the file loader spells it
    (Mannequin and KITTI build the path themselves, so a ".JPG" frame is absent to them)."""
    files = sorted((f for f in folder.iterdir() if (f.suffix if exact else f.suffix.lower()) in suffixes
                    and f.stem.isdigit()), key=lambda f: int(f.stem))
    if len({f.suffix for f in files}) > 1 or len({len(f.stem) for f in files}) > 1:
        raise ValueError(f"sequence '{folder}' mixes frame suffixes or stem widths: one of each per sequence")
    return files


def _root(root: Path) -> Path:
    if not root.is_dir():
        raise FileNotFoundError(f"dataset root '{root}' does not exist")
    return root


def slowtv_tree(root: Path) -> Tree:
    """Every ``<root>/<seq>/`` with ``intrinsics.txt`` (or the ``intrinsics_unknown`` marker of a
    ``--intrinsics learned`` build: NaN K) and frames, K per sequence, the root's splits/."""
    if not (_root(root) / "splits").is_dir():
        raise FileNotFoundError(f"'{root}' is not a SlowTV-layout root (no splits/ folder)")
    has_K = (INTRINSICS_FILE, UNKNOWN_MARKER)
    seqs = [(d.name, f) for d in sorted(p for p in root.iterdir() if p.is_dir() and any((p / n).is_file() for n in has_K))
            if (f := _frames(d, IMAGE_SUFFIXES))]
    if not seqs:
        raise FileNotFoundError(f"no sequence folders with intrinsics.txt (or {UNKNOWN_MARKER}) and frames under '{root}'")
    splits = {str(p.relative_to(root / "splits")): p for p in sorted((root / "splits").rglob("*")) if p.is_file()}
    cats = root / "categories.txt"
    return Tree(seqs, np.stack([sequence_intrinsics(root / s) for s, _ in seqs]), splits,
                cats if cats.is_file() else None)


def _split_files(splits_dir: Path, what: str) -> dict[str, Path]:
    """The train (required) and val split files of a split folder."""
    if not splits_dir.is_dir():
        raise FileNotFoundError(f"{what} split folder '{splits_dir}' does not exist")
    files = {m: splits_dir / f"{m}_files.txt" for m in TRAIN_MODES if (splits_dir / f"{m}_files.txt").is_file()}
    if "train" not in files:
        raise FileNotFoundError(f"missing {what} split file '{splits_dir / 'train_files.txt'}'")
    return files


def _split_items(split_file: Path, parse_line: Callable[[list[str]], tuple[str, str]],
                 expected: str) -> list[tuple[str, str]]:
    """(seq, stem) of a split file, parsed by the file loader's own rule."""
    items = []
    for n, line in enumerate(split_file.read_text().splitlines(), 1):
        if line.strip():
            try:
                items.append(parse_line(line.split()))
            except (ValueError, IndexError, KeyError):
                raise ValueError(f"{split_file}:{n}: expected '{expected}', got '{line}'") from None
    return items


def _check_named(split_file: Path, named: list[tuple[str, str]], seqs: list[tuple[str, list[Path]]], root: Path):
    """Every frame a split names is in the shards: else the dataset would refuse the shards later."""
    have = {(s, f.stem) for s, fr in seqs for f in fr}
    missing = [f"{s}/{st}" for s, st in named if (s, st) not in have]
    if missing:
        raise FileNotFoundError(f"split file '{split_file}' names {len(missing)} frames absent from '{root}', "
                                f"e.g. {missing[:3]}")


def _mannequin_K(folder: Path, frames: list[Path]) -> tuple[np.ndarray, str]:
    """(fx, fy, cx, cy) per frame (NaN without a calibration entry) and the calibration file's error, if any."""
    out = np.full((len(frames), 4), np.nan)
    try:
        calib = mannequin.read_calibration(folder / "calibration.txt")
    except (FileNotFoundError, ValueError) as e:   # the file loader redraws such a sequence's items: so will the shards
        return out, str(e)
    for i, f in enumerate(frames):
        if f.stem in calib:
            K = calib[f.stem]["K"]
            out[i] = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return out, ""


def mannequin_tree(root: Path, splits_dir: Path | None = None) -> Tree:
    """Every frame of every sequence of ``<root>/{train,val}``; per-frame K; the split files."""
    files = _split_files(splits_dir or mannequin.SPLITS_DIR, "Mannequin")
    if not (_root(root) / "train").is_dir():
        raise FileNotFoundError(f"'{root}' is not a Mannequin Challenge root (no train/ folder): expected "
                                "<root>/{train,val}/<seq>/<frame:05d>.jpg with <seq>/calibration.txt")
    seqs, Ks, notes = [], [], []
    for mode in files:
        if not (root / mode).is_dir():
            raise FileNotFoundError(f"Mannequin Challenge folder '{root / mode}' does not exist "
                                    f"(split file '{files[mode]}' names its frames)")
        for d in sorted(p for p in (root / mode).iterdir() if p.is_dir()):
            if frames := _frames(d, (".jpg",), exact=True):
                K, note = _mannequin_K(d, frames)
                seqs.append((f"{mode}/{d.name}", frames))
                Ks.append(K)
                notes.append(note)
    if not seqs:
        raise FileNotFoundError(f"no sequence folders with <frame:05d>.jpg frames under '{root}/train'")
    for mode, f in files.items():
        named = _split_items(f, mannequin.MannequinDataset._parse_line, "<seq> <stem>")
        _check_named(f, [(f"{mode}/{s}", st) for s, st in named], seqs, root)
    frame_K = np.concatenate(Ks)
    per_seq = np.tile(np.eye(4), (len(seqs), 1, 1))
    for q, K in enumerate(Ks):   # the first calibrated frame's K (the index wants one per sequence)
        ok = np.isfinite(K).all(1)
        per_seq[q, [0, 1, 0, 1], [0, 1, 2, 2]] = K[ok.argmax()] if ok.any() else np.nan
    return Tree(seqs, per_seq, {f"{m}_files.txt": p for m, p in files.items()},
                extra={"kind": np.array("mannequin"), "frame_K": frame_K, "calib_error": np.array(notes)})


def kitti_tree(root: Path, split: str = "eigen_benchmark", splits_dir: Path | None = None) -> Tree:
    """Every frame of the camera folders the split's train/val files name; native shapes, no K."""
    if splits_dir is None and not (kitti.SPLITS_DIR / split).is_dir():
        raise FileNotFoundError(f"no shipped KITTI split '{split}' (shipped: "
                                f"{sorted(p.name for p in kitti.SPLITS_DIR.iterdir())}); or give --splits DIR")
    name = splits_dir.name if splits_dir is not None else split
    files = _split_files(splits_dir or kitti.SPLITS_DIR / split, "KITTI")
    _root(root)
    named = {m: _split_items(f, kitti.KittiRawDataset._parse_line, "<date>/<drive>_sync <frame> <l|r>")
             for m, f in files.items()}
    cams = sorted({s for items in named.values() for s, _ in items})
    folders = {s: root / s.rsplit(":", 1)[0] / kitti.CAMERAS[s.rsplit(":", 1)[1]] / "data" for s in cams}
    absent = [str(p) for p in folders.values() if not p.is_dir()]
    if len(absent) == len(folders):
        raise FileNotFoundError(f"'{root}' is not a KITTI raw (synced) root: none of the {len(folders)} camera "
                                f"folders split '{name}' names exists, e.g. '{absent[0]}'")
    if absent:
        raise FileNotFoundError(f"{len(absent)} of the {len(folders)} camera folders split '{name}' names are "
                                f"missing under '{root}', e.g. {absent[:3]}")
    seqs = [(s, fr) for s in cams if (fr := _frames(folders[s], (".png",), exact=True))]
    for m, f in files.items():
        _check_named(f, named[m], seqs, root)
    return Tree(seqs, np.full((len(seqs), 4, 4), np.nan), {f"{name}/{m}_files.txt": p for m, p in files.items()},
                extra={"kind": np.array("kitti")})


def _group_done(groups: Path, g: int, seq: str, n: int) -> bool:
    try:
        json.loads((groups / f"{g}.index.json").read_text())
        with np.load(groups / f"{g}.kbr.npz") as z:
            # Records name their sequence and size (older ones do not): a changed tree rewrites the group.
            return "seq" not in z.files or (str(z["seq"]) == seq and int(z["n"]) == n)
    except (OSError, ValueError, KeyError):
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
    save_npz(groups / f"{g}.kbr.npz", crc=crc, shape=np.array(shape, np.int64), seq=np.array(seq),
             n=np.array(len(frames)))
    os.replace(out / f"{g}.index.json", groups / f"{g}.index.json")   # last: the group is finished
    return nbytes


def _drop_groups_from(out: Path, n_groups: int) -> None:
    """Remove the chunks and records of groups >= n_groups: left by an earlier run over a larger tree."""
    for f in [*out.glob("chunk-*-*.bin"), *(out / "groups").glob("*.*")]:
        g = f.name.split("-")[1] if f.name.startswith("chunk-") else f.name.split(".")[0]
        if g.isdigit() and int(g) >= n_groups:
            f.unlink(missing_ok=True)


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
    if "frame_K" in kbr and len(kbr["frame_K"]) != n_frames:
        raise RuntimeError(f"{INDEX_NAME}: frame_K has {len(kbr['frame_K'])} rows for {n_frames} frames")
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


def _copy_splits(out: Path, splits: dict[str, Path]) -> None:
    """The split files into <out>/splits/, replaced as a whole (temp folder + rename)."""
    tmp = out / f"splits.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    for rel, src in splits.items():
        (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, tmp / rel)
    tmp.mkdir(exist_ok=True)
    shutil.rmtree(out / "splits", ignore_errors=True)
    os.replace(tmp, out / "splits")


def read_tree(kind: str, root: Path, split: str | None = None, splits_dir: Path | None = None) -> Tree:
    """The ``Tree`` of a ``kind`` layout root (``split``: KITTI only; ``splits_dir``: Mannequin, KITTI)."""
    if kind not in KINDS:
        raise ValueError(f"unknown dataset layout '{kind}': expected one of {list(KINDS)}")
    if kind == "slowtv":
        if split or splits_dir:
            raise ValueError("a SlowTV root holds its own splits/: --split and --splits are for mannequin and kitti")
        return slowtv_tree(root)
    if split and splits_dir:
        raise ValueError(f"give --split (a shipped split) or --splits (a folder: '{splits_dir}'), not both")
    if kind == "mannequin":
        if split:
            raise ValueError("Mannequin has one split (the package's, or --splits DIR): --split is for kitti")
        return mannequin_tree(root, splits_dir)
    return kitti_tree(root, split or "eigen_benchmark", splits_dir)


def write_shards(root: str | Path, out: str | Path, chunk_bytes: int = DEFAULT_CHUNK_BYTES, kind: str = "slowtv",
                 split: str | None = None, splits_dir: str | Path | None = None) -> dict:
    """Write (or resume) the shards of a ``kind`` layout ``root`` into the local folder ``out``."""
    t0 = time.perf_counter()
    root, out = Path(root), Path(out)
    tree = read_tree(kind, root, split, Path(splits_dir) if splits_dir else None)
    seqs = tree.seqs
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"output '{out}' exists and is not a folder")
    os.environ.pop("DATA_OPTIMIZER_GLOBAL_RANK", None)   # it would override the writers' ranks
    (out / "groups").mkdir(parents=True, exist_ok=True)
    for f in (out / INDEX_NAME, out / "index.json"):
        f.unlink(missing_ok=True)   # written again last; litdata's writer refuses a folder with index.json
    written = resumed = 0
    tree_bytes = 0
    for g, (seq, frames) in enumerate(seqs):
        if _group_done(out / "groups", g, seq, len(frames)):
            resumed += 1
        else:
            write_group(out, g, seq, frames, chunk_bytes)
            written += 1
        tree_bytes += sum(f.stat().st_size for f in frames)
    _drop_groups_from(out, len(seqs))
    index = merge_index(out, len(seqs))
    shapes = []
    for g in range(len(seqs)):
        with np.load(out / "groups" / f"{g}.kbr.npz") as z:
            shapes.append((z["shape"], z["crc"]))
    cats = tree.categories
    sizes = np.array([int(c["chunk_size"]) for c in index["chunks"]], np.int64)
    kbr = dict(
        version=np.array(FORMAT_VERSION), seqs=np.array([s for s, _ in seqs]),
        seq_start=np.concatenate([[0], np.cumsum([len(f) for _, f in seqs])]).astype(np.int64),
        stems=np.concatenate([[int(f.stem) for f in fr] for _, fr in seqs]).astype(np.int64),
        widths=np.array([len(fr[0].stem) for _, fr in seqs], np.int64),
        exts=np.array([fr[0].suffix for _, fr in seqs]),
        shapes=np.stack([s for s, _ in shapes]).astype(np.int64),
        K=tree.K.astype(np.float64),
        crc=np.concatenate([c for _, c in shapes]).astype(np.uint32),
        chunk_start=np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        chunk_bytes=np.array([int(c["chunk_bytes"]) for c in index["chunks"]], np.int64),
        chunk_files=np.array([c["filename"] for c in index["chunks"]]),
        categories=np.array(cats.read_text() if cats else ""), **tree.extra)
    # Split files and categories travel with the shards: training needs nothing from the file tree.
    _copy_splits(out, tree.splits)
    if cats:
        atomic_write_bytes(out / "categories.txt", cats.read_bytes())
    n_frames = sum(len(f) for _, f in seqs)
    verify(out, index, kbr, n_frames)
    save_npz(out / INDEX_NAME, **kbr)   # last: the folder is complete and verified
    seconds = time.perf_counter() - t0
    shard_bytes = int(kbr["chunk_bytes"].sum())
    return {"frames": n_frames, "sequences": len(seqs), "written": written, "resumed": resumed,
            "bytes": shard_bytes, "tree_bytes": tree_bytes, "chunks": len(sizes), "seconds": seconds,
            "mb_per_s": shard_bytes / 1e6 / max(seconds, 1e-9)}
