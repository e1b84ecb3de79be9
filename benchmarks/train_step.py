#!/usr/bin/env python
"""Time one KBR training step (no data loading) at the probe configurations of the official code.

    python benchmarks/train_step.py --preset P1 [--precision 32|bf16-mixed] [--steps 10] [--warmup 2] [--json]
    python benchmarks/train_step.py --preset P2 --steps 5 --json
    python benchmarks/train_step.py --preset P1 --compile --warmup 2      # torch.compile (model.compile=true)
    python benchmarks/train_step.py --preset P2 --device cuda [--cudnn-benchmark] [--no-channels-last] --json
    python benchmarks/train_step.py --preset demo [--no-keep-freed-memory] [--steps 20] [--json]

P1: ResNet-18 depth + ResNet-18 pose at 192x320; P2: ConvNeXt-B depth + ConvNeXt-T pose at 384x640
(the paper's networks); T: ResNet-10t at 64x96, a smoke test. All: batch 4, two supports (k = -1, +1), learned K, no AR-Aug, min
reprojection + automask + edge-aware smoothness over 4 scales, forward + backward + AdamW step, driven
by a Lightning Trainer on the CPU (or one GPU with ``--device cuda``: every timestamp after a CUDA
synchronisation, the peak allocated GPU memory reported), as a probe script run from a checkout of the official code drives its
``MonoDepthModule`` on the same synthetic batch (a smooth random texture, supports shifted by +-4 px).

demo: the default ``python train.py`` configuration as it is composed (model, loss, data, trainer
precision), fed by its own data loader (the embedded dataset, rendered first when missing), so the
split has a fifth part, the data wait; it also prints the networks' FLOP count per step (forward and
backward, ``torch.utils.flop_counter``), their achieved FLOP/s timed alone, and ``fixed_batch_loss``,
the loss of the first batch with a fixed automask-noise seed, to compare two versions' maths.

Prints ``step_s_median``, ``step_s_min``, ``peak_rss_mib`` and the split: network forward (depth and
pose), loss (view synthesis, photometric, smoothness), backward, optimiser. Each preset runs in its own
process so that the peak RSS is its own (``--worker`` is that process).
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from pathlib import Path

from bench_io import emit, matmul_gflops, print_worker_result, run_worker

PRESETS = {
    "P1": dict(depth="resnet18", pose="resnet18", shape=(192, 320), steps=10),
    "P2": dict(depth="convnext_base", pose="convnext_tiny", shape=(384, 640), steps=5),
    "T": dict(depth="resnet10t", pose="resnet10t", shape=(64, 96), steps=2),   # a smoke test, not a probe
    "demo": dict(steps=20),   # the composed default configuration (run_demo_worker)
}


def make_batch(shape, b: int = 4, seed: int = 0) -> dict:
    """Our batch layout for the probe's synthetic batch: target + supports shifted by -4/+4 px."""
    import torch
    import torch.nn.functional as F

    h, w = shape
    g = torch.Generator().manual_seed(seed)
    pad = 8
    canvas = torch.rand(b, 3, h // 8, (w + 2 * pad) // 8, generator=g)
    canvas = F.interpolate(canvas, size=(h, w + 2 * pad), mode="bilinear", align_corners=False)
    canvas = (canvas + 0.05 * torch.rand(canvas.shape, generator=g)).clamp(0, 1)
    frames = torch.stack([canvas[..., pad:pad + w], canvas[..., pad - 4:pad - 4 + w], canvas[..., pad + 4:pad + 4 + w]], 1)
    K = torch.eye(4).repeat(b, 1, 1)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2] = 0.58 * w, 1.92 * h, 0.5 * w, 0.5 * h
    return {"imgs": frames.contiguous(), "imgs_aug": frames.clone(), "K": K,
            "offsets": torch.tensor([[-1, 1]] * b), "redraws": torch.zeros(b, dtype=torch.long)}


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def summary(v: list[float]) -> dict:
    return {"median": statistics.median(v), "min": min(v), "max": max(v), "n": len(v)} if v else {}


def now(cuda: bool) -> float:
    """Wall clock after the queued GPU work (on CUDA the split and step times need the sync)."""
    if cuda:
        import torch

        torch.cuda.synchronize()
    return time.perf_counter()


class NetTimer:
    """Wall time of every forward of one module (pre/post hooks)."""

    def __init__(self, module, cuda: bool = False):
        self.times, self.t0 = [], 0.0
        module.register_forward_pre_hook(lambda m, a: setattr(self, "t0", now(cuda)))
        module.register_forward_hook(lambda m, a, o: self.times.append(now(cuda) - self.t0))


def step_timer(t: dict, rows: list, losses: list, depth_t: NetTimer, pose_t: NetTimer, cuda: bool, label: str, total: int):
    """A Lightning callback that splits each training step into data wait (the time from the end of
    the previous step to this one's start), network forward, loss, backward and optimiser."""
    import lightning as L

    class StepTimer(L.Callback):
        last_end = None

        def on_train_batch_start(self, trainer, pl_module, b, i):
            t.clear()
            t["start"] = now(cuda)
            t["wait"] = t["start"] - self.last_end if self.last_end is not None else float("nan")
            self.n_depth, self.n_pose = len(depth_t.times), len(pose_t.times)

        def on_before_backward(self, trainer, pl_module, loss):
            t["bwd0"] = now(cuda)
            losses.append(float(loss.detach()))

        def on_after_backward(self, trainer, pl_module):
            t["bwd1"] = now(cuda)

        def on_before_optimizer_step(self, trainer, pl_module, optimizer):
            t["opt0"] = now(cuda)

        def on_train_batch_end(self, trainer, pl_module, outputs, b, i):
            end = self.last_end = now(cuda)
            depth, pose = sum(depth_t.times[self.n_depth:]), sum(pose_t.times[self.n_pose:])
            rows.append({"step": end - t["start"], "data_wait": t["wait"], "forward": depth + pose,
                         "loss": t["bwd0"] - t["start"] - depth - pose, "backward": t["bwd1"] - t["bwd0"],
                         "optimiser": end - t["opt0"], "depth_fwd": depth, "pose_fwd": pose})
            print(f"[{label}] step {len(rows)}/{total}: {rows[-1]['step']:.3f} s (rss {peak_rss_mib():.0f} MiB)",
                  file=sys.stderr, flush=True)

    return StepTimer()


def network_flops(model, batch: dict, timed: bool = True) -> dict:
    """FLOPs of one forward and backward of the depth and pose networks on ``batch`` (the training
    step's calls: the target through the depth network, every (target, support) pair through the
    pose network), and (``timed``) their wall time alone (median of 3 after one untimed).

    The forward is counted (``torch.utils.flop_counter``); the backward is taken as twice the forward
    (the input and the weight gradients, one forward each): the counter's own backward formula counts
    a grouped (depthwise) convolution's gradient as a dense one, 2.8x the true total at P2 (ConvNeXt's
    7x7 depthwise convolutions)."""
    from torch.utils.flop_counter import FlopCounterMode

    x, sup, off = batch["imgs_aug"][:, 0], batch["imgs_aug"][:, 1:], batch["offsets"]

    def depth():
        return sum(d.mean() for d in model.depth_net(x).values())

    def pose():
        T, K = model.predict_poses(x, sup, off)
        return T.sum() + (K.sum() if K is not None else 0)

    out = {}
    for name, forward in (("depth", depth), ("pose", pose)):
        with FlopCounterMode(display=False) as fc:
            loss = forward()
        loss.backward()
        out[name] = {"gflop_fwd": fc.get_total_flops() / 1e9, "gflop_fwd_bwd": 3 * fc.get_total_flops() / 1e9}

        def fn(forward=forward):
            forward().backward()

        if timed:
            times = []
            for _ in range(4):
                t0 = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t0)
            out[name]["s_fwd_bwd"] = statistics.median(times[1:])
    model.zero_grad(set_to_none=True)
    g = sum(v["gflop_fwd_bwd"] for v in out.values())
    if not timed:
        return {**out, "gflop_per_step": g}
    s = sum(v["s_fwd_bwd"] for v in out.values())
    return {**out, "gflop_per_step": g, "networks_s": s, "achieved_gflops": g / s}


def add_roof(res: dict, gflops_before: float, threads: int) -> None:
    """The machine's matmul rate before and after, and the networks' FLOPs (convolutions and matrix
    products, forward + backward) over the step's median time as a fraction of that rate: the roof."""
    g = {"before": gflops_before, "after": matmul_gflops(threads)}
    res["matmul_gflops"] = g
    res["roof_fraction"] = res["flops"]["gflop_per_step"] / res["step_s_median"] / max(g["before"], g["after"])


def run_demo_worker(args) -> dict:
    """The default training configuration, step by step, on its own data loader."""
    import lightning as L
    import torch
    from hydra.utils import instantiate

    from kbr.config import compose_config

    if args.keep_freed_memory:
        from kbr.malloc import keep_freed_memory

        keep_freed_memory()
    torch.set_num_threads(args.threads)
    gflops_before = matmul_gflops(args.threads)
    out_dir = Path(args.out_dir or "outputs/benchmarks/train_step_demo").resolve()
    overrides = ["logger=none"] + ([f"data.root={args.data_root}"] if args.data_root else [])
    cfg = compose_config(overrides, out_dir)
    L.seed_everything(cfg.seed, workers=True)
    datamodule = instantiate(cfg.data, _partial_=True)(ar_aug=instantiate(cfg.aug.aspect_ratio))
    datamodule.prepare_data()
    datamodule.setup("fit")
    model = instantiate(cfg.model, **cfg.loss, log_images_every_n_steps=0)
    first = next(iter(datamodule.train_dataloader()))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        fixed_loss = float(model.forward_losses(first)[0].detach())
    flops = network_flops(model, first)
    depth_t, pose_t = NetTimer(model.depth_net), NetTimer(model.pose_net)
    total = args.warmup + args.steps
    t: dict = {}
    rows: list[dict] = []
    losses: list[float] = []
    trainer = L.Trainer(accelerator="cpu", devices=1, max_steps=total, precision=cfg.trainer.precision, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        limit_val_batches=0, num_sanity_val_steps=0,
                        callbacks=[step_timer(t, rows, losses, depth_t, pose_t, False, "demo", total)])
    trainer.fit(model, datamodule=datamodule)
    timed = rows[args.warmup:]
    shape = list(first["imgs"].shape)
    res = {"preset": "demo", "depth": cfg.model.depth_net.encoder, "pose": cfg.model.pose_net.encoder,
            "shape": shape[-2:], "batch_size": shape[0], "supports": shape[1] - 1, "precision": str(cfg.trainer.precision),
            "threads": args.threads, "num_workers": int(cfg.data.num_workers), "keep_freed_memory": args.keep_freed_memory,
            "step_s_median": statistics.median(r["step"] for r in timed), "step_s_min": min(r["step"] for r in timed),
            "step_with_wait_s_median": statistics.median(r["step"] + r["data_wait"] for r in timed),
            "peak_rss_mib": peak_rss_mib(), "fixed_batch_loss": fixed_loss, "losses": losses,
            "split_s_median": {k: statistics.median(r[k] for r in timed) for k in timed[0] if k != "step"},
            "flops": flops, "step_s": summary([r["step"] for r in timed])}
    add_roof(res, gflops_before, args.threads)
    return res


def run_step_worker(args) -> dict:
    if args.preset == "demo":
        return run_demo_worker(args)
    import lightning as L
    import torch
    from torch.utils.data import DataLoader

    from kbr.module import KBRModule
    from kbr.nets import DepthNet, PoseNet

    torch.set_num_threads(args.threads)
    torch.set_float32_matmul_precision(args.matmul)
    cuda = args.device == "cuda"
    if cuda and not torch.cuda.is_available():
        raise SystemExit("train_step: --device cuda but torch sees no GPU")
    torch.backends.cudnn.benchmark = args.cudnn_benchmark
    spec = PRESETS[args.preset]
    torch.manual_seed(42)
    gflops_before = None if cuda else matmul_gflops(args.threads)
    model = KBRModule(DepthNet(spec["depth"], pretrained=False), PoseNet(spec["pose"], pretrained=False, learn_K=True),
                      lr=1e-4, weight_decay=1e-3, scheduler={"warmup": 0, "step_size": 0}, log_images_every_n_steps=0,
                      channels_last=args.channels_last)
    batch = make_batch(spec["shape"])
    # Counted on the eager networks before the step (the counter and compiled graphs do not mix).
    flops = network_flops(model, batch, timed=False) if not cuda else None
    if args.compile:
        model = KBRModule(model.depth_net, model.pose_net, lr=1e-4, weight_decay=1e-3,
                          scheduler={"warmup": 0, "step_size": 0}, log_images_every_n_steps=0,
                          channels_last=args.channels_last, compile=True)
    # Hooks on a compiled network would be traced into it (and break its graph): compiled, the
    # networks' forward is not timed apart from the loss ("forward" 0, "loss" both).
    timed_nets = (torch.nn.Module(), torch.nn.Module()) if args.compile else (model.depth_net, model.pose_net)
    depth_t, pose_t = NetTimer(timed_nets[0], cuda), NetTimer(timed_nets[1], cuda)
    total = args.warmup + args.steps
    t: dict = {}
    rows: list[dict] = []
    losses: list[float] = []
    loader = DataLoader(range(total), batch_size=1, collate_fn=lambda _: {k: v.clone() for k, v in batch.items()})
    trainer = L.Trainer(accelerator="gpu" if cuda else "cpu", devices=1, max_steps=total, max_epochs=1, precision=args.precision,
                        logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        limit_val_batches=0, num_sanity_val_steps=0,
                        callbacks=[step_timer(t, rows, losses, depth_t, pose_t, cuda, args.preset, total)])
    trainer.fit(model, train_dataloaders=loader)
    timed = rows[args.warmup:]
    res = {"preset": args.preset, **{k: spec[k] for k in ("depth", "pose")}, "shape": list(spec["shape"]),
           "batch_size": 4, "precision": str(args.precision), "threads": args.threads, "matmul": args.matmul,
           "channels_last": args.channels_last, "device": args.device, "cudnn_benchmark": args.cudnn_benchmark,
           "peak_gpu_mib": torch.cuda.max_memory_allocated() / 2 ** 20 if cuda else None, "allocator": os.environ.get("KBR_ALLOCATOR_LABEL", "default"),
           "step_s_median": statistics.median(r["step"] for r in timed), "step_s_min": min(r["step"] for r in timed),
           "peak_rss_mib": peak_rss_mib(), "losses": losses,
           "split_s_median": {k: statistics.median(r[k] for r in timed) for k in timed[0] if k not in ("step", "data_wait")},
           "step_s": summary([r["step"] for r in timed]), "warmup_step_s": [r["step"] for r in rows[:args.warmup]],
           "params": {"depth": sum(p.numel() for p in model.depth_net.parameters()),
                      "pose": sum(p.numel() for p in model.pose_net.parameters())},
           "compile": args.compile, "flops": flops}
    if not cuda:
        add_roof(res, gflops_before, args.threads)
    if args.compile:
        res["compile_s"] = res["warmup_step_s"][0] - res["step_s_median"]
    return res


def print_table(results: list[dict]) -> None:
    print(f"{'preset':<6} {'precision':<10} {'step med':>9} {'step min':>9} {'wait':>7} {'fwd':>7} {'loss':>7} "
          f"{'bwd':>7} {'optim':>7} {'peak RSS':>9}")
    for r in results:
        s = r["split_s_median"]
        wait = f"{s['data_wait']:7.3f}" if "data_wait" in s else f"{'-':>7}"
        print(f"{r['preset']:<6} {r['precision']:<10} {r['step_s_median']:9.3f} {r['step_s_min']:9.3f} {wait} "
              f"{s['forward']:7.3f} {s['loss']:7.3f} {s['backward']:7.3f} {s['optimiser']:7.3f} "
              f"{r['peak_rss_mib']:8.0f}M")
        if "matmul_gflops" in r:
            g = r["matmul_gflops"]
            print(f"  machine: 2048^2 fp32 matmul {g['before']:.0f} / {g['after']:.0f} GFLOP/s before / after on "
                  f"{r['threads']} threads; networks {r['flops']['gflop_per_step']:.1f} GFLOP per step (forward + "
                  f"backward) = {r['roof_fraction']:.0%} of that roof"
                  + (f"; compile {r['compile_s']:.1f} s (first step minus the median)" if r.get("compile") else ""))
        if r.get("flops") and "networks_s" in r["flops"]:
            f = r["flops"]
            print(f"  networks: {f['gflop_per_step']:.1f} GFLOP per step (depth {f['depth']['gflop_fwd_bwd']:.1f}, "
                  f"pose {f['pose']['gflop_fwd_bwd']:.1f}; forward + backward), {f['networks_s']:.3f} s alone: "
                  f"{f['achieved_gflops']:.0f} GFLOP/s; fixed-batch loss {r['fixed_batch_loss']:.7f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=[*PRESETS, "all"], default="P1", help="probe configuration (default: P1)")
    p.add_argument("--precision", default="32", help="Lightning precision: 32 or bf16-mixed (default: 32)")
    p.add_argument("--steps", type=int, default=None, help="timed steps (default: P1 10, P2 5)")
    p.add_argument("--warmup", type=int, default=2, help="untimed first steps (default: 2)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default: 2)")
    p.add_argument("--matmul", default="high", help="torch.set_float32_matmul_precision (default: high, as the "
                                                      "official cfg and preset=paper)")
    p.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=True,
                   help="channels_last networks, as conf/model/*.yaml (default: on; --no-channels-last: off)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="where the step runs (default: cpu)")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=False,
                   help="P1/P2: model.compile=true, torch.compile on the networks and the photometric loss "
                        "(the first warm-up step includes the compilation; default: off)")
    p.add_argument("--cudnn-benchmark", action=argparse.BooleanOptionalAction, default=False,
                   help="torch.backends.cudnn.benchmark (preset=paper turns it on; default here: off)")
    p.add_argument("--keep-freed-memory", action=argparse.BooleanOptionalAction, default=True,
                   help="demo: glibc malloc keeps freed blocks, as train.py's keep_freed_memory (default: on)")
    p.add_argument("--data-root", help="demo: the embedded dataset's folder (default: the config's, rendered if missing)")
    p.add_argument("--out-dir", help="demo: the composed config's output folder (default: outputs/benchmarks/train_step_demo)")
    p.add_argument("--json", action="store_true", help="print the results as JSON after the table")
    p.add_argument("--out", help="also write the JSON results to this file")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.precision == "32":
        args.precision = 32
    if args.worker:
        if args.steps is None:
            args.steps = PRESETS[args.preset]["steps"]
        print_worker_result(run_step_worker(args))
        return 0
    results = []
    for preset in (["P1", "P2"] if args.preset == "all" else [args.preset]):
        cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--preset", preset, "--precision",
               str(args.precision), "--warmup", str(args.warmup), "--threads", str(args.threads), "--matmul", args.matmul]
        if args.steps is not None:
            cmd += ["--steps", str(args.steps)]
        cmd.append("--channels-last" if args.channels_last else "--no-channels-last")
        cmd += ["--device", args.device, "--cudnn-benchmark" if args.cudnn_benchmark else "--no-cudnn-benchmark"]
        cmd.append("--keep-freed-memory" if args.keep_freed_memory else "--no-keep-freed-memory")
        cmd.append("--compile" if args.compile else "--no-compile")
        cmd += [f"--data-root={args.data_root}"] if args.data_root else []
        cmd += [f"--out-dir={args.out_dir}"] if args.out_dir else []
        rc, result = run_worker(cmd, cwd=Path(__file__).resolve().parent.parent)
        if result is None:
            print(f"train_step: {preset} failed (exit {rc})", file=sys.stderr)
            return 1
        results.append(result)
    print_table(results)
    emit(results, args.json, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
