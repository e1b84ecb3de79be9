#!/usr/bin/env python
"""Everything to measure on the first GPU, in one command and under 10 minutes.

    python benchmarks/gpu_check.py [--out gpu_check.json] [--tiny] [--parts step data smoke predict]

Prints one JSON object (and writes it to ``--out``) with:

- ``step``: the paper-scale training step (``benchmarks/train_step.py --preset P2``: ConvNeXt-B depth +
  ConvNeXt-T pose, 384x640, batch 4) on one GPU: median step time and peak allocated GPU memory for
  fp32 with TF32 matmuls (``matmul=high``, as preset=paper) and for bf16-mixed, and the A/B of
  ``cudnn.benchmark`` off and ``channels_last`` off against the default (fp32, both on), and
  ``model.compile=true`` (torch.compile) in fp32 and bf16-mixed with its compile time;
- ``data``: the real loader feeding that step: ``SlowTVDataset`` on 720p JPEG fixture frames
  (``benchmarks/data_loading.py``'s layout) with flip, jitter and AR-Aug (p = 0.7, 384x640 budget),
  ``min(8, cpus - 1)`` workers, the P2 model training on the GPU; the fraction of the wall time the
  loop waited for batches (``data_wait_frac``, what ``train/data_wait_frac`` logs) and samples/s;
- ``smoke``: ``KBR_SMOKE=1 python train.py`` (the README's main job at smoke scale: 2 epochs of 2
  batches, then the evaluation, on the GPU where there is one), its exit code, wall time and AbsRel;
- ``predict``: ``benchmarks/inference.py`` for the paper model in bf16, batch 1 and 4: images/s of
  the network and of kbr-predict end to end, and peak GPU memory.

Without a GPU (or with ``--tiny``) every part runs at smoke sizes on the CPU (the T step preset, 5 loader
batches into ResNet-10t networks at about 96x160, inference ``--quick``): the script itself is checked, the numbers mean
nothing. A part that fails is reported with its error and the others still run (exit 1 at the end).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

from bench_io import emit, run_worker

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
PARTS = ("step", "data", "smoke", "predict")


def step_part(cuda: bool, tiny: bool) -> dict:
    """train_step.py in its own process per setting (its peak memory is its own)."""
    preset, steps = ("T", 2) if tiny else ("P2", 10)
    base = ["--preset", preset, "--steps", str(steps), "--warmup", "1" if tiny else "3", "--matmul", "high",
            "--device", "cuda" if cuda else "cpu", "--threads", str(max(1, min(8, os.cpu_count() or 1)))]
    settings = {"fp32_tf32": ["--precision", "32", "--cudnn-benchmark", "--channels-last"],
                "bf16_mixed": ["--precision", "bf16-mixed", "--cudnn-benchmark", "--channels-last"],
                "cudnn_benchmark_off": ["--precision", "32", "--no-cudnn-benchmark", "--channels-last"],
                "channels_last_off": ["--precision", "32", "--cudnn-benchmark", "--no-channels-last"]}
    if not tiny:   # model.compile=true; at smoke sizes on the CPU its minute of compilation checks nothing new
        settings["compiled"] = ["--precision", "32", "--cudnn-benchmark", "--channels-last", "--compile"]
        settings["compiled_bf16_mixed"] = ["--precision", "bf16-mixed", "--cudnn-benchmark", "--channels-last", "--compile"]
    out = {}
    for name, extra in settings.items():
        cmd = [sys.executable, str(BENCH / "train_step.py"), "--worker", *base, *extra]
        rc, res = run_worker(cmd, cwd=ROOT)
        out[name] = ({"error": f"train_step exited {rc}"} if res is None else
                     {k: res.get(k) for k in ("step_s_median", "step_s_min", "peak_gpu_mib", "peak_rss_mib",
                                              "precision", "cudnn_benchmark", "channels_last", "compile", "compile_s")})
    ref = out["fp32_tf32"].get("step_s_median")
    for name, r in out.items():
        if ref and r.get("step_s_median"):
            r["vs_fp32_tf32"] = r["step_s_median"] / ref
    out["preset"], out["steps"] = preset, steps
    return out


def data_part(cuda: bool, tiny: bool, cache: Path) -> dict:
    """The P2 model (T when tiny) trained by Lightning from the real loader; the wait for batches."""
    import lightning as L
    import torch

    sys.path.insert(0, str(BENCH))
    from data_loading import build_dataset, build_sampler, ensure_fixture
    from kbr.datamodule import ResumableDataLoader, leave_cluster_signals_to_the_main_process
    from kbr.module import KBRModule
    from kbr.nets import DepthNet, PoseNet

    n_batches, skip = (5, 2) if tiny else (40, 5)
    workers = 1 if tiny else max(1, min(8, (os.cpu_count() or 2) - 1))
    root = ensure_fixture(cache, "slow_tv", "noise")
    ds = build_dataset("slowtv_jpg", root)
    if tiny:   # 720p frames still decoded, the network input about 96x160
        ds.ar_aug.ref_shape = (96, 160)
    loader = ResumableDataLoader(ds, batch_sampler=build_sampler(ds, n_batches, seed=0), num_workers=workers,
                                 pin_memory=cuda, persistent_workers=False,
                                 worker_init_fn=leave_cluster_signals_to_the_main_process)
    enc = ("resnet10t", "resnet10t") if tiny else ("convnext_base", "convnext_tiny")
    torch.manual_seed(0)
    torch.set_float32_matmul_precision("high")
    torch.backends.cudnn.benchmark = True
    model = KBRModule(DepthNet(enc[0], pretrained=False), PoseNet(enc[1], pretrained=False, learn_K=True),
                      lr=1e-4, weight_decay=1e-3, scheduler={"warmup": 0, "step_size": 0}, log_images_every_n_steps=0,
                      channels_last=True)
    marks: list[tuple[float, float]] = []

    class Marks(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            if cuda:
                torch.cuda.synchronize()
            marks.append((time.perf_counter(), loader.wait_s))

    trainer = L.Trainer(accelerator="gpu" if cuda else "cpu", devices=1, max_epochs=1, precision="bf16-mixed" if cuda
                        else 32, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, limit_val_batches=0, num_sanity_val_steps=0, callbacks=[Marks()])
    trainer.fit(model, train_dataloaders=loader)
    (t0, w0), (t1, w1) = marks[skip - 1], marks[-1]
    n = len(marks) - skip
    return {"workers": workers, "batches_timed": n, "batch_size": 4, "precision": "bf16-mixed" if cuda else "32",
            "data_wait_frac": (w1 - w0) / (t1 - t0), "step_wall_s": (t1 - t0) / n, "samples_per_s": 4 * n / (t1 - t0),
            "data_wait_s_per_batch": (w1 - w0) / n, "model": list(enc), "fixture": "720p SlowTV JPEG (noise texture)"}


def smoke_part(cuda: bool, tiny: bool, work: Path) -> dict:
    """The README's main job at smoke scale, in a fresh folder."""
    env = {**os.environ, "KBR_SMOKE": "1", "KBR_LOG_DIR": str(work / "outputs"), "WANDB_MODE": "disabled"}
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, str(ROOT / "train.py"), "logger=csv"], cwd=work, env=env,
                       capture_output=True, text=True, timeout=480)
    res = {"rc": p.returncode, "wall_s": time.perf_counter() - t0}
    found = sorted((work / "outputs").glob("runs/*/*/*/results/*_last_lsqr.yaml"))
    if found:
        import yaml

        res["results"] = str(found[0].relative_to(work))
        res["AbsRel"] = yaml.safe_load(found[0].read_text()).get("AbsRel")
    if p.returncode != 0:
        res["stderr_tail"] = p.stderr[-2000:]
    return res


def predict_part(cuda: bool, tiny: bool, work: Path) -> dict:
    out = work / "inference.json"
    args = ["--quick"] if tiny else ["--models", "paper", "--device", "cuda", "--precision", "bf16",
                                     "--batch-sizes", "1", "4"]
    p = subprocess.run([sys.executable, str(BENCH / "inference.py"), *args, "--out", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    if p.returncode != 0 or not out.is_file():
        return {"error": f"inference.py exited {p.returncode}", "stderr_tail": p.stderr[-2000:]}
    return json.loads(out.read_text())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    p.add_argument("--tiny", action="store_true", help="smoke sizes on the CPU (the default without a GPU)")
    p.add_argument("--cache-dir", type=Path, default=Path(tempfile.gettempdir()) / "kbr_bench_data_loading")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    args = p.parse_args(argv)
    import torch

    cuda = torch.cuda.is_available() and not args.tiny
    tiny = not cuda
    result = {"device": torch.cuda.get_device_name(0) if cuda else "cpu", "tiny": tiny, "torch": torch.__version__,
              "cpus": os.cpu_count(), "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    t_all, failed = time.perf_counter(), False
    with tempfile.TemporaryDirectory(prefix="kbr_gpu_check_") as tmp:
        work = Path(tmp)
        for part in args.parts:
            t0 = time.perf_counter()
            print(f"gpu_check: {part} ...", file=sys.stderr, flush=True)
            try:
                if part == "step":
                    r = step_part(cuda, tiny)
                elif part == "data":
                    r = data_part(cuda, tiny, args.cache_dir)
                elif part == "smoke":
                    r = smoke_part(cuda, tiny, work)
                else:
                    r = predict_part(cuda, tiny, work)
            except Exception as e:  # noqa: BLE001 - one part's failure must not hide the others' numbers
                r = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()[-2000:]}
            failed |= "error" in r or r.get("rc", 0) != 0 or any(
                isinstance(v, dict) and "error" in v for v in r.values())
            r["part_wall_s"] = time.perf_counter() - t0
            result[part] = r
            print(f"gpu_check: {part} done in {r['part_wall_s']:.0f} s", file=sys.stderr, flush=True)
    result["wall_s"] = time.perf_counter() - t_all
    emit(result, True, args.out)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
