"""How well does training on one video find its camera? The learned K against the true one.

A hand-held walk through the procedural scenes is rendered with a known camera (fx = fy = --focal x
W, the principal point at the centre) and written as an mp4, built with ``kbr-slowtv build
--intrinsics learned`` (no COLMAP: the dataset's K is unknown), and trained on alone with
``data=videos`` (the CPU demo's networks, learned K). Reported: the pose network's normalised K
(fx/W, fy/H, cx/W, cy/H) on the video's validation pairs before training (the same seed and
initialisation as the run), at every checkpoint (``K_learned/*`` of the run's log) and after training
(``intrinsics_learned.txt``), each with its error against the truth.

Why the K goes where it goes, before and after training (``probe``): the training's photometric term
against fx/W on frames of the clip rendered at the training size, once with their true depth and
pose (lowest at the true focal: the data pins it) and once with the networks' own depth and pose (the
curve the focal head descends: its minimum is where the K is driven), and the pose network against
the clip's true motion (``benchmarks/learning.py``'s pose keys). A pose network that has not learned
the motion drives the focal wherever its own wrong flow fits best, not to the truth.

    python benchmarks/own_video_K.py                     # 300 frames, 8 epochs (~300 steps): ~10 min on 2 cores
    python benchmarks/own_video_K.py --frames 600 --epochs 12 --out k.json
    python benchmarks/own_video_K.py --quick             # seconds: the plumbing only, numbers meaningless

Overrides after the options compose the training config as for train.py (``model.lr=1e-3``).
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

KEYS = ("fx/W", "fy/H", "cx/W", "cy/H")


def true_normalised(K: np.ndarray, h: int, w: int) -> dict[str, float]:
    """The renderer's K (pixel centres at integers, i.e. the corrected convention) normalised."""
    return {"fx/W": K[0, 0] / w, "fy/H": K[1, 1] / h, "cx/W": (K[0, 2] + 0.5) / w, "cy/H": (K[1, 2] + 0.5) / h}


def errors(est: dict[str, float], true: dict[str, float]) -> dict[str, float]:
    """Absolute error of each normalised value, and the relative error of the focal lengths."""
    out = {f"{k}_abs_err": abs(est[k] - true[k]) for k in KEYS}
    out |= {f"{k}_rel_err": abs(est[k] / true[k] - 1) for k in ("fx/W", "fy/H")}
    return out


def initial_K(cfg) -> tuple[dict[str, float], object]:
    """The learned K of the run's own initial networks (kbr.train.run's seeding and build order),
    and those networks (a KBRModule)."""
    import lightning as L
    import torch
    from hydra.utils import instantiate

    from kbr.learned_intrinsics import LearnedIntrinsics

    L.seed_everything(cfg.seed, workers=True)
    dm = instantiate(cfg.data, _partial_=True)(ar_aug=instantiate(cfg.aug.aspect_ratio))
    model = instantiate(cfg.model, viz_dir=None, **cfg.loss)
    rows = LearnedIntrinsics(Path(cfg.paths.output_dir)).predict(dm, model.pose_net, torch.device("cpu"))
    return {k: float(np.median([r[k] for r in rows])) for k in KEYS}, model


# The focal lengths (times the true fx/W) at which the probe evaluates the loss.
FOCAL_GRID = (0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.25, 1.5)


def clip_pairs(n_frames: int, seed: int, focal: float, shape: tuple[int, int], n_targets: int,
               max_depth: float = 100.0) -> dict:
    """``n_targets`` triplets spread over the clip, rendered at the training ``shape`` with their
    ground truth (``kbr.data.synthetic.video.clip_triplets``)."""
    from kbr.data.synthetic.video import clip_triplets

    ts = np.linspace(1, n_frames - 2, n_targets).round().astype(int)
    return clip_triplets(n_frames, seed, shape, focal, ts, max_depth)


def training_loss(pairs: dict, depth, K, T, convention: str, loss_cfg) -> float:
    """The training's photometric term (per-pixel minimum over both supports, automasking) for one
    depth, K and pose: what the focal head's gradient descends."""
    import torch

    from kbr.geometry import warp_supports
    from kbr.losses import reconstruction_loss

    torch.manual_seed(0)   # automasking's tie-breaking noise
    warped = warp_supports(pairs["supports"], depth[None], K, T, convention)
    loss, _ = reconstruction_loss(pairs["target"], warped, pairs["supports"], loss_cfg.ssim_weight,
                                  loss_cfg.use_min, loss_cfg.automask)
    return float(loss)


def focal_sweep(pairs: dict, depth, K, T, convention: str, loss_cfg, true_fx: float) -> dict:
    """The loss with K's focal lengths scaled so that fx/W = g x ``true_fx`` for g in FOCAL_GRID
    (fy in proportion, the principal point kept), and the fx/W where it is lowest."""
    out = []
    for g in FOCAL_GRID:
        Kg = K.clone()
        scale = g * true_fx * pairs["target"].shape[-1] / K[:, 0, 0]
        Kg[:, 0, 0], Kg[:, 1, 1] = K[:, 0, 0] * scale, K[:, 1, 1] * scale
        out.append({"fx/W": g * true_fx, "loss": training_loss(pairs, depth, Kg, T, convention, loss_cfg)})
    return {"loss_vs_focal": out, "pull_fx/W": min(out, key=lambda r: r["loss"])["fx/W"]}


def probe(depth_net, pose_net, pairs: dict, min_depth: float, max_depth: float, loss_cfg, true_fx: float) -> dict:
    """What a learned K can be at this state of the networks: the pose network against the true
    motion (``benchmarks/learning.py``'s ``pose_errors``) and the training loss against the focal
    length with the networks' own depth and pose. The K head descends that curve: its minimum,
    ``pull_fx/W``, is where the focal is driven."""
    import torch

    from kbr.geometry import sigmoid_to_depth
    from learning import pose_errors

    depth_net.eval(), pose_net.eval()
    with torch.no_grad():
        depth = sigmoid_to_depth(depth_net(pairs["target"])[0], min_depth, max_depth)
        n, b = pairs["supports"].shape[:2]
        T, K = pose_net(pairs["target"].repeat(n, 1, 1, 1), pairs["supports"].flatten(0, 1))
        T, K = T.unflatten(0, (n, b)), K[:b]    # the first pair's K for all, as in training
        sweep = focal_sweep(pairs, depth, K, T, pose_net.convention, loss_cfg, true_fx)
    pose = pose_errors(T.flatten(0, 1).double().numpy(), pairs["T"].flatten(0, 1).double().numpy())
    return {"pose": pose} | sweep


def true_sweep(pairs: dict, loss_cfg, true_fx: float) -> dict:
    """The same curve with the true depth and pose (exact warp): its minimum is the true focal."""
    return focal_sweep(pairs, pairs["depth"], pairs["K"], pairs["T"], "corrected", loss_cfg, true_fx)


def curve(metrics_csv: Path) -> list[dict]:
    """(step, K_learned/*) at every checkpoint of the run."""
    out = []
    with metrics_csv.open() as f:
        for r in csv.DictReader(f):
            if r.get("K_learned/fx"):
                out.append({"step": int(r["step"]), **{k: float(r[f"K_learned/{k[:2]}"]) for k in KEYS}})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300, help="frames of the rendered video at 10 fps (default: 300)")
    ap.add_argument("--shape", type=int, nargs=2, default=(120, 200), metavar=("H", "W"),
                    help="rendered frame size (default: 120 200; trained at the demo's 96x160)")
    ap.add_argument("--focal", type=float, default=1.0, help="true fx/W of the rendered camera (default: 1.0)")
    ap.add_argument("--epochs", type=int, default=8, help="training epochs (default: 8)")
    ap.add_argument("--seed", type=int, default=0, help="scene and path of the video (default: 0)")
    ap.add_argument("--work", type=Path, default=Path("outputs/benchmarks/own_video_K"),
                    help="folder for the video, the dataset and the run (default: outputs/benchmarks/own_video_K)")
    ap.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")
    ap.add_argument("--quick", action="store_true", help="a few frames and steps: checks the script, not the method")
    ap.add_argument("overrides", nargs="*", default=[])
    args = ap.parse_args(argv)
    from kbr.config import compose_config
    from kbr.data.synthetic.video import render_video
    from kbr.learned_intrinsics import FILENAME, read_table
    from kbr.slowtv.builder import BuildConfig, build
    from kbr.train import run

    frames, epochs = (30, 1) if args.quick else (args.frames, args.epochs)
    work = args.work.resolve()
    video, root, run_dir = work / "video" / "walk.mp4", work / "dataset", work / "run"
    for p in (root, run_dir):
        if p.exists():
            raise SystemExit(f"own_video_K: '{p}' exists from an earlier run: remove {work} or pass another --work")
    t0 = time.perf_counter()
    K = render_video(video, frames, tuple(args.shape), focal=args.focal, seed=args.seed)
    t_render = time.perf_counter() - t0
    # Every frame kept (10 fps, no trimming); validation: the last 10 %, 2 frames after the training ones.
    cfg_build = BuildConfig(fps=10, trim_s=0, keep=frames, every=frames, val_gap=2, split_rule="tail")
    status = build(video.parent, root, cfg_build, category="Natural", progress=False, intrinsics="learned")
    assert status == {"00000": "ok"}, status
    t_build = time.perf_counter() - t0 - t_render
    overrides = ["data=videos", f"data.root={root}", "logger=csv", "callbacks.progress=null", "evaluate=false",
                 f"trainer.max_epochs={epochs}", f"hydra.run.dir={run_dir}"]
    if args.quick:
        overrides += ["+trainer.limit_train_batches=2", "trainer.limit_val_batches=1", "data.batch_size=2",
                      "data.num_workers=0", "model.depth_net.encoder=test_resnet", "model.pose_net.encoder=test_resnet",
                      "model.pose_net.hidden=16"]
    cfg = compose_config([*overrides, *args.overrides], run_dir)
    true = true_normalised(K, *args.shape)
    pairs = clip_pairs(frames, args.seed, args.focal, tuple(cfg.data.dataset.shape), 4 if args.quick else 16,
                       cfg.model.max_depth)
    truth = true_sweep(pairs, cfg.loss, true["fx/W"])
    before, model = initial_K(cfg)
    probe_before = probe(model.depth_net, model.pose_net, pairs, cfg.model.min_depth, cfg.model.max_depth,
                         cfg.loss, true["fx/W"])
    t1 = time.perf_counter()
    run(cfg)
    t_train = time.perf_counter() - t1
    rows = read_table(run_dir / "checkpoints" / FILENAME)
    after = {k: float(np.median([r[k] for r in rows])) for k in KEYS}
    import torch

    from kbr.predict.model import load_model

    steps = int(torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["global_step"])
    trained = load_model(run_dir / "checkpoints" / "last.ckpt")
    probe_after = probe(trained.depth, trained.pose, pairs, trained.min_depth, trained.max_depth, cfg.loss, true["fx/W"])
    result = {
        "config": {"frames": frames, "shape": list(args.shape), "focal": args.focal, "epochs": epochs, "seed": args.seed,
                   "train_shape": list(cfg.data.dataset.shape), "overrides": args.overrides, "quick": args.quick},
        "steps": steps, "true": true, "before": before | errors(before, true), "after": after | errors(after, true),
        "curve": [c | errors(c, true) for c in curve(run_dir / "csv" / "version_0" / "metrics.csv")],
        "probe": {"true_depth_and_pose": truth, "before": probe_before, "after": probe_after},
        "wall_s": {"render": t_render, "build": t_build, "train": t_train, "total": time.perf_counter() - t0},
    }
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"true      fx/W {true['fx/W']:.4f}  fy/H {true['fy/H']:.4f}  cx/W {true['cx/W']:.4f}  cy/H {true['cy/H']:.4f}")
    for name in ("before", "after"):
        r = result[name]
        print(f"{name:<9} fx/W {r['fx/W']:.4f} ({100 * r['fx/W_rel_err']:.1f}% off)  fy/H {r['fy/H']:.4f} "
              f"({100 * r['fy/H_rel_err']:.1f}% off)  cx/W {r['cx/W']:.4f}  cy/H {r['cy/H']:.4f}")
    for c in result["curve"]:
        print(f"  step {c['step']:>5}: fx/W {c['fx/W']:.4f} ({100 * c['fx/W_rel_err']:.1f}% off)  fy/H {c['fy/H']:.4f}")
    print(f"loss against fx/W, lowest at: true depth and pose {truth['pull_fx/W']:.3f}; the networks' own depth "
          f"and pose {probe_before['pull_fx/W']:.3f} before, {probe_after['pull_fx/W']:.3f} after training")
    for name, pr in (("before", probe_before), ("after", probe_after)):
        q = pr["pose"]
        print(f"pose net {name:<6}: translation direction cosine {q['t_dir_cos']:+.3f}, yaw correlation "
              f"{q['yaw_corr']:+.3f}, rotation {q['rot_pred_deg']:.2f} deg predicted, {q['rot_true_deg']:.2f} true "
              f"(error {q['rot_err_deg']:.2f})")
    w = result["wall_s"]
    print(f"{steps} steps; wall {w['total']:.0f} s (render {w['render']:.0f}, build {w['build']:.0f}, train {w['train']:.0f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
