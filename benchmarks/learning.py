"""Does the default run learn? AbsRel (lsqr and median) on the synthetic test split of three predictors:

1. the same depth network before training (same seed, same initialisation),
2. a ground-plane prior: disparity = max(v - H/2, 1) / H for image row v,
3. the trained network (a finished run folder, or train one now with the default config).

Does its depth look like depth? AbsRel ignores the sky (ground truth 0), so a net that puts the sky
nearest scores well. ``sky_farther`` is the fraction of all sky pixels of the split (GT depth 0)
whose predicted depth is farther than the median predicted depth of the same image's ground pixels
(pooled over the split; ``sky_farther_image_mean`` averages per image). "Ground" is exact, from the
ground truth: GT-valid pixels (min < depth < max) whose 3-D point, back-projected with the true K
and camera-to-world pose (poses.txt), lies on the world's ground plane y = 0 (not rocks, walls,
hills). ``sky_farther_p90`` is the stricter variant against the 90th percentile (the far ground
near the horizon). The symptom a person sees first is checked too: ``sky_nearer_near_ground`` is the
fraction of sky pixels predicted nearer than the near ground (above the 90th percentile of the
image's ground disparity: the sky shown as the nearest surface), ``ground_ordered_images`` the
fraction of images whose nearest tenth of the ground (by true depth) comes out nearer on average
than its farthest tenth. Depth order needs no alignment: the scaleless disparity is compared directly.

Is it depth at all? lsqr alignment fits a scale of either sign and a shift, so an inverted map
(near objects far) still scores a fair lsqr AbsRel, and a disparity with a large offset a poor
median AbsRel: ``disp_corr`` is the mean Pearson correlation of predicted and true disparity on
GT-valid pixels (negative when inverted; the panels, normalised to their 95th percentile, can look
inverted when the sky takes the top of the range).

Does the pose network see the motion? ``pose`` compares its target->support transforms on the test
split's consecutive triplets with the true ones (translation direction cosine, rotation error and
the yaw/pitch correlation across pairs; a run trained with ``method.fwd_pose=true`` needs that
override here too): depth can be learned from a constant pose (the minimum
reprojection keeps whichever support that pose explains), the sky cannot (only rotation moves it).

Also reports the learned focal length against the true one (learned K on).

    python benchmarks/learning.py                      # trains with the default config first
    python benchmarks/learning.py --run outputs/runs/<date>/base/042   # evaluate a finished run
    python benchmarks/learning.py --run <run> --json   # the whole result as JSON on stdout
    python benchmarks/learning.py --run <run> --panel docs/demo_panel.png   # and the panel of the README and docs/demo.md

Overrides after the options (default ``logger=csv``) compose the config as for train.py, e.g.
``data.root=data/synthetic_v4 data.prepare.version=4`` for a run trained on an older render.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from hydra.utils import instantiate

from bench_io import matmul_gflops
from kbr.config import compose_config
from kbr.eval.evaluate import evaluate_image, mean_metrics, predict_disparity, upsample_disparity
from kbr.learned_intrinsics import normalised_K

ALIGNS = ("lsqr", "median")


def ground_plane_prior(h: int, w: int) -> np.ndarray:
    v = np.arange(h, dtype=np.float64)[:, None].repeat(w, 1)
    return np.maximum(v - h / 2, 1) / h


def read_poses(root: Path, seq: str) -> dict[str, np.ndarray]:
    """Camera-to-world 4x4 per frame stem from <root>/<seq>/poses.txt."""
    poses = {}
    for line in (Path(root) / seq / "poses.txt").read_text().splitlines():
        parts = line.split()
        if len(parts) == 17:
            poses[parts[0]] = np.array(parts[1:], float).reshape(4, 4)
    return poses


def ground_mask(depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray, min_depth: float,
                max_depth: float) -> np.ndarray:
    """GT-valid pixels whose back-projected point lies on the ground plane y = 0 (renderer pixel
    convention: pixel centres at integer coordinates)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.linalg.inv(K[:3, :3].astype(np.float64)) @ np.stack([u.ravel(), v.ravel(), np.ones(h * w)])
    pts = cam_to_world[:3, :3] @ (rays * depth.ravel().astype(np.float64)) + cam_to_world[:3, 3:4]
    y = pts[1].reshape(h, w)
    valid = (depth > min_depth) & (depth < max_depth)
    return valid & (np.abs(y) < 1e-3 + 1e-5 * depth)


def sky_counts(disp: np.ndarray, depth: np.ndarray, ground: np.ndarray) -> dict | None:
    """Sky pixels (GT 0) predicted farther (lower disparity) than the median / 90th-percentile-far
    ground pixel of this image, and nearer than its near ground (above the ground's 90th-percentile
    disparity: the sky shown as the nearest surface); ``ground_ordered``: the nearest tenth of the
    ground (by true depth) has a higher mean predicted disparity than the farthest tenth. None when
    the image has no sky or no ground."""
    disp = upsample_disparity(disp, depth.shape)
    sky = depth == 0
    if not sky.any() or not ground.any():
        return None
    g, z = disp[ground], depth[ground]
    near, far = z <= np.percentile(z, 10), z >= np.percentile(z, 90)
    return {"sky": int(sky.sum()), "farther": int((disp[sky] < np.median(g)).sum()),
            "farther_p90": int((disp[sky] < np.percentile(g, 10)).sum()),
            "nearer_near_ground": int((disp[sky] > np.percentile(g, 90)).sum()),
            "ground_ordered": bool(g[near].mean() > g[far].mean())}


def sky_summary(counts: list[dict | None]) -> dict:
    c = [x for x in counts if x is not None]
    if not c:
        return {"sky_farther": float("nan"), "sky_farther_p90": float("nan"), "sky_farther_image_mean": float("nan"),
                "sky_nearer_near_ground": float("nan"), "ground_ordered_images": float("nan"),
                "sky_pixels": 0, "sky_images": 0}
    n = sum(x["sky"] for x in c)
    return {"sky_farther": sum(x["farther"] for x in c) / n, "sky_farther_p90": sum(x["farther_p90"] for x in c) / n,
            "sky_farther_image_mean": float(np.mean([x["farther"] / x["sky"] for x in c])),
            "sky_nearer_near_ground": sum(x["nearer_near_ground"] for x in c) / n,
            "ground_ordered_images": float(np.mean([x["ground_ordered"] for x in c])),
            "sky_pixels": n, "sky_images": len(c)}


def disparity_correlation(disp: np.ndarray, depth: np.ndarray, min_depth: float, max_depth: float) -> float:
    """Pearson correlation of predicted and true disparity on GT-valid pixels. lsqr alignment fits
    the scale's sign too, so an inverted map (near shown far) can still score a fair AbsRel; this
    number is negative or small for one."""
    disp = upsample_disparity(disp, depth.shape)
    valid = (depth > min_depth) & (depth < max_depth)
    if valid.sum() < 2 or np.std(disp[valid]) == 0:
        return 0.0
    return float(np.corrcoef(disp[valid], 1.0 / depth[valid])[0, 1])


def evaluate_predictor(predict, items, grounds, min_depth: float, max_depth: float) -> dict:
    """{align: mean metrics} for AbsRel & co., the sky-order numbers under "sky" and the mean
    disparity correlation under "disp_corr"."""
    per = {a: [] for a in ALIGNS}
    counts, corrs = [], []
    for it, ground in zip(items, grounds):
        disp = upsample_disparity(predict(it), it["depth"].shape)   # once; the helpers then skip it
        for a in ALIGNS:
            per[a].append(evaluate_image(disp, it["depth"], a, min_depth, max_depth))
        counts.append(sky_counts(disp, it["depth"], ground))
        corrs.append(disparity_correlation(disp, it["depth"], min_depth, max_depth))
    out = {a: mean_metrics(v) for a, v in per.items()}
    out["sky"] = sky_summary(counts)
    out["disp_corr"] = float(np.mean(corrs))
    return out


def network_predictor(depth_net, n_pixels: int):
    depth_net.eval()
    return lambda it: predict_disparity(depth_net, it["image"], n_pixels)


def write_panel(path: Path, predict, items, n: int) -> None:
    """Rows of image | predicted disparity | true disparity (sky black) for n test frames of the
    split's most common frame shape, one per sequence first, each disparity normalised to its 95th
    percentile (as the training panels), shown at twice the size."""
    from collections import Counter
    from itertools import chain, zip_longest

    import cv2

    from kbr.viz import colourise_disparity, save_png

    shape = Counter(it["image"].shape[:2] for it in items).most_common(1)[0][0]
    by_seq: dict[str, list] = {}
    for it in items:
        if it["image"].shape[:2] == shape:
            by_seq.setdefault(it["seq"], []).append(it)
    # Round robin over the sequences: the first frame of each, then the second of each, ...
    chosen = [it for it in chain.from_iterable(zip_longest(*by_seq.values())) if it is not None][:n]
    rows = []
    for it in chosen:
        disp = upsample_disparity(predict(it), it["depth"].shape)
        gt = np.where(it["depth"] > 0, 1.0 / np.maximum(it["depth"], 1e-6), 0.0)
        rows.append(np.concatenate([it["image"], colourise_disparity(disp), colourise_disparity(gt)], 1))
    panel = np.concatenate(rows, 0)
    save_png(cv2.resize(panel, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST), path)
    print(f"panel: {path}", file=sys.stderr)


@torch.no_grad()
def learned_focal(model, datamodule) -> dict:
    """Mean learned fx/W against the true fx/W on training pairs (no augmentation)."""
    ds = datamodule.dataset_fn(mode="val", randomize_supports=False, augment=None)
    est, true = [], []
    model.eval()
    for i in range(0, len(ds), max(1, len(ds) // 32)):
        s = ds[i]
        imgs = s["imgs"][None]
        _, K = model.pose_net(imgs[:, 0], imgs[:, 2])
        w = imgs.shape[-1]
        est.append(float(K[0, 0, 0]) / w)
        true.append(float(s["K"][0, 0]) / w)
    est, true = np.array(est), np.array(true)
    return {"fx_over_W_learned_mean": float(est.mean()), "fx_over_W_true_mean": float(true.mean()),
            "fx_rel_err_mean": float(np.mean(np.abs(est / true - 1)))}


def _small_angles(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) sin(angle) * axis in degrees: pitch (x), yaw (y), roll (z)."""
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return np.degrees(v / 2)


def pose_errors(T_pred: np.ndarray, T_true: np.ndarray, groups: np.ndarray | None = None) -> dict:
    """Predicted against true target->support transforms (P, 4, 4), scale-free: translation
    direction (mean cosine, and the share of pairs whose direction is right within 90 degrees),
    rotation (mean geodesic error, true and predicted magnitudes, in degrees) and the Pearson
    correlation of the yaw and pitch components across pairs, within ``groups`` (e.g. the
    sequence of each pair: each group's mean removed first, so that a constant per-sequence bias
    does not count). A network that ignores the direction of motion scores about 0 on the cosine
    and the correlations."""
    tp, tt = T_pred[:, :3, 3], T_true[:, :3, 3]
    keep = np.linalg.norm(tt, axis=1) > 1e-9
    cos = (tp * tt).sum(1)[keep] / np.maximum(np.linalg.norm(tp, axis=1)[keep] * np.linalg.norm(tt, axis=1)[keep], 1e-12)
    Rp, Rt = T_pred[:, :3, :3], T_true[:, :3, :3]

    def angle(R):
        return np.degrees(np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)))

    ap, at = _small_angles(Rp), _small_angles(Rt)
    if groups is not None:
        for g in np.unique(groups):
            sel = groups == g
            ap[sel] -= ap[sel].mean(0)
            at[sel] -= at[sel].mean(0)

    def corr(a, b):
        return float(np.corrcoef(a, b)[0, 1]) if np.std(a) > 1e-9 and np.std(b) > 1e-9 else 0.0

    return {"pairs": int(len(T_pred)), "t_dir_cos": float(cos.mean()) if cos.size else float("nan"),
            "t_dir_right": float((cos > 0).mean()) if cos.size else float("nan"),
            "rot_err_deg": float(angle(np.swapaxes(Rp, -1, -2) @ Rt).mean()),
            "rot_true_deg": float(angle(Rt).mean()), "rot_pred_deg": float(angle(Rp).mean()),
            "yaw_corr": corr(ap[:, 1], at[:, 1]), "pitch_corr": corr(ap[:, 0], at[:, 0])}


@torch.no_grad()
def pose_accuracy(model, items, data_root: Path, n_pixels: int) -> dict:
    """The pose network on the test split's consecutive triplets (t-1, t, t+1), both supports, at
    the evaluation input size, against the true relative poses from poses.txt (``pose_errors``)."""
    from kbr.eval.evaluate import network_input

    by_seq: dict[str, dict[str, dict]] = {}
    for it in items:
        by_seq.setdefault(it["seq"], {})[it["stem"]] = it
    model.eval()
    pred, true, groups, K_seqs = [], [], [], []
    for seq, frames in sorted(by_seq.items()):
        poses = read_poses(data_root, seq)
        width = len(next(iter(frames)))
        x = {stem: network_input(it["image"], n_pixels) for stem, it in frames.items()}
        trios = [(f"{int(s) - 1:0{width}d}", s, f"{int(s) + 1:0{width}d}") for s in sorted(frames)]
        trios = [t for t in trios if t[0] in frames and t[2] in frames]
        if not trios:
            continue
        target = torch.stack([x[s] for _, s, _ in trios])
        supports = torch.stack([torch.stack([x[p], x[n]]) for p, _, n in trios])
        T, _ = model.predict_poses(target, supports, torch.tensor([[-1, 1]] * len(trios)))   # (2, B, 4, 4)
        pred.extend(T.transpose(0, 1).reshape(-1, 4, 4).double().numpy())
        true.extend(np.linalg.inv(poses[sup]) @ poses[s] for p, s, n in trios for sup in (p, n))
        groups += [seq] * (2 * len(trios))
        if getattr(model.pose_net, "learn_K", False):
            convention = getattr(model.pose_net, "convention", "official")
            h, w = target.shape[-2:]
            Ks = [model.pose_net(target, supports[:, j])[1].double().numpy() for j in range(2)]
            est = np.median([normalised_K(k, h, w, convention) for K in Ks for k in K], axis=0)
            it = next(iter(frames.values()))
            K_seqs.append({"seq": seq, "learned": est.tolist(),
                           "true": normalised_K(it["K"], *it["image"].shape[:2], convention).tolist()})
    if not pred:
        return {"pairs": 0}
    out = pose_errors(np.stack(pred), np.stack(true), np.array(groups))
    if K_seqs:
        out["K_test"] = test_K_summary(K_seqs)
    return out


def test_K_summary(K_seqs: list[dict]) -> dict:
    """The learned K of each test sequence (median over its triplets' pairs, both supports) against
    its true K, normalised (fx/W, fy/H, cx/W, cy/H): the focal's mean relative error over the
    sequences and the principal point's mean error as a fraction of the image size."""
    est, true = np.array([k["learned"] for k in K_seqs]), np.array([k["true"] for k in K_seqs])
    rel = np.abs(est[:, :2] / true[:, :2] - 1)
    return {"sequences": K_seqs, "fx_rel_err_mean": float(rel[:, 0].mean()), "fy_rel_err_mean": float(rel[:, 1].mean()),
            "fx_rel_err_max": float(rel[:, 0].max()), "fx_over_W_learned_mean": float(est[:, 0].mean()),
            "fx_over_W_true_mean": float(true[:, 0].mean()),
            "c_err_mean": float(np.abs(est[:, 2:] - true[:, 2:]).mean()),
            "c_err_max": float(np.abs(est[:, 2:] - true[:, 2:]).max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, help="finished run folder (has checkpoints/last.ckpt)")
    ap.add_argument("--out", type=Path, default=Path("outputs/benchmarks/learning"))
    ap.add_argument("--json", action="store_true", help="print the whole result as JSON (stdout) instead of the summary")
    ap.add_argument("--panel", type=Path, help="also write a PNG of test frames: image | predicted | true disparity")
    ap.add_argument("--panel-frames", type=int, default=4, help="test frames in the panel (default 4)")
    ap.add_argument("overrides", nargs="*", default=["logger=csv"])
    args = ap.parse_args()
    out_dir = (args.run or args.out).resolve()
    cfg = compose_config(args.overrides + [f"hydra.run.dir={out_dir}"], out_dir)

    import lightning as L

    L.seed_everything(cfg.seed, workers=True)
    datamodule = instantiate(cfg.data)
    datamodule.prepare_data()
    items = list(datamodule.test_items())
    ev = datamodule.eval_cfg
    n_pix, max_d, min_d = int(ev["n_pixels"]), float(ev["max_depth"]), float(ev.get("min_depth", 1e-3))
    data_root = Path(str(cfg.data.root))
    poses = {seq: read_poses(data_root, seq) for seq in {it["seq"] for it in items}}
    grounds = [ground_mask(it["depth"], it["K"], poses[it["seq"]][it["stem"]], min_d, max_d) for it in items]

    res = {}

    def record(name: str, metrics: dict) -> None:
        res[name] = metrics["lsqr"]             # the lsqr metrics where earlier versions kept them
        res[f"{name}_median"] = metrics["median"]
        res[f"{name}_sky"] = metrics["sky"]
        res[f"{name}_disp_corr"] = metrics["disp_corr"]

    untrained = instantiate(cfg.model)
    record("untrained", evaluate_predictor(network_predictor(untrained.depth_net, n_pix), items, grounds, min_d, max_d))
    record("ground_plane_prior", evaluate_predictor(lambda it: ground_plane_prior(*it["depth"].shape), items,
                                                    grounds, min_d, max_d))

    t = time.time()
    if args.run is None:
        from kbr.train import run

        threads = torch.get_num_threads()
        before = matmul_gflops(threads)
        run(cfg)
        res["train_wall_s"] = time.time() - t
        # The time means something only beside the machine's rate (machines differ up to 4x).
        res["matmul_gflops"] = {"before": before, "after": matmul_gflops(threads), "threads": threads}
        print(f"training took {res['train_wall_s']:.0f} s; 2048^2 fp32 matmul {before:.0f} / "
              f"{res['matmul_gflops']['after']:.0f} GFLOP/s before / after on {threads} threads", file=sys.stderr)
    ckpt = torch.load(out_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    trained_root = ((ckpt.get("kbr_config") or {}).get("data") or {}).get("root")
    if trained_root and Path(trained_root).resolve() != data_root.resolve():
        print(f"warning: the run was trained on '{trained_root}', evaluated here on '{data_root}' "
              "(pass data.root=... data.prepare.version=... to match)", file=sys.stderr)
    trained = instantiate(cfg.model)
    trained.load_state_dict(ckpt["state_dict"])
    record("trained", evaluate_predictor(network_predictor(trained.depth_net, n_pix), items, grounds, min_d, max_d))
    if args.panel:
        write_panel(args.panel, network_predictor(trained.depth_net, n_pix), items, args.panel_frames)
    if trained.learn_K:
        res["learned_K"] = learned_focal(trained, datamodule)
    res["pose"] = pose_accuracy(trained, items, data_root, n_pix)
    res["data_root"] = str(data_root)

    names = ("untrained", "ground_plane_prior", "trained")
    a = {k: res[k]["AbsRel"] for k in names}
    res["summary"] = {"AbsRel_untrained": a["untrained"], "AbsRel_ground_plane_prior": a["ground_plane_prior"],
                      "AbsRel_trained": a["trained"], "ratio_vs_untrained": a["trained"] / a["untrained"],
                      "ratio_vs_prior": a["trained"] / a["ground_plane_prior"],
                      "pass_untrained(<=0.6)": a["trained"] <= 0.6 * a["untrained"],
                      "pass_prior(<=0.75)": a["trained"] <= 0.75 * a["ground_plane_prior"],
                      **{f"AbsRel_median_{k}": res[f"{k}_median"]["AbsRel"] for k in names},
                      **{f"sky_farther_{k}": res[f"{k}_sky"]["sky_farther"] for k in names},
                      "sky_farther_p90_trained": res["trained_sky"]["sky_farther_p90"],
                      "sky_nearer_near_ground_trained": res["trained_sky"]["sky_nearer_near_ground"],
                      "ground_ordered_images_trained": res["trained_sky"]["ground_ordered_images"],
                      **{f"disp_corr_{k}": res[f"{k}_disp_corr"] for k in names},
                      "pass_sky(>0.95)": res["trained_sky"]["sky_farther"] > 0.95,
                      **{f"pose_{k}": res["pose"].get(k) for k in ("t_dir_cos", "rot_err_deg", "rot_true_deg", "yaw_corr")},
                      **{f"K_test_{k}": res["pose"].get("K_test", {}).get(k)
                         for k in ("fx_rel_err_mean", "fx_rel_err_max", "c_err_mean", "c_err_max")}}
    (out_dir / "learning_benchmark.json").write_text(json.dumps(res, indent=2))
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(json.dumps({k: res[k] for k in ("summary",) + (("learned_K",) if "learned_K" in res else ())}, indent=2))


if __name__ == "__main__":
    main()
