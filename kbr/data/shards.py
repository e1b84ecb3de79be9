"""Training frames from LitData shards (``kbr-prepare shards``) instead of one file per frame.

A shard folder holds litdata chunks (``chunk-<group>-<i>.bin``, one group per sequence, frames in
sequence then frame order, each item ``{"key": "<seq>/<stem>", "data": <the file's own bytes>}``),
litdata's ``index.json`` and our ``kbr_index.npz``: sequence names, per-sequence start offsets,
integer stems sorted per sequence, chunk start offsets, native (h, w), intrinsics, a CRC32 per frame,
plus copies of ``splits/`` and ``categories.txt``. Training from it needs nothing from the file tree.

``SlowTVShardDataset`` is ``SlowTVDataset`` with the frame hooks (``read_frame``, ``has_frame``,
``native_shape``) answered from the shards, so sampling, supports, flips, jitter, AR-Aug and redraws
are the file loader's own code. litdata's ``BinaryReader`` is opened lazily in each worker process
(keyed by ``os.getpid()``) and reads memory-mapped chunks; any chunk problem (missing, truncated,
bad header, CRC mismatch) is a ``FrameError`` naming the chunk file, so the item is redrawn and counted.
"""
from __future__ import annotations

import os
import time
import zlib
from array import array
from pathlib import Path

import cv2
import numpy as np

from kbr.data.base import REDUCED_FLAGS, FrameError, SlowTVDataset, VideoDataset
from kbr.data.shard_store import ChunkCache, is_url

os.environ.setdefault("LITDATA_DISABLE_VERSION_CHECK", "1")

INDEX_NAME = "kbr_index.npz"
FORMAT_VERSION = 1
DATA_FORMAT = ["str", "no_header_numpy:4"]   # what litdata must record for our items (no Arrow, no pickle)


#: kbr_index.npz keys every layout writes (kbr.data.shard_writer)
COMMON_KEYS = frozenset({"version", "kind", "seqs", "seq_start", "stems", "widths", "exts", "shapes", "chunk_start",
                         "chunk_bytes", "chunk_files", "crc", "K", "categories"})


def load_index(folder: str | Path) -> dict[str, np.ndarray]:
    """``kbr_index.npz`` of a shard folder, checked; FileNotFoundError naming what is missing."""
    folder = Path(folder)
    path = folder / INDEX_NAME
    if not path.is_file() or not (folder / "index.json").is_file():
        raise FileNotFoundError(f"'{folder}' is not a finished shard folder (no {INDEX_NAME} or index.json): "
                                "write it with kbr-prepare shards DATASET --root ROOT --out DIR")
    with np.load(path, allow_pickle=False) as z:
        idx = {k: z[k] for k in z.files}
    if int(idx["version"]) != FORMAT_VERSION:
        raise ValueError(f"'{path}' has shard format {int(idx['version'])}, this code reads {FORMAT_VERSION}: "
                         "rewrite it with kbr-prepare shards")
    return idx


class ShardFrames:
    """(seq, stem) -> encoded bytes from a shard folder or URL. Picklable; the litdata reader is opened on
    first use in each process, never in ``__init__`` (a reader's mmap and threads do not survive a fork).

    ``location``: a local folder, read in place, or a URL read through a node-local ``ChunkCache``
    (``cache_dir``, ``cache_bytes``; kbr.data.shard_store). A frame that reads back wrong (missing or
    short chunk, bad header, CRC mismatch) is retried ``retries`` times, the chunk re-opened (and, from a
    URL, downloaded again) with a growing pause, before the FrameError that makes the loader redraw it.
    """

    #: chunks each process keeps memory-mapped (litdata unmaps all but this many; 1 by default, which
    #: re-maps on almost every random read)
    MAPPED_CHUNKS = 16

    def __init__(self, location: str | Path, index: dict[str, np.ndarray] | None = None, cache_dir=None,
                 cache_bytes: int = 50 * 2 ** 30, retries: int = 2, retry_wait_s: float = 0.05,
                 storage_options: dict | None = None):
        self.location = str(location)
        self.cache = None
        if is_url(location):
            self.cache = ChunkCache(self.location, cache_dir, cache_bytes, storage_options)
            self.folder = self.cache.sync_metadata()
        else:
            self.folder = Path(location)
        idx = load_index(self.folder) if index is None else index
        self.seqs = [str(s) for s in idx["seqs"]]
        self.seq_id = {s: q for q, s in enumerate(self.seqs)}
        self.seq_start, self.stems = idx["seq_start"], idx["stems"]
        self.widths, self.exts, self.shapes = idx["widths"], idx["exts"], idx["shapes"]
        self.chunk_start, self.chunk_bytes = idx["chunk_start"], idx["chunk_bytes"]
        self.chunk_files = [str(f) for f in idx["chunk_files"]]
        self.crc, self.K = idx["crc"], idx["K"]
        self.categories = str(idx["categories"])
        self.kind = str(idx["kind"]) if "kind" in idx else "slowtv"   # SlowTV shards predate the key
        # The keys only some layouts have (Mannequin's per-frame K...), for kbr.data.shard_datasets.
        self.extra = {k: v for k, v in idx.items() if k not in COMMON_KEYS}
        self.retries, self.retry_wait_s = int(retries), float(retry_wait_s)
        self.n_retries = 0   # reads that failed and were tried again, in this process
        self._reader, self._pid, self._chunked_index = None, None, None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_reader"], state["_pid"], state["_chunked_index"] = None, None, None
        return state

    def __len__(self) -> int:
        return len(self.stems)

    def lookup(self, seq: str, stem: str) -> int:
        """Global frame index, or -1 when the shards do not hold that frame."""
        q = self.seq_id.get(seq)
        if q is None or not stem.isdigit() or len(stem) != int(self.widths[q]):
            return -1
        a, b = int(self.seq_start[q]), int(self.seq_start[q + 1])
        j = a + int(np.searchsorted(self.stems[a:b], int(stem)))
        return j if j < b and int(self.stems[j]) == int(stem) else -1

    def chunk_of(self, g: int) -> int:
        return int(np.searchsorted(self.chunk_start, g, side="right")) - 1

    def _open(self):
        from litdata.streaming.item_loader import PyTreeLoader
        from litdata.streaming.reader import BinaryReader
        from litdata.streaming.sampler import ChunkedIndex

        loader = PyTreeLoader(batch_decode=0)
        reader = BinaryReader(str(self.folder), item_loader=loader)
        cfg = reader._try_load_config()
        if cfg is None or len(cfg.intervals) != len(self.chunk_files):
            raise FrameError(f"shard folder '{self.location}': index.json does not match {INDEX_NAME}",
                             source=f"{self.location}/index.json")
        reader.enable_mmap_for_chunks(set(range(len(self.chunk_files))))
        loader.set_posix_fast(True, keep=self.MAPPED_CHUNKS, willneed=False)
        self._reader, self._pid, self._chunked_index = reader, os.getpid(), ChunkedIndex

    def read(self, seq: str, stem: str) -> np.ndarray:
        """The frame's encoded bytes (uint8), CRC-checked; FrameError naming the chunk once the retries
        are spent."""
        g = self.lookup(seq, stem)
        if g < 0:
            raise FrameError(f"frame {seq}/{stem} is not in the shards '{self.location}'", source=f"{self.location}: {seq}")
        c = self.chunk_of(g)
        for attempt in range(self.retries):
            try:
                return self._read(seq, stem, g, c)
            except FrameError:
                self.n_retries += 1
                # A transient fault (a file system hiccup, a chunk being replaced, a bad download):
                # forget the mapping (and the cached copy), wait, and read again.
                self._reader, self._pid = None, None
                if self.cache is not None:
                    self.cache.discard(self.chunk_files[c])
                time.sleep(self.retry_wait_s * 2 ** attempt)
        return self._read(seq, stem, g, c)   # the last try: its FrameError makes the loader redraw

    def _read(self, seq: str, stem: str, g: int, c: int) -> np.ndarray:
        name, size = self.chunk_files[c], int(self.chunk_bytes[c])
        where = f"{self.location}/{name}"
        if self.cache is not None:
            try:
                path = self.cache.chunk(name, size)
            except Exception as e:   # fsspec raises its backends' own errors
                raise FrameError(f"cannot fetch chunk '{where}' (frame {seq}/{stem}): {type(e).__name__}: {e}",
                                 source=where) from None
        else:
            path = self.folder / name
        # Checked here, not left to litdata: it polls a missing or short chunk for 2 s, then raises.
        try:
            got = os.stat(path).st_size
        except OSError:
            raise FrameError(f"missing chunk '{where}' (frame {seq}/{stem})", source=where) from None
        if got < size:
            raise FrameError(f"truncated chunk '{where}': {got} of {size} bytes (frame {seq}/{stem})", source=where)
        if self._pid != os.getpid():
            self._open()
        try:
            item = self._reader.read(self._chunked_index(index=g, chunk_index=c))
            key, data = item["key"], np.frombuffer(item["data"], np.uint8)
        except Exception as e:   # ChunkWaitTimeoutError (a FileNotFoundError), header RuntimeError, struct.error
            raise FrameError(f"unreadable chunk '{where}' (frame {seq}/{stem}): {type(e).__name__}: {e}",
                             source=where) from None
        if key != f"{seq}/{stem}":
            raise FrameError(f"chunk '{where}' holds '{key}' where {seq}/{stem} belongs", source=where)
        if zlib.crc32(data) != int(self.crc[g]):
            raise FrameError(f"CRC mismatch for frame {seq}/{stem} in chunk '{where}'", source=where)
        return data


def decode_frame(buf: np.ndarray, reduce: int = 1, name: str = "frame") -> np.ndarray:
    """Encoded bytes -> RGB uint8 (H, W, 3) with read_image's flags (DCT-domain reduction included)."""
    img = cv2.imdecode(buf, REDUCED_FLAGS[reduce])
    if img is None:
        raise FrameError(f"undecodable image {name}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class FrameItems:
    """The (seq, stem) items of a split as three small arrays instead of a list of string tuples: at
    1 M frames ~12 MB instead of ~180 MB in every worker. Indexing gives the same (seq, stem) strings."""

    def __init__(self):
        self.names: list[str] = []
        self._seq_id: dict[str, int] = {}
        self.seq, self.stem, self.width = array("i"), array("q"), array("b")

    def append(self, seq: str, stem: str) -> None:
        if not stem.isdigit():
            raise ValueError(f"stem '{stem}' of sequence '{seq}' is not a frame number")
        q = self._seq_id.setdefault(seq, len(self.names))
        if q == len(self.names):
            self.names.append(seq)
        self.seq.append(q)
        self.stem.append(int(stem))
        self.width.append(len(stem))

    def __len__(self) -> int:
        return len(self.seq)

    def __getitem__(self, i):
        if isinstance(i, slice):   # a prefix for evaluation (ds.items[:n]): a plain list is small enough
            return [self[j] for j in range(*i.indices(len(self)))]
        return self.names[self.seq[i]], f"{self.stem[i]:0{self.width[i]}d}"

    def __iter__(self):
        return (self[i] for i in range(len(self)))


def read_split_items(split_file: Path, parse_line, has_frame, expected: str, where: str | Path) -> FrameItems:
    """A split file's items by the file loader's ``parse_line``, every frame checked against the shards
    (as ``VideoDataset.read_split`` checks the disk); errors name the file and line."""
    items, missing = FrameItems(), []
    for n, line in enumerate(split_file.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            seq, stem = parse_line(line.split())
            items.append(seq, stem)
        except (ValueError, IndexError, KeyError):
            raise ValueError(f"{split_file}:{n}: expected '{expected}', got '{line}'") from None
        if not has_frame(seq, stem):
            missing.append(f"{seq}/{stem}")
    if missing:
        raise FileNotFoundError(f"split file '{split_file}' names {len(missing)} frames absent from the shards "
                                f"'{where}', e.g. {missing[:3]}")
    if not items:
        raise ValueError(f"split file '{split_file}' is empty: expected lines '{expected}'")
    return items


class ShardHooks:
    """VideoDataset's frame hooks read from a shard folder; ``shard_seq`` maps an item's sequence to the
    shards' name for it. Put first in the bases, before the file loader it stands in for
    (``SlowTVShardDataset`` here, kbr.data.shard_datasets for Mannequin and KITTI)."""

    shards: Path
    frames: ShardFrames
    _native: dict[str, tuple[int, int]]

    def attach_shards(self, shards: str | Path, kind: str, shard_options: dict | None) -> dict[str, np.ndarray]:
        """Open the shards (a folder, or a URL through the node's chunk cache: ``open_shards``), checked to
        hold ``kind``, and return the index keys only that layout has; ``self.shards`` is then the local
        folder with the index and the split files."""
        self.frames = open_shards(shards, shard_options)
        self.shards = Path(self.frames.folder)
        if self.frames.kind != kind:
            raise ValueError(f"shard folder '{shards}' holds {self.frames.kind} shards, not {kind}: write them with "
                             f"kbr-prepare shards {kind} --root ROOT --out DIR")
        return self.frames.extra

    def shard_seq(self, seq: str) -> str:
        return seq

    def has_frame(self, seq: str, stem: str) -> bool:
        return self.frames.lookup(self.shard_seq(seq), stem) >= 0

    def read_frame(self, seq: str, stem: str, reduce: int = 1) -> np.ndarray:
        return decode_frame(self.frames.read(self.shard_seq(seq), stem), reduce,
                            f"{seq}/{stem} in '{self.frames.location}'")

    def frame_suffix(self, seq: str) -> str:
        return str(self.frames.exts[self.frames.seq_id[self.shard_seq(seq)]]).lower()

    def native_shape(self, seq: str) -> tuple[int, int]:
        if seq not in self._native:
            h, w = self.frames.shapes[self.frames.seq_id[self.shard_seq(seq)]]
            self._native[seq] = (int(h), int(w))
        return self._native[seq]

    def load_eval(self, i: int) -> dict:
        raise NotImplementedError("ground truth is not in the shards: evaluate from the file tree (the "
                                  "dataset factories, e.g. slowtv_dataset, build the file loader for mode=test)")


class SlowTVShardDataset(ShardHooks, SlowTVDataset):
    """A SlowTV-layout dataset (the embedded synthetic one included) read from ``kbr-prepare shards``.

    Takes SlowTVDataset's arguments; ``shards`` is the shard folder or URL, ``shard_options`` the
    ShardFrames options (``cache_dir``, ``cache_bytes``, ``retries``...). ``root`` and ``ext`` are
    accepted and ignored (the shards hold the frames, their suffix and the intrinsics)."""

    def __init__(self, shards: str | Path, split: str = "all", mode: str = "train", root=None, ext=None,
                 shard_options: dict | None = None, **kwargs):
        VideoDataset.__init__(self, name=kwargs.pop("name", f"slowtv-shards[{split}/{mode}]"), mode=mode, **kwargs)
        self.attach_shards(shards, "slowtv", shard_options)
        self.root = self.shards   # local: the folder itself; a URL: its cached metadata
        split_file = self.shards / "splits" / split / f"{mode}_files.txt"
        if not split_file.is_file():
            avail = sorted(p.name for p in (self.shards / "splits").glob("*")) if (self.shards / "splits").is_dir() else []
            raise FileNotFoundError(f"missing split file 'splits/{split}/{mode}_files.txt' in the shards "
                                    f"'{shards}' (available splits: {avail or 'none'})")
        self.split_file = split_file
        self.items = read_split_items(split_file, lambda parts: (parts[0], parts[1]), self.has_frame,
                                      "<seq> <stem>", self.frames.location)
        f = self.frames
        self._K = {s: f.K[f.seq_id[s]].astype(np.float64) for s in self.items.names}
        self._cats = f.categories.split("\n") if f.categories else []

    def image_path(self, seq: str, stem: str) -> Path:   # for messages only: no file is read
        q = self.frames.seq_id.get(seq)
        return Path(self.frames.location) / seq / f"{stem}{self.frames.exts[q] if q is not None else ''}"


def require_litdata() -> None:
    """Shards need LitData, an optional dependency: say how to get it, before any worker starts."""
    import importlib.util

    if importlib.util.find_spec("litdata") is None:
        raise ModuleNotFoundError("data.format=shards needs LitData: pip install 'kbr[shards]' "
                                  "(or pip install litdata==0.2.76)")


def open_shards(location: str | Path, options: dict | None = None) -> ShardFrames:
    """ShardFrames of a folder or URL, with the config's ``shard_options``: ``cache_dir``, ``cache_gb``,
    ``retries``, ``storage_options``. A missing local folder is one error saying how to write it."""
    opts = dict(options or {})
    if "cache_gb" in opts:
        gb = opts.pop("cache_gb")
        if gb is None or float(gb) <= 0:
            raise ValueError(f"data.shards_cache_gb must be a positive number of GiB, got {gb}")
        opts["cache_bytes"] = int(float(gb) * 2 ** 30)
    unknown = set(opts) - {"cache_dir", "cache_bytes", "retries", "retry_wait_s", "storage_options"}
    if unknown:
        raise ValueError(f"unknown shard options {sorted(unknown)}: expected cache_dir, cache_gb, retries, "
                         "storage_options")
    if not is_url(location) and not Path(location).is_dir():
        raise FileNotFoundError(f"shard folder '{location}' does not exist: write it with "
                                "kbr-prepare shards DATASET --root ROOT --out DIR")
    return ShardFrames(location, **opts)


def wants_shards(format: str, mode: str, shards_root, key: str) -> bool:
    """Whether ``data.format`` asks for shards here; the test split (ground truth, which the shards do
    not hold) always reads files. ``key`` names the missing setting in the error."""
    if format not in ("files", "shards"):
        raise ValueError(f"data.format must be 'files' or 'shards', got '{format}'")
    if format == "files" or mode == "test":
        return False
    if not shards_root:
        raise ValueError(f"data.format=shards needs {key}: the folder or URL kbr-prepare shards wrote")
    require_litdata()
    return True


def slowtv_dataset(root: str | Path, format: str = "files", shards_root: str | Path | None = None,
                   mode: str = "train", shard_options: dict | None = None, **kwargs) -> SlowTVDataset:
    """``data.format``: ``files`` reads ``root``; ``shards`` reads ``shards_root`` (kbr-prepare shards), a
    folder or a URL. The test split is always read from ``root``."""
    if wants_shards(format, mode, shards_root, "data.shards_root"):
        return SlowTVShardDataset(shards_root, mode=mode, shard_options=shard_options, **kwargs)
    return SlowTVDataset(root, mode=mode, **kwargs)
