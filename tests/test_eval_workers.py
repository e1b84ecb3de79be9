"""Metric workers after torch has run in the parent (training's zero-shot evaluation): a forked child's
first torch op (the edge metrics' log depth) used to hang forever on the parent's OpenMP state."""
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_metric_workers_finish_after_torch_ran_in_the_parent():
    code = textwrap.dedent("""
        import numpy as np, torch
        torch.set_num_threads(2)
        (torch.randn(512, 512) @ torch.randn(512, 512)).sum().item()   # the parent's OpenMP pool is up
        from kbr.eval.pipeline import evaluate_arrays
        rng = np.random.default_rng(0)
        depth = np.full((3, 48, 96), 12.0, np.float32); depth[:, :, 48:] = 4.0
        edge = np.zeros(depth.shape, np.uint8); edge[:, :, 47] = 1
        K = np.tile(np.array([[50., 0, 48, 0], [0, 50., 24, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32), (3, 1, 1))
        pred = (1 / depth + rng.uniform(0, 0.01, depth.shape)).astype(np.float32)
        res = evaluate_arrays(pred, depth, K, "lsqr", 0.001, 100, ["eigen", "ibims"], workers=2, progress=False, edge=edge)
        print("AbsRel", res["AbsRel"], "EdgeAcc" in str(res))
    """)
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    absrel = float(r.stdout.split()[1])
    assert 0 < absrel < 5 and r.stdout.split()[2] == "True", r.stdout
