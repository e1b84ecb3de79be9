"""Small file helpers shared by the tools.

Results, metadata and arrays are written to a temporary file with a name no other process uses
(pid + random suffix) and renamed over the target, so readers never see a half-written file and
two jobs writing the same file never write into each other's temporary file. ``file_lock`` lets
concurrent jobs agree on who builds a shared cache file; ``NpzWriter`` writes large ``.npz``
files member by member (peak memory: one image, not the whole stack).
"""
from __future__ import annotations

import contextlib
import logging
import os
import uuid
import zipfile
from pathlib import Path
from typing import Iterator

import numpy as np

log = logging.getLogger(__name__)


def temporary_path(path: str | Path, keep_suffix: bool = False) -> Path:
    """A sibling of ``path`` that no other process or thread will choose; ``keep_suffix`` ends it with
    ``path``'s own extension, for writers that pick the format by it (OpenCV's ``imwrite``)."""
    path = Path(path)
    tmp = f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    return path.with_name(tmp + path.suffix if keep_suffix else tmp)


@contextlib.contextmanager
def atomic_output(path: str | Path, keep_suffix: bool = False) -> Iterator[Path]:
    """Yield a temporary path to write; on success it replaces ``path``, on error it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path, keep_suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write to a unique temporary file then rename, so readers never see a half-written file."""
    path = Path(path)
    with atomic_output(path) as tmp:
        tmp.write_text(text)
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    path = Path(path)
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)
    return path


@contextlib.contextmanager
def file_lock(path: str | Path, timeout: float = -1) -> Iterator[Path]:
    """Exclusive lock on ``<path>.lock`` across processes, and across nodes where the file system has
    locks (``filelock``: ``flock``, which Linux maps to POSIX locks on NFSv4). Waits up to ``timeout``
    seconds (-1: for ever), then raises TimeoutError naming the file. On a file system without locks
    it warns and goes on: the writes it guards are atomic anyway, only concurrent rebuilds may repeat
    work. PermissionError/OSError when the folder is not writable (callers fall back elsewhere)."""
    import errno

    from filelock import FileLock, Timeout

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lock_path = path.with_name(path.name + ".lock")
    lock = FileLock(lock_path, timeout=timeout)
    try:
        lock.acquire()
    except Timeout:
        raise TimeoutError(f"{lock_path} is held by another process for more than {timeout:g} s") from None
    except OSError as e:
        if e.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
            raise
        log.warning("no file locks on %s (%s): going on without a lock", lock_path.parent, e)
        yield lock_path
        return
    try:
        yield lock_path
    finally:
        lock.release()


def is_writable_dir(path: str | Path) -> bool:
    """True if ``path`` (or its nearest existing ancestor, where it would be created) is writable."""
    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    return p.is_dir() and os.access(p, os.W_OK | os.X_OK)


def available_cpus() -> int:
    """The CPUs this job may use: the scheduler's allocation (SLURM_CPUS_PER_TASK) or the process's
    affinity mask, not the machine's core count (a 4-CPU job on a 64-core node must not start 64
    workers)."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):   # not Linux
        n = os.cpu_count() or 1
    slurm = os.environ.get("SLURM_CPUS_PER_TASK", "")
    if slurm.isdigit() and int(slurm) > 0:
        n = min(n, int(slurm))
    return max(1, n)


def use_allocated_cpus() -> int:
    """Cap torch's intra-op threads at :func:`available_cpus`; returns the thread count.

    torch sizes its pool by the process's affinity, but a SLURM allocation without CPU binding
    (``TaskPlugin=task/none``, common on small clusters) leaves every job the whole node: two 1-CPU
    jobs sharing 2 cores then run 2 threads each, and the oversubscribed OpenMP pools made a smoke
    training step 5x slower (measured). The allocation is the job's, not the node's."""
    import torch

    n = available_cpus()
    if torch.get_num_threads() > n:
        torch.set_num_threads(n)
    return torch.get_num_threads()


# ---------------------------------------------------------------------------------------------
# .npz reading and writing
# ---------------------------------------------------------------------------------------------
def npz_memmap(path: str | Path, key: str):
    """Memory-map one array of an uncompressed ``.npz`` (as ``np.savez`` and ``NpzWriter`` write)
    without reading it: a 1000-image DDAD target file is ~9 GB. Returns None when the member is
    compressed or holds Python objects."""
    path = Path(path)
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(f"{key}.npy")
        if info.compress_type != zipfile.ZIP_STORED:
            return None
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        local = f.read(30)
        if local[:4] != b"PK\x03\x04":
            raise ValueError(f"'{path}': corrupt zip entry for '{key}'")
        start = info.header_offset + 30 + int.from_bytes(local[26:28], "little") + int.from_bytes(local[28:30], "little")
        f.seek(start)
        version = np.lib.format.read_magic(f)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read_header(f)
        offset = f.tell()
    if dtype.hasobject:
        return None
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape, order="F" if fortran else "C")


class ArraySpool:
    """2-D arrays of one dtype collected one at a time in a raw temporary file next to the output,
    with their shapes; ``NpzWriter.add_padded`` later streams them, zero-padded to one size, into a
    ``(N, H, W)`` member. Holds one array in memory at a time."""

    def __init__(self, folder: str | Path, dtype):
        self.dtype = np.dtype(dtype)
        self.path = temporary_path(Path(folder) / f"spool{self.dtype.str.replace('<', '')}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")
        self.shapes: list[tuple[int, int]] = []

    def append(self, a: np.ndarray) -> None:
        a = np.ascontiguousarray(a, dtype=self.dtype)
        if a.ndim != 2:
            raise ValueError(f"spooled arrays must be 2-D, got shape {a.shape}")
        self._f.write(a.tobytes())
        self.shapes.append(a.shape)

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> "ArraySpool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class NpzWriter:
    """Write an uncompressed ``.npz`` member by member (``np.load`` and ``npz_memmap`` read it).

    Used as a context manager on a temporary path; ``save_npz``/``export_targets`` rename it."""

    CHUNK_ROWS = 256    # rows written per call when streaming a padded stack

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._zf = zipfile.ZipFile(self.path, "w", compression=zipfile.ZIP_STORED, allowZip64=True)
        self._names: set[str] = set()

    def _member(self, name: str):
        if name in self._names:
            raise ValueError(f"'{self.path}': member '{name}' written twice")
        self._names.add(name)
        return self._zf.open(f"{name}.npy", "w", force_zip64=True)

    def add(self, name: str, array) -> None:
        """One whole array (small metadata, K, ...)."""
        with self._member(name) as f:
            np.lib.format.write_array(f, np.asanyarray(array), allow_pickle=False)

    def add_padded(self, name: str, spool: ArraySpool, shape: tuple[int, int]) -> None:
        """The spooled arrays as one ``(N, H, W)`` array, each zero-padded at the bottom/right."""
        H, W = shape
        header = {"descr": np.lib.format.dtype_to_descr(spool.dtype), "fortran_order": False,
                  "shape": (len(spool.shapes), H, W)}
        spool._f.flush()
        with self._member(name) as f, open(spool.path, "rb") as src:
            np.lib.format.write_array_header_2_0(f, header)
            item = spool.dtype.itemsize
            for h, w in spool.shapes:
                if h > H or w > W:
                    raise ValueError(f"spooled array of shape {(h, w)} does not fit the stack {(H, W)}")
                for r0 in range(0, h, self.CHUNK_ROWS):
                    rows = min(self.CHUNK_ROWS, h - r0)
                    block = np.zeros((rows, W), spool.dtype)
                    block[:, :w] = np.frombuffer(src.read(rows * w * item), spool.dtype).reshape(rows, w)
                    f.write(block.tobytes())
                if h < H:
                    f.write(np.zeros((H - h, W), spool.dtype).tobytes())

    def close(self) -> None:
        self._zf.close()

    def __enter__(self) -> "NpzWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def save_npz(path: str | Path, **arrays) -> Path:
    """Uncompressed ``.npz`` written to a unique temporary file and renamed: an interrupted or
    concurrent writer never leaves a broken file. Large members stay memory-mappable."""
    path = Path(path)
    with atomic_output(path) as tmp, NpzWriter(tmp) as w:
        for k, v in arrays.items():
            w.add(k, v)
    return path
