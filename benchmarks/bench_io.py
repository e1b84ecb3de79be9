"""What the benchmark scripts share: the worker-subprocess protocol (a child prints one
``RESULT_JSON {...}`` line, so that its peak RSS and thread settings are its own) and the
``--json`` / ``--out`` output of the final result."""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

RESULT_PREFIX = "RESULT_JSON "


def print_worker_result(result) -> None:
    """The child's side: its result as the one line the parent looks for."""
    print(RESULT_PREFIX + json.dumps(result), flush=True)


def run_worker(cmd: list[str], **kwargs) -> tuple[int, dict | None]:
    """The parent's side: run ``cmd``, return (exit code, result); the result is None when the child
    failed or printed none. ``kwargs`` go to ``subprocess.run`` (cwd, env)."""
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, **kwargs)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith(RESULT_PREFIX)), None)
    if proc.returncode != 0 or line is None:
        return proc.returncode, None
    return 0, json.loads(line[len(RESULT_PREFIX):])


def emit(result, as_json: bool, out: str | Path | None) -> None:
    """Print the result as JSON (``--json``) and/or write it to a file (``--out``)."""
    text = json.dumps(result, indent=1)
    if as_json:
        print(text)
    if out:
        Path(out).write_text(text)


def matmul_gflops(threads: int = 2, n: int = 2048, reps: int = 10) -> float:
    """The machine's speed reference beside every time: fp32 GFLOP/s of an n x n matmul on
    ``threads`` threads (median of 3 rounds after one untimed product). Machines of the same name
    differ up to 4x; times are comparable only in units of this."""
    import statistics
    import time

    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        a = torch.randn(n, n)
        a @ a
        rates = []
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(reps):
                a @ a
            rates.append(2 * n ** 3 * reps / (time.perf_counter() - t0) / 1e9)
        return statistics.median(rates)
    finally:
        torch.set_num_threads(before)
