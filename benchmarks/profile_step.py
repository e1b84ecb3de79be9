#!/usr/bin/env python
"""Where a training step's time goes, forward and backward, region by region; ours beside the official code's.

    python benchmarks/profile_step.py --preset P1                               # ours
    python benchmarks/profile_step.py --preset P1 --official-root ../kbr_ref    # and the official code, alternating
    python benchmarks/profile_step.py --preset P2 --steps 2 --profile-steps 1 --json --out p2.json

Both sides run the probe configuration of ``benchmarks/train_step.py`` (P1: ResNet-18 depth and pose at
192x320, P2: ConvNeXt-B / ConvNeXt-T at 384x640; batch 4, two supports, learned K, min reprojection,
automask, smoothness over 4 scales, AdamW) on the same synthetic batch, in a plain loop (no Trainer),
each in its own process with the same thread count. The official side is its ``MonoDepthModule``'s
``training_step`` from a checkout (``--official-root``, or ``$KBR_REF``) on the batch of the official
speed probe (``--probe``, default ``../shared/bench/official_speed_probe.py``), with ``log_dict``
turned off as in the probe's manual mode; nothing in the checkout is changed, its functions are only
wrapped at run time to name the same regions.

The regions are ``kbr.profiling.GROUPS``: the networks, the intrinsics heads, view synthesis, the
photometric loss, SSIM, the minimum reprojection, automasking, smoothness (innermost wins). Forward
time is op self time by region; backward time is each autograd node's, credited to the region whose
forward op made it (``kbr.profiling.step_profile``). Printed: the unprofiled split (median, seconds),
the profiled table (ms per step; the profiler adds a little per op), and the backward nodes whose
time differs most between the two sides. Every time is given beside the machine's 2048^2 fp32
matmul rate on the same threads.
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import sys
import time
from pathlib import Path

from bench_io import emit, matmul_gflops, print_worker_result, run_worker
from train_step import PRESETS, make_batch, peak_rss_mib

DEFAULT_PROBE = Path(__file__).resolve().parents[2] / "shared" / "bench" / "official_speed_probe.py"


def ours(preset: str, channels_last: bool):
    """Our step on the probe batch: (step() -> loss, optimiser, parameter counts)."""
    import torch

    from kbr.module import KBRModule
    from kbr.nets import DepthNet, PoseNet
    from kbr.profiling import mark_module

    spec = PRESETS[preset]
    torch.manual_seed(42)
    model = KBRModule(DepthNet(spec["depth"], pretrained=False), PoseNet(spec["pose"], pretrained=False, learn_K=True),
                      lr=1e-4, weight_decay=1e-3, scheduler={"warmup": 0, "step_size": 0}, log_images_every_n_steps=0,
                      channels_last=channels_last)
    model.train()
    for head in ("focal", "offset"):
        mark_module(model.pose_net.decoders[head], "intrinsics_head")
    batch = make_batch(spec["shape"])
    opt = model.configure_optimizers()["optimizer"]

    def step():
        return model.forward_losses({k: v.clone() for k, v in batch.items()})[0]

    return step, opt, {"depth": sum(p.numel() for p in model.depth_net.parameters()),
                       "pose": sum(p.numel() for p in model.pose_net.parameters())}


def official(preset: str, root: str, probe_path: str):
    """The official ``MonoDepthModule`` on the probe's batch, its parts named by run-time wrappers."""
    import copy

    import torch

    root = str(Path(root).resolve())
    spec_probe = importlib.util.spec_from_file_location("official_speed_probe", probe_path)
    probe = importlib.util.module_from_spec(spec_probe)
    spec_probe.loader.exec_module(probe)
    os.chdir(root)
    sys.path.insert(0, root)
    import src  # noqa: F401  (the official package)
    import src.core.handlers as handlers
    import src.losses.photometric as photometric
    import src.losses.reconstruction as reconstruction
    import src.regularizers.smooth as smooth
    import src.tools.geometry as geometry
    from src.core.trainer import MonoDepthModule

    from kbr.profiling import labelled, mark_module

    geometry.ViewSynth.forward = labelled(geometry.ViewSynth.forward, "view_synthesis")
    photometric.PhotoError.forward = labelled(photometric.PhotoError.forward, "photometric")
    photometric.SSIMError.forward = labelled(photometric.SSIMError.forward, "ssim")
    reconstruction.ReconstructionLoss.apply_automask = labelled(reconstruction.ReconstructionLoss.apply_automask, "automask")
    smooth.SmoothReg.forward = labelled(smooth.SmoothReg.forward, "smoothness")
    handlers.disp_smooth = labelled(handlers.disp_smooth, "smoothness")

    c = probe.CONFIGS[preset]
    cfg = probe.build_cfg(c["depth_enc"], c["pose_enc"], c["shape"])
    torch.manual_seed(42)
    module = MonoDepthModule(copy.deepcopy(cfg))
    module.timer.sync_gpu = False          # as the probe: its timer would call torch.cuda.synchronize()
    module.log_dict = lambda *a, **k: None  # as the probe's manual mode
    module.forward_postprocess = labelled(module.forward_postprocess, "view_synthesis")   # upsampling, depth
    recon = module.losses["img_recon"]
    recon._reduce = labelled(recon._reduce, "min_reprojection")
    mark_module(module.nets["depth"], "depth_net")
    mark_module(module.nets["pose"], "pose_net")
    for head in ("focal", "offset"):
        mark_module(module.nets["pose"].decoders[head], "intrinsics_head")
    module.train()
    batch = probe.make_batch(c["shape"], b=cfg["loader"]["batch_size"])
    opt = module.configure_optimizers()["optimizer"]

    def step():
        return module.training_step(probe.clone_batch(batch), 0)

    return step, opt, {"depth": sum(p.numel() for p in module.nets["depth"].parameters()),
                       "pose": sum(p.numel() for p in module.nets["pose"].parameters())}


def worker(args) -> dict:
    import torch
    from torch.profiler import ProfilerActivity, profile

    from kbr.profiling import step_profile

    torch.set_num_threads(args.threads)
    torch.set_float32_matmul_precision("high")
    gflops_before = matmul_gflops(args.threads)
    if args.side == "ours":
        step, opt, params = ours(args.preset, args.channels_last)
    else:
        step, opt, params = official(args.preset, args.official_root, args.probe)

    def one(times: list | None = None):
        t0 = time.perf_counter()
        loss = step()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        opt.zero_grad(set_to_none=True)
        if times is not None:
            times.append({"forward_with_loss": t1 - t0, "backward": t2 - t1, "optimiser": time.perf_counter() - t2,
                          "step": time.perf_counter() - t0})
        return float(loss.detach())

    losses = [one() for _ in range(args.warmup)]
    times: list[dict] = []
    losses += [one(times) for _ in range(args.steps)]
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        prof_times: list[dict] = []
        for _ in range(args.profile_steps):
            one(prof_times)
    regions = step_profile(prof.events(), args.profile_steps)
    return {"side": args.side, "preset": args.preset, "threads": args.threads, "channels_last": args.channels_last,
            "params": params, "losses": losses, "peak_rss_mib": peak_rss_mib(),
            "split_s_median": {k: statistics.median(t[k] for t in times) for k in times[0]},
            "profiled_split_s": {k: statistics.median(t[k] for t in prof_times) for k in prof_times[0]},
            "regions_ms": regions, "matmul_gflops": {"before": gflops_before, "after": matmul_gflops(args.threads)}}


def print_report(results: list[dict]) -> None:
    for r in results:
        s, g = r["split_s_median"], r["matmul_gflops"]
        print(f"{r['side']:<9} {r['preset']}: step {s['step']:.3f} s = forward+loss {s['forward_with_loss']:.3f} "
              f"+ backward {s['backward']:.3f} + optimiser {s['optimiser']:.3f} (median, unprofiled; "
              f"matmul {g['before']:.0f}/{g['after']:.0f} GFLOP/s before/after, {r['threads']} threads)")
    from kbr.profiling import GROUPS, OTHER

    print(f"\n{'region (ms per step)':<20}" + "".join(f"{r['side'] + ' fwd':>14}{r['side'] + ' bwd':>14}" for r in results))
    for grp in [*GROUPS, OTHER]:
        print(f"{grp:<20}" + "".join(f"{r['regions_ms']['forward'][grp]:14.1f}{r['regions_ms']['backward'][grp]:14.1f}"
                                     for r in results))
    print(f"{'total':<20}" + "".join(f"{sum(r['regions_ms']['forward'].values()):14.1f}"
                                     f"{sum(r['regions_ms']['backward'].values()):14.1f}" for r in results))
    for r in results:
        print(f"\n{r['side']}: the largest backward nodes (ms per step)")
        rows = [(ms, grp, node) for grp, ops in r["regions_ms"]["backward_ops"].items() for node, ms in ops.items()]
        for ms, grp, node in sorted(rows, reverse=True)[:12]:
            print(f"  {ms:9.1f}  {grp:<18} {node}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=("P1", "P2", "T"), default="P1", help="probe configuration (default: P1)")
    p.add_argument("--steps", type=int, default=3, help="unprofiled timed steps (default: 3)")
    p.add_argument("--warmup", type=int, default=2, help="untimed first steps (default: 2)")
    p.add_argument("--profile-steps", type=int, default=2, help="profiled steps (default: 2)")
    p.add_argument("--threads", type=int, default=2, help="torch threads on both sides (default: 2)")
    p.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=True,
                   help="ours: channels_last networks, as conf/model/*.yaml (default: on)")
    p.add_argument("--official-root", default=os.environ.get("KBR_REF"),
                   help="a checkout of the official code (default: $KBR_REF); without it, ours only")
    p.add_argument("--probe", default=str(DEFAULT_PROBE), help="the official speed probe (its batch and config)")
    p.add_argument("--rounds", type=int, default=1, help="alternations of ours and official (default: 1)")
    p.add_argument("--json", action="store_true", help="print the results as JSON after the report")
    p.add_argument("--out", help="also write the JSON results to this file")
    p.add_argument("--side", choices=("ours", "official"), default="ours", help=argparse.SUPPRESS)
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        print_worker_result(worker(args))
        return 0
    if args.official_root and args.preset == "T":
        p.error("--preset T has no official counterpart; use P1 or P2 with --official-root")
    if args.official_root and not (Path(args.official_root) / "src" / "core" / "trainer.py").is_file():
        p.error(f"--official-root '{args.official_root}' is not a checkout of the official code "
                "(no src/core/trainer.py)")
    if args.official_root and not Path(args.probe).is_file():
        p.error(f"--probe '{args.probe}': no such file (the official speed probe gives the official side's batch)")
    sides = ["ours", "official"] if args.official_root else ["ours"]
    results = []
    for _ in range(args.rounds):
        for side in sides:
            cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--side", side, "--preset", args.preset,
                   "--steps", str(args.steps), "--warmup", str(args.warmup), "--profile-steps", str(args.profile_steps),
                   "--threads", str(args.threads), "--probe", args.probe,
                   "--channels-last" if args.channels_last else "--no-channels-last"]
            if args.official_root:
                cmd += ["--official-root", str(Path(args.official_root).resolve())]
            rc, res = run_worker(cmd, cwd=Path(__file__).resolve().parent.parent)
            if res is None:
                print(f"profile_step: the {side} worker failed (exit {rc})", file=sys.stderr)
                return 1
            results.append(res)
    print_report(results)
    emit(results, args.json, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
