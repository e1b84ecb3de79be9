#!/usr/bin/env python
"""Depth inference speed and memory of the small and the paper model, through kbr-predict's library path.

    python benchmarks/inference.py [--models small paper] [--backends eager onnxruntime] [--shape 384 640]
                                   [--batch-sizes 1 4] [--threads 1 2] [--device cpu|cuda] [--precision fp32|bf16]
                                   [--json] [--quick]

Models (random weights: speed does not depend on them):

    small   conf/model/small.yaml: DepthNet(resnet10t, decoder channels [8, 16, 32, 64, 128], 4 scales)
    paper   conf/model/kbr.yaml:   DepthNet(convnext_base.fb_in1k, pretrained=False, decoder [16, 32, 64, 128, 256])

each wrapped in ``kbr.predict.KBRModel`` (what ``kbr.load_model`` returns for a checkpoint) and measured two ways:

- ``network``: ``kbr-predict``'s forward (``kbr.predict.Predictor.disparities``: the depth net's finest
  sigmoid disparity, under bf16 autocast with ``--precision bf16``) on a (B, 3, H, W) batch, for every
  ``--threads`` x ``--batch-sizes`` pair: median seconds per batch over ``--iters`` runs after
  ``--warmup`` runs, images/s = B / median;
- ``kbr-predict``: ``kbr.predict.run`` end to end (the model passed in, so no checkpoint is read) on
  ``--e2e-images`` JPEG images of 2H x 2W (resized to the H x W network input as kbr-predict does):
  decoding (in its background thread), preprocessing, the forward, upsampling to the image size and
  writing ``<name>.npy`` + the turbo ``<name>.png``; per batch size, with the largest ``--threads``.

``--backends onnxruntime`` (on by default, CPU only) also measures the same network exported by
``kbr-export`` (``kbr.export.export_model``: ONNX opset 17, dynamic axes, checked against eager at
--shape) and run by ``kbr.export.OnnxDepth`` on onnxruntime's CPU provider with ``intra_op_num_threads``
= each ``--threads`` value: the ``network`` timing only (kbr-predict runs PyTorch). Its process imports
numpy and onnxruntime, not PyTorch; the export runs in a process of its own before it.

Every model and backend runs in its own process, so ``peak_rss_mib`` (after the network runs, and at the
end) is its own (Linux: VmHWM; ru_maxrss would carry the parent's); with CUDA also the peak allocated GPU
memory. ``--device cuda`` skips cleanly (exit 0, ``skipped`` in the JSON) where no GPU exists; bf16 is
CUDA-only, as in kbr-predict. On CUDA only the largest ``--threads`` value runs. Loading a real checkpoint
adds its state dict to the RSS (about 4 bytes per parameter).

``--quick``: a smoke test (small model, 96x160, batch 1, 1 thread, 1 iteration, 2 images, both backends):
not representative.
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

from bench_io import emit, print_worker_result, run_worker

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

BACKENDS = ("eager", "onnxruntime")
MODELS = {
    "small": dict(encoder="resnet10t", decoder_channels=[8, 16, 32, 64, 128], config="conf/model/small.yaml"),
    "paper": dict(encoder="convnext_base.fb_in1k", decoder_channels=[16, 32, 64, 128, 256],
                  config="conf/model/kbr.yaml"),
}


def peak_rss_mib() -> float:
    """This process's peak RSS. Linux: VmHWM, the high-water mark of its own memory map. Not ru_maxrss,
    which survives fork + exec: a worker would report at least its parent's RSS (about 500 MiB once
    the parent has imported PyTorch), whatever it uses itself."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def build_model(name: str, device):
    """The model's depth net with random weights, as a KBRModel in eval mode on ``device``."""
    from kbr.nets import DepthNet
    from kbr.predict import KBRModel

    spec = MODELS[name]
    depth = DepthNet(spec["encoder"], pretrained=False, num_scales=4, decoder_channels=tuple(spec["decoder_channels"]))
    return KBRModel(depth, None, 0.1, 100.0).to(device).eval()


def predictor(model, device, batch_size: int, precision: str, out: Path):
    """kbr-predict's batch predictor for ``model`` (no inputs: only its forward is used)."""
    from kbr.predict import PredictOptions, Predictor, RunReport

    opts = PredictOptions(ckpt=Path("<in-memory>"), inputs=[], out=out, batch_size=batch_size, device=str(device),
                          precision=precision, progress=False)
    return Predictor(model, opts, device, RunReport(), None, None)


def sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_network(model, device, shape, batch_size: int, precision: str, warmup: int, iters: int, out: Path) -> dict:
    """Seconds per forward of a (B, 3, H, W) batch through kbr-predict's forward."""
    import torch

    pred = predictor(model, device, batch_size, precision, out)
    x = torch.rand(batch_size, 3, *shape, generator=torch.Generator().manual_seed(0))
    for _ in range(warmup):
        pred.disparities(x)
    sync(device)
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        pred.disparities(x)     # moves x to the device: a real batch arrives on the host too
        sync(device)
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    return {"batch_size": batch_size, "s_median": med, "s_min": min(times), "iters": iters,
            "images_per_s": batch_size / med}


def write_inputs(folder: Path, n: int, shape) -> None:
    """n JPEG (q95) images of 2H x 2W with smooth colour structure and fine noise."""
    import cv2
    import numpy as np

    rng = np.random.default_rng(0)
    h, w = 2 * shape[0], 2 * shape[1]
    folder.mkdir(parents=True)
    for i in range(n):
        coarse = rng.uniform(0, 255, (h // 16 + 1, w // 16 + 1, 3)).astype(np.float32)
        img = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC) + rng.normal(0, 8, (h, w, 3))
        cv2.imwrite(str(folder / f"img{i:03d}.jpg"), np.clip(img, 0, 255).astype(np.uint8),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])


def time_end_to_end(model, device, shape, batch_size: int, precision: str, inputs: Path, out: Path) -> dict:
    """kbr.predict.run on the folder of inputs: images/s as kbr-predict reports it."""
    from kbr.predict import PredictOptions, run

    opts = PredictOptions(ckpt=Path("<in-memory>"), inputs=[str(inputs)], out=out, width=shape[1], height=shape[0],
                          batch_size=batch_size, device=str(device), precision=precision, progress=False)
    report = run(opts, model)
    if report.failures:
        raise RuntimeError(f"kbr-predict failures: {report.failures}")
    return {"batch_size": batch_size, "images": len(report.written), "seconds": report.seconds,
            "images_per_s": report.images_per_s}


def run_inference_worker(args) -> dict:
    """One model: every threads x batch-size network timing, then kbr-predict end to end."""
    import torch

    device = torch.device(args.device)
    shape = tuple(args.shape)
    threads = [max(args.threads)] if device.type == "cuda" else args.threads
    torch.manual_seed(0)
    t = time.perf_counter()
    model = build_model(args.models[0], device)
    build_s = time.perf_counter() - t
    res = {"model": args.models[0], "backend": "eager", **MODELS[args.models[0]], "device": str(device),
           "precision": args.precision,
           "shape": list(shape), "build_s": build_s, "params": sum(p.numel() for p in model.parameters()),
           "rss_after_build_mib": peak_rss_mib(), "network": [], "kbr_predict": []}
    if device.type == "cuda":
        res["gpu"] = torch.cuda.get_device_name(device)
        torch.cuda.reset_peak_memory_stats(device)
    with tempfile.TemporaryDirectory() as d:
        for n in threads:
            torch.set_num_threads(n)
            for b in args.batch_sizes:
                r = time_network(model, device, shape, b, args.precision, args.warmup, args.iters, Path(d) / "o")
                res["network"].append({"threads": n, **r})
                print(f"[{args.models[0]}] threads {n} batch {b}: {r['images_per_s']:.2f} images/s", file=sys.stderr)
        res["peak_rss_network_mib"] = peak_rss_mib()
        if args.e2e_images > 0:
            torch.set_num_threads(max(threads))
            write_inputs(Path(d) / "in", args.e2e_images, shape)
            for b in args.batch_sizes:
                r = time_end_to_end(model, device, shape, b, args.precision, Path(d) / "in", Path(d) / f"out{b}")
                res["kbr_predict"].append({"threads": max(threads), **r})
    res["peak_rss_mib"] = peak_rss_mib()
    if device.type == "cuda":
        res["peak_gpu_mib"] = torch.cuda.max_memory_allocated(device) / 2 ** 20
    return res


def run_export_worker(args) -> dict:
    """The model (seed 0, as the eager worker builds it) exported to ONNX at ``args.onnx``."""
    import torch

    from kbr.export import export_model

    torch.manual_seed(0)
    model = build_model(args.models[0], torch.device("cpu"))
    report = export_model(model, "onnx", args.onnx, sizes=[tuple(args.shape)])
    return {"export_s": report.export_s, "check_s": report.check_s,
            "max_abs_diff": max(c.max_abs for c in report.checks), "onnx_mib": report.bytes / 2 ** 20}


def run_onnx_worker(args) -> dict:
    """The exported network on onnxruntime (CPU): every threads x batch-size timing, as time_network."""
    import numpy as np
    import onnxruntime

    from kbr.export import OnnxDepth

    shape = tuple(args.shape)
    res = {"model": args.models[0], "backend": "onnxruntime", "onnxruntime": onnxruntime.__version__,
           "device": "cpu", "precision": "fp32", "shape": list(shape), "network": [], "kbr_predict": [],
           "torch_imported": "torch" in sys.modules}
    rng = np.random.default_rng(0)
    for n in args.threads:
        t = time.perf_counter()
        runner = OnnxDepth(args.onnx, threads=n)
        res.setdefault("build_s", time.perf_counter() - t)
        res.setdefault("rss_after_build_mib", peak_rss_mib())
        for b in args.batch_sizes:
            x = rng.random((b, 3, *shape), dtype=np.float32)
            for _ in range(args.warmup):
                runner(x)
            times = []
            for _ in range(args.iters):
                t = time.perf_counter()
                runner(x)
                times.append(time.perf_counter() - t)
            med = statistics.median(times)
            res["network"].append({"threads": n, "batch_size": b, "s_median": med, "s_min": min(times),
                                   "iters": args.iters, "images_per_s": b / med})
            print(f"[{args.models[0]} onnxruntime] threads {n} batch {b}: {b / med:.2f} images/s", file=sys.stderr)
        del runner
    res["peak_rss_network_mib"] = res["peak_rss_mib"] = peak_rss_mib()
    res["torch_imported"] = "torch" in sys.modules
    return res


def backend_skip_reason(backend: str, device: str) -> str | None:
    """Why a backend cannot run here (None: it can)."""
    if backend == "onnxruntime":
        if device.startswith("cuda"):
            return "onnxruntime is measured on CPU only"
        import importlib.util

        if importlib.util.find_spec("onnxruntime") is None or importlib.util.find_spec("onnx") is None:
            return "onnx/onnxruntime are not installed (pip install 'kbr[export]')"
    return None


def skip_reason(device: str, precision: str) -> str | None:
    """Why this device/precision cannot run here (None: it can). PyTorch is imported only for CUDA:
    the parent stays small (it does not measure anything itself)."""
    if precision == "bf16" and not device.startswith("cuda"):
        return "--precision bf16 is CUDA-only (as in kbr-predict)"
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            return f"--device {device}: CUDA is not available on this machine"
    return None


def print_table(results: list[dict]) -> None:
    print(f"{'model':<6} {'backend':<11} {'device':<7} {'prec':<5} {'shape':>8} {'threads':>7} {'batch':>5} "
          f"{'s/batch':>8} {'images/s':>9} {'e2e img/s':>10} {'peak RSS':>9}")
    for r in results:
        e2e = {(x["threads"], x["batch_size"]): x["images_per_s"] for x in r["kbr_predict"]}
        for n in r["network"]:
            x = e2e.get((n["threads"], n["batch_size"]))
            print(f"{r['model']:<6} {r['backend']:<11} {r['device']:<7} {r['precision']:<5} "
                  f"{'x'.join(map(str, r['shape'])):>8} {n['threads']:7d} {n['batch_size']:5d} {n['s_median']:8.3f} "
                  f"{n['images_per_s']:9.2f} {'' if x is None else f'{x:.2f}':>10} {r['peak_rss_mib']:8.0f}M")
        if r["backend"] == "onnxruntime":
            print(f"  {r['model']} onnxruntime {r['onnxruntime']}: peak RSS {r['peak_rss_mib']:.0f} MiB (PyTorch "
                  f"{'imported' if r['torch_imported'] else 'not imported'}); ONNX file {r['onnx_mib']:.1f} MiB, "
                  f"max |onnxruntime - eager| {r['max_abs_diff']:.1e}")
            continue
        gpu = f", peak GPU memory {r['peak_gpu_mib']:.0f} MiB" if "peak_gpu_mib" in r else ""
        print(f"  {r['model']}: {r['params'] / 1e6:.1f} M parameters, peak RSS {r['peak_rss_network_mib']:.0f} MiB "
              f"after the network runs, {r['peak_rss_mib']:.0f} MiB with kbr-predict{gpu}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", nargs="+", choices=list(MODELS), default=["small", "paper"],
                   help="models to measure, each in its own process (default: small paper)")
    p.add_argument("--backends", nargs="+", choices=BACKENDS, default=list(BACKENDS),
                   help="eager: PyTorch (kbr-predict's path); onnxruntime: the kbr-export ONNX file on CPU; each "
                        "model x backend in its own process (default: eager onnxruntime)")
    p.add_argument("--shape", type=int, nargs=2, default=(384, 640), metavar=("H", "W"),
                   help="network input size, multiples of 32 (default: 384 640)")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 4], help="batch sizes (default: 1 4)")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                   help="torch CPU threads (CUDA: the largest only) (default: 1 2)")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N] (default: cpu)")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                   help="fp32, or bf16 autocast (CUDA only) (default: fp32)")
    p.add_argument("--iters", type=int, default=None, help="timed forwards per setting (default: 3 on CPU, 20 on CUDA)")
    p.add_argument("--warmup", type=int, default=None, help="untimed forwards first (default: 1 on CPU, 5 on CUDA)")
    p.add_argument("--e2e-images", type=int, default=8,
                   help="images for the kbr-predict end-to-end run, 0 = skip it (default: 8)")
    p.add_argument("--quick", action="store_true",
                   help="smoke test: small model, 96x160, batch 1, 1 thread, 1 iteration, 2 images (default: off)")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object after the table")
    p.add_argument("--out", type=Path, help="also write the JSON to this file (default: none)")
    p.add_argument("--worker", choices=("eager", "onnxruntime", "export"), help=argparse.SUPPRESS)
    p.add_argument("--onnx", type=Path, help=argparse.SUPPRESS)   # the workers' ONNX file
    args = p.parse_args(argv)
    if args.quick:
        args.models, args.shape, args.batch_sizes, args.threads = ["small"], (96, 160), [1], [1]
        args.iters, args.warmup, args.e2e_images = 1, 1, 2
    cuda = args.device.startswith("cuda")
    args.iters = args.iters if args.iters is not None else (20 if cuda else 3)
    args.warmup = args.warmup if args.warmup is not None else (5 if cuda else 1)
    if args.worker:
        worker = {"eager": run_inference_worker, "onnxruntime": run_onnx_worker, "export": run_export_worker}
        print_worker_result(worker[args.worker](args))
        return 0
    if any(s % 32 for s in args.shape) or min(args.shape) < 64:
        p.error("--shape sides must be multiples of 32, at least 64")
    if min(args.batch_sizes) < 1 or min(args.threads) < 1 or args.iters < 1 or args.warmup < 0 or args.e2e_images < 0:
        p.error("--batch-sizes, --threads and --iters must be >= 1; --warmup and --e2e-images >= 0")
    config = {k: getattr(args, k) for k in ("models", "backends", "batch_sizes", "threads", "device", "precision",
                                            "iters", "warmup", "e2e_images")}
    config.update(shape=list(args.shape), cpus=os.cpu_count(), load_average=list(os.getloadavg()))
    reason = skip_reason(args.device, args.precision)
    if reason:
        print(f"inference: skipped: {reason}")
        out = {"config": config, "skipped": reason, "results": []}
        emit(out, args.json, args.out)
        return 0
    skipped = {b: r for b in args.backends if (r := backend_skip_reason(b, args.device))}
    for backend, why in skipped.items():
        print(f"inference: {backend} skipped: {why}", file=sys.stderr)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for model in args.models:
            common = [sys.executable, os.path.abspath(__file__), "--models", model, "--shape", *map(str, args.shape),
                      "--batch-sizes", *map(str, args.batch_sizes), "--threads", *map(str, args.threads),
                      "--iters", str(args.iters), "--warmup", str(args.warmup),
                      "--onnx", str(Path(tmp) / f"{model}.onnx")]
            for backend in (b for b in args.backends if b not in skipped):
                extra = {}
                if backend == "onnxruntime":   # export first, in a process of its own
                    rc, extra = run_worker([*common, "--worker", "export"], cwd=ROOT)
                    if extra is None:
                        print(f"inference: exporting {model} to ONNX failed (exit {rc})", file=sys.stderr)
                        return 1
                cmd = [*common, "--worker", backend, "--device", args.device, "--precision", args.precision,
                       "--e2e-images", str(args.e2e_images)]
                rc, result = run_worker(cmd, cwd=ROOT)
                if result is None:
                    print(f"inference: {model} ({backend}) failed (exit {rc})", file=sys.stderr)
                    return 1
                results.append({**result, **extra})
    print_table(results)
    out = {"config": config, "results": results, "skipped_backends": skipped}
    emit(out, args.json, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
