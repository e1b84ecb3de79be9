"""Per-image metrics in worker processes: one pool per process, reused by every evaluation.

A trained run evaluates up to 11 datasets x 2 alignments; starting a pool costs ~2.5 s (each worker
imports torch), so the pool is started once, from a forkserver that has imported this module, and
small evaluations (KBR_SMOKE's few images) skip it altogether.
"""
from __future__ import annotations

import multiprocessing
import threading
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Callable, Iterable

from kbr.eval.evaluate import evaluate_image

# Below this many images the metrics run in the calling process: a pool would cost more than it saves.
MIN_IMAGES_FOR_POOL = 16

_lock = threading.Lock()
_pool: tuple[int, ProcessPoolExecutor] | None = None


def image_metrics(args: tuple) -> tuple[int, dict]:
    i, pred, depth, K, align, lo, hi, metrics, crop, edge, protocol = args
    return i, evaluate_image(pred, depth, align, lo, hi, metrics, K=K, crop=crop, edge=edge, protocol=protocol)


def metric_pool(workers: int) -> ProcessPoolExecutor:
    """The process's pool of ``workers`` metric workers, started on first use.

    forkserver, not fork: a process that has run torch (training's zero-shot evaluation) holds OpenMP
    threads, and a forked child's first torch op (log depth of the edge metrics) hangs.
    """
    global _pool
    with _lock:
        if _pool is not None and _pool[0] == workers:
            return _pool[1]
        if _pool is not None:
            _pool[1].shutdown()
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload([__name__])
        _pool = (workers, ProcessPoolExecutor(workers, mp_context=ctx))
        return _pool[1]


def _drop_pool() -> None:
    global _pool
    with _lock:
        if _pool is not None:
            _pool[1].shutdown(wait=False, cancel_futures=True)
            _pool = None


def map_images(jobs: Iterable[tuple], n: int, workers: int, on_done: Callable[[], None]) -> list[dict]:
    """``image_metrics`` of every job, in order; ``on_done`` after each image (the progress bar)."""
    results: list = [None] * n
    if workers <= 1 or n <= 1:
        for job in jobs:
            i, results[i] = image_metrics(job)
            on_done()
        return results
    ex = metric_pool(workers)
    try:
        # A bounded number of images in flight: Executor.map would pickle every image up front.
        pending = set()
        for job in jobs:
            pending.add(ex.submit(image_metrics, job))
            if len(pending) >= 4 * workers:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    i, results[i] = fut.result()
                    on_done()
        for fut in pending:
            i, results[i] = fut.result()
            on_done()
    except BaseException:
        _drop_pool()        # a broken or interrupted pool is not reused
        raise
    return results
