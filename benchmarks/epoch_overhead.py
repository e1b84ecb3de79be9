#!/usr/bin/env python
"""Per-epoch overhead of the CPU demo on a tiny dataset: how much of an epoch is not training steps.

    python benchmarks/epoch_overhead.py [--epochs 4] [--num-workers 1] [--persistent-workers true|false]
                                        [--threads N] [--evaluate] [--json] [--quick] [-- HYDRA_OVERRIDE ...]

Renders (once, into ``--cache-dir``) a 42-frame embedded dataset: 3 training sequences of 12 frames (24
training items: 3 steps of the demo's batch of 8 when the sequences share a shape group, validation items
besides) and 2 test sequences of 3 frames, with SlowTV-style gaps, then runs the real ``python train.py``
demo configuration on it (small model, 96x160, ``data.num_workers`` workers, ``trainer=cpu`` with up to 4
validation batches (the 6 validation items make one), ``last.ckpt`` + ``best.ckpt`` every epoch;
``logger=csv callbacks.progress=null``, ``evaluate=false`` unless ``--evaluate``) as a subprocess, with the
timing callback ``benchmarks/epoch_timing.py`` added through ``+callbacks.timing._target_=epoch_timing.EpochTiming``
and ``PYTHONPATH=benchmarks``.

Per epoch (definitions in epoch_timing.py): wall time, the training steps' time, overhead = wall - steps,
and the overhead's parts: the first batch's wait (loader iterator, worker start-up), the other batches'
data waits, validation, checkpoint writing, and the gap after validation until the next epoch starts. The
summary also gives the mean over the epochs after the first (steady state: the first one pays lazy
initialisations and, with persistent workers, the only worker start-up), the process start-up (launch ->
``on_fit_start``: interpreter, imports, Hydra, datasets, model) and the time after ``fit``.

Anything after ``--`` is passed to train.py as further Hydra overrides (e.g. ``trainer.limit_val_batches=1``).

``--quick``: a smoke test (2 epochs, timm's tiny test_resnet networks at 64x96, no workers).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_io import emit

ROOT = Path(__file__).resolve().parent.parent
BENCH = Path(__file__).resolve().parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# 3 x 12 training frames (24 items, 6 validation items) + 2 x 3 test frames; keep 6 of every 8 frames.
TINY = dict(seed=3, n_train_seqs=3, n_test_seqs=2, frames_per_seq=12, test_frames_per_seq=3, keep=6, every=8)
QUICK_OVERRIDES = ["model.depth_net.encoder=test_resnet", "model.pose_net.encoder=test_resnet",
                   "model.pose_net.hidden=16", "data.dataset.shape=[64,96]", "data.dataset.portrait_shape=[96,64]",
                   "data.ref_shape=[64,96]", "data.eval.n_pixels=6144"]
PARTS = ("first_batch_s", "data_wait_s", "validation_s", "checkpoint_s", "gap_s", "other_s")


def ensure_dataset(cache: Path) -> tuple[Path, dict]:
    """The tiny dataset, rendered with conf/data/synthetic.yaml's prepare settings and TINY on top."""
    from omegaconf import OmegaConf

    from kbr.config import CONFIG_DIR
    from kbr.data.synthetic import ensure_synthetic_dataset

    prepare = OmegaConf.to_container(OmegaConf.load(CONFIG_DIR / "data" / "synthetic.yaml").prepare)
    params = {k: v for k, v in prepare.items() if not k.startswith("_") and k != "root"}
    params.update(TINY)
    root = cache / f"synthetic_tiny_v{params.get('version', 0)}"
    ensure_synthetic_dataset(root, **params)
    return root, params


def train_command(root: Path, params: dict, run_dir: Path, timing_file: Path, args) -> list[str]:
    """``python train.py`` with the demo config on the tiny dataset and the timing callback."""
    ov = [f"data.root={root}", *(f"data.prepare.{k}={v}" for k, v in params.items()),
          f"trainer.max_epochs={args.epochs}", f"data.num_workers={args.num_workers}",
          "logger=csv", "callbacks.progress=null", f"evaluate={str(args.evaluate).lower()}",
          f"hydra.run.dir={run_dir}", "+callbacks.timing._target_=epoch_timing.EpochTiming",
          f"+callbacks.timing.out={timing_file}"]
    if args.persistent_workers is not None:
        ov.append(f"++data.persistent_workers={args.persistent_workers}")
    if args.quick:
        ov += QUICK_OVERRIDES
    return [sys.executable, str(ROOT / "train.py"), *ov, *args.overrides]


def summarise(timing: dict, launch_unix: float, total_s: float) -> dict:
    """Run-level numbers and the steady-state (epochs after the first) means."""
    epochs = timing["epochs"]
    steady = epochs[1:] or epochs
    mean = {k: statistics.mean(e[k] for e in steady) for k in ("wall_s", "steps_s", "overhead_s", *PARTS)}
    steps = sum(e["steps"] for e in epochs)
    startup = timing["fit_start_unix"] - launch_unix
    saves = [c["s"] for c in timing["checkpoints"]]
    return {"epochs": len(epochs), "steps_per_epoch": [e["steps"] for e in epochs],
            "step_s_mean": sum(e["steps_s"] for e in epochs) / max(steps, 1),
            "steady_mean": mean, "steady_epochs": [e["epoch"] for e in steady],
            "overhead_fraction_steady": mean["overhead_s"] / mean["wall_s"] if mean["wall_s"] > 0 else 0.0,
            "first_epoch_overhead_s": epochs[0]["overhead_s"] if epochs else 0.0,
            "startup_s": startup, "fit_s": timing["fit_end"], "after_fit_s": total_s - startup - timing["fit_end"],
            "total_s": total_s, "checkpoint_writes": len(timing["checkpoints"]),
            "checkpoint_s_each_mean": statistics.mean(saves) if saves else 0.0}


def print_table(res: dict) -> None:
    cols = ("wall_s", "steps_s", "overhead_s", *PARTS)
    names = ("wall", "steps", "overhead", "1st batch", "data wait", "validation", "checkpoint", "gap", "other")
    print(f"{'epoch':>5} {'steps':>5} " + " ".join(f"{n:>10}" for n in names))
    for e in res["epochs"]:
        print(f"{e['epoch']:5d} {e['steps']:5d} " + " ".join(f"{e[k]:10.3f}" for k in cols))
    s = res["summary"]
    print(f"{'mean':>5} {'':>5} " + " ".join(f"{s['steady_mean'][k]:10.3f}" for k in cols)
          + f"   (epochs {s['steady_epochs']})")
    m = s["steady_mean"]
    print(f"overhead {m['overhead_s']:.2f} s per epoch ({100 * s['overhead_fraction_steady']:.0f} % of the epoch) "
          f"for {m['steps_s']:.2f} s of steps; first epoch {s['first_epoch_overhead_s']:.2f} s; "
          f"{s['step_s_mean']:.3f} s per step; {s['checkpoint_writes']} checkpoint writes of "
          f"{s['checkpoint_s_each_mean']:.3f} s")
    print(f"process: start-up {s['startup_s']:.1f} s (imports, Hydra, data, model), fit {s['fit_s']:.1f} s, "
          f"after fit {s['after_fit_s']:.1f} s, total {s['total_s']:.1f} s")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    overrides = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--epochs", type=int, default=4, help="training epochs (default: 4)")
    p.add_argument("--num-workers", type=int, default=1, help="data.num_workers (default: 1, the demo's)")
    p.add_argument("--persistent-workers", choices=("true", "false"), default=None,
                   help="data.persistent_workers (default: the config's)")
    p.add_argument("--threads", type=int, default=None,
                   help="OMP_NUM_THREADS for the run, i.e. torch's intra-op threads (default: inherited; torch's "
                        "own default is one per core, which a machine shared with other jobs oversubscribes)")
    p.add_argument("--evaluate", action="store_true", help="keep the final test-split evaluation (default: off)")
    p.add_argument("--cache-dir", type=Path, default=Path(tempfile.gettempdir()) / "kbr_bench_epoch_overhead",
                   help="where the tiny dataset is rendered once (default: <tmp>/kbr_bench_epoch_overhead)")
    p.add_argument("--keep", type=Path, default=None, help="run folder to keep (default: a temporary one, removed)")
    p.add_argument("--quick", action="store_true", help="smoke test: 2 epochs, test_resnet at 64x96, no workers "
                   "(default: off)")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object after the table")
    p.add_argument("--out", type=Path, help="also write the JSON to this file (default: none)")
    args = p.parse_args(argv)
    args.overrides = overrides
    if args.quick:
        args.epochs, args.num_workers = 2, 0
    if args.epochs < 1 or args.num_workers < 0 or (args.threads is not None and args.threads < 1):
        p.error("--epochs and --threads must be >= 1 and --num-workers >= 0")

    root, params = ensure_dataset(args.cache_dir)
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = args.keep.resolve() if args.keep else Path(tmp) / "run"
        timing_file = run_dir / "epoch_timing.json"
        cmd = train_command(root, params, run_dir, timing_file, args)
        path = os.pathsep.join(x for x in (str(BENCH), os.environ.get("PYTHONPATH", "")) if x)
        env = {**os.environ, "PYTHONPATH": path, "WANDB_MODE": "disabled"}
        if args.threads is not None:
            env["OMP_NUM_THREADS"] = str(args.threads)
        launch = time.time()
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        total = time.perf_counter() - t0
        if proc.returncode != 0 or not timing_file.is_file():
            print(proc.stdout[-4000:], file=sys.stderr)
            print(f"epoch_overhead: train.py failed (exit {proc.returncode}): {' '.join(cmd)}", file=sys.stderr)
            return 1
        timing = json.loads(timing_file.read_text())
    config = {"epochs": args.epochs, "num_workers": args.num_workers, "persistent_workers": args.persistent_workers,
              "threads": args.threads or os.environ.get("OMP_NUM_THREADS"),
              "evaluate": args.evaluate, "quick": args.quick, "dataset": {**params, "root": str(root)},
              "overrides": cmd[2:], "cpus": os.cpu_count(), "load_average": list(os.getloadavg())}
    res = {"config": config, "epochs": timing["epochs"], "checkpoints": timing["checkpoints"],
           "summary": summarise(timing, launch, total)}
    print_table(res)
    emit(res, args.json, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
