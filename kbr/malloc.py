"""Keep freed memory in the process: glibc's malloc tuned for a training loop on the CPU.

By default glibc serves every block above its mmap threshold (128 KiB, growing to at most 32 MiB)
with a fresh ``mmap`` and returns it to the kernel on ``free``. A CPU training step allocates and
frees hundreds of such tensors (the demo's loss works on 12 MB maps), so every step maps fresh pages
and the kernel zero-fills each 4 KiB page on first touch: 11 M page faults in one demo run, and each
elementwise op of the loss ran at half speed. Served from the heap and kept there, the same blocks
are reused from step to step; the resident memory stays at its peak instead of falling back between
steps. The numbers of every operation are unchanged (the allocator only decides where tensors live).

``keep_freed_memory()`` applies to this process and to the data-loader workers it forks later. It
is a no-op where the C library is not glibc (macOS, musl); ``KBR_ALLOCATOR=tcmalloc``
(``kbr/allocator.sh``) replaces malloc altogether and makes it moot.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import platform

log = logging.getLogger(__name__)

# mallopt parameters (malloc.h)
M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3

MMAP_THRESHOLD = 1 << 30        # blocks up to 1 GiB from the heap (a 720p batch's largest is ~100 MB)
TRIM_THRESHOLD = (1 << 31) - 1  # never give the top of the heap back
TOP_PAD = 64 << 20              # grow the heap 64 MiB at a time


def keep_freed_memory() -> bool:
    """Tune glibc's malloc as above; True when applied, False where it does not apply."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return False
    ok = all(libc.mallopt(param, value) == 1 for param, value in
             ((M_MMAP_THRESHOLD, MMAP_THRESHOLD), (M_TRIM_THRESHOLD, TRIM_THRESHOLD), (M_TOP_PAD, TOP_PAD)))
    if not ok:
        log.warning("mallopt refused a setting: glibc's malloc keeps its defaults for some blocks")
    return ok
