"""Where shards live: a local folder read in place, or any fsspec URL read through a node-local cache.

A URL (``s3://bucket/slowtv``, ``gs://...``, ``file:///lustre/slowtv``...) is never read in place: its
small files (``index.json``, ``kbr_index.npz``, ``splits/``, ``categories.txt``) are copied once into
the cache folder, and each chunk is copied there on its first use. Every process of a node that
trains from the same URL computes the same cache folder, so a node's ranks and dataloader workers
share one copy of each chunk:

- one process downloads a chunk while the others wait on that chunk's lock (``fcntl.flock``), then
  all of them memory-map the same file;
- a chunk lands under its own name only once complete (temporary file, size check, rename);
- the cache holds at most ``max_bytes`` of chunks: after each download the least recently used
  chunks (file mtime, touched on every read) are deleted, never the one just fetched. A deleted chunk
  stays readable by a process that has it mapped (POSIX keeps the inode until the last unmap); a
  process that needs it again downloads it again.

``file://`` URLs take this path too, so a shared parallel file system (Lustre, GPFS, NFS) is read once
per node instead of by every worker. Plain paths are read in place.
"""
from __future__ import annotations

import fcntl
import hashlib
import os
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

META_FILES = ("index.json", "kbr_index.npz", "categories.txt")
CHUNK_GLOB = "chunk-*.bin"


def is_url(location: str | os.PathLike) -> bool:
    return "://" in str(location)


def filesystem(url: str, storage_options: dict | None = None):
    """(fsspec filesystem, path inside it) of a URL; a clear error when its protocol is not installed."""
    import fsspec

    try:
        return fsspec.core.url_to_fs(url, **(storage_options or {}))
    except (ImportError, ValueError) as e:
        raise ValueError(f"cannot open shard location '{url}': {e} (s3:// needs s3fs, gs:// needs gcsfs: "
                         "pip install s3fs / gcsfs)") from None


def url_folder(base: str | os.PathLike, url: str) -> Path:
    """One folder per URL under ``base``: the same for every process of a node, distinct per URL."""
    return Path(base) / hashlib.sha1(url.rstrip("/").encode()).hexdigest()[:16]


def default_cache_dir(url: str) -> Path:
    """The node's cache folder of a URL."""
    return url_folder(os.environ.get("KBR_SHARD_CACHE", Path(tempfile.gettempdir()) / "kbr-shard-cache"), url)


@contextmanager
def locked(path: Path):
    """An exclusive lock shared by all processes of the node (``flock`` on ``path``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+b") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


class ChunkCache:
    """A node-local, size-bounded copy of a remote shard folder (see the module docstring)."""

    def __init__(self, url: str, cache_dir: str | os.PathLike | None = None, max_bytes: int = 50 * 2 ** 30,
                 storage_options: dict | None = None):
        if max_bytes <= 0:
            raise ValueError(f"the shard cache size must be positive, got {max_bytes} bytes")
        self.url = url.rstrip("/")
        self.dir = Path(cache_dir) if cache_dir else default_cache_dir(self.url)
        self.max_bytes = int(max_bytes)
        self.storage_options = storage_options or {}
        self._fs = None
        self.downloads = 0   # this process's chunk downloads (benchmarks, tests)

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_fs"] = None   # fsspec clients hold sockets and threads: one per process
        return state

    @property
    def fs(self):
        if self._fs is None:
            self._fs, self._root = filesystem(self.url, self.storage_options)
        return self._fs

    def remote(self, name: str) -> str:
        _ = self.fs
        return f"{self._root.rstrip('/')}/{name}"

    def _get(self, name: str, dest: Path, size: int | None = None) -> None:
        """Copy one remote file to ``dest`` through a temporary file; ``size``: the bytes it must have."""
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(f".{dest.name}.{os.getpid()}.tmp")
        try:
            self.fs.get_file(self.remote(name), str(tmp))
            got = tmp.stat().st_size
            if size is not None and got != size:
                raise OSError(f"downloaded {got} of {size} bytes of '{self.url}/{name}'")
            os.replace(tmp, dest)
        finally:
            tmp.unlink(missing_ok=True)

    # --- the small files: once, on the main process ---------------------------------------------
    def sync_metadata(self) -> Path:
        """The shard folder's small files in the cache folder, fresh: a rewritten remote folder (another
        ``index.json``) drops every cached chunk. Returns the local folder."""
        with locked(self.dir / ".lock"):
            try:
                remote_index = self.fs.cat_file(self.remote("index.json"))
            except FileNotFoundError:
                raise FileNotFoundError(f"'{self.url}' is not a finished shard folder (no index.json): write it "
                                        "with kbr-prepare shards DATASET --root ROOT --out URL") from None
            local = self.dir / "index.json"
            if not local.is_file() or local.read_bytes() != remote_index:
                for f in self.dir.glob(CHUNK_GLOB):
                    f.unlink(missing_ok=True)
                for name in META_FILES[1:]:
                    if self.fs.exists(self.remote(name)):
                        self._get(name, self.dir / name)
                for path in self.fs.find(self.remote("splits")):
                    rel = path[len(self._root.rstrip("/")) + 1:]
                    self._get(rel, self.dir / rel)
                tmp = local.with_suffix(".json.tmp")
                tmp.write_bytes(remote_index)
                os.replace(tmp, local)   # last: the marker that the metadata is complete
        return self.dir

    # --- chunks: on first use, by whichever process needs one first ---------------------------------
    def chunk(self, name: str, size: int) -> Path:
        """The local path of chunk ``name`` (``size`` bytes), downloaded if absent; marks it used."""
        path = self.dir / name
        try:
            if path.stat().st_size == size:
                os.utime(path)   # the LRU order
                return path
        except FileNotFoundError:
            pass
        with locked(self.dir / "locks" / f"{name}.lock"):
            if path.is_file() and path.stat().st_size == size:   # another process got it meanwhile
                return path
            self._get(name, path, size)
            self.downloads += 1
        self.evict(keep=name)
        return path

    def discard(self, name: str) -> None:
        """Forget a cached chunk that read back wrong: the next use downloads it again."""
        with locked(self.dir / "locks" / f"{name}.lock"):
            (self.dir / name).unlink(missing_ok=True)

    def evict(self, keep: str | None = None) -> int:
        """Delete least recently used chunks until at most ``max_bytes`` remain; returns how many went."""
        with locked(self.dir / ".lock"):
            chunks = []
            for entry in os.scandir(self.dir):
                if entry.name.startswith("chunk-") and entry.name.endswith(".bin"):
                    try:
                        st = entry.stat()
                    except FileNotFoundError:
                        continue
                    chunks.append((st.st_mtime_ns, entry.name, st.st_size))
            total, gone = sum(c[2] for c in chunks), 0
            for _, name, size in sorted(chunks):
                if total <= self.max_bytes:
                    break
                if name == keep:
                    continue
                (self.dir / name).unlink(missing_ok=True)
                total, gone = total - size, gone + 1
        return gone


def default_staging_dir(url: str) -> Path:
    """Where ``kbr-prepare shards --out URL`` writes before the copy: kept, so a rerun resumes."""
    return url_folder(Path(tempfile.gettempdir()) / "kbr-shard-staging", url)


def publish(local: str | os.PathLike, url: str, storage_options: dict | None = None) -> tuple[int, float]:
    """Copy a finished local shard folder to a URL; returns (bytes copied, seconds).

    The remote ``index.json`` goes first (deleted) and comes back last, so a reader never sees an index
    whose chunks are not all there. Files already there with the right size are kept (a rerun after an
    interrupted copy resumes); each copied file's remote size is checked, with two retries.
    """
    t0 = time.perf_counter()
    fs, root = filesystem(url, storage_options)
    local = Path(local)
    if not (local / "index.json").is_file():
        raise ValueError(f"'{local}' is not a finished shard folder (no index.json): nothing to copy to '{url}'")
    root = root.rstrip("/")
    index = f"{root}/index.json"
    if fs.exists(index):
        fs.rm_file(index)
    files = [p for p in sorted(local.rglob("*")) if p.is_file() and p.name != "index.json"
             and not p.name.startswith(".")]
    total = 0
    for p in [*files, local / "index.json"]:
        dest = f"{root}/{p.relative_to(local).as_posix()}"
        size = p.stat().st_size
        if p.name != "index.json" and fs.exists(dest) and fs.size(dest) == size:
            continue
        fs.makedirs(dest.rsplit("/", 1)[0], exist_ok=True)
        for attempt in range(3):
            try:
                fs.put_file(str(p), dest)
                got = fs.size(dest)
                if got != size:
                    raise OSError(f"'{url}/{p.relative_to(local).as_posix()}' has {got} bytes after the copy, "
                                  f"expected {size}")
                break
            except OSError:
                if attempt == 2:
                    raise
                time.sleep(0.5 * 2 ** attempt)
        total += size
    return total, time.perf_counter() - t0
