"""Does the default run learn? AbsRel (lsqr) on the synthetic test split of three predictors:

1. the same depth network before training (same seed, same initialisation),
2. a ground-plane prior: disparity = max(v - H/2, 1) / H for image row v,
3. the trained network (a finished run folder, or train one now with the default config).

Also reports the learned focal length against the true one (learned K on).

    python benchmarks/learning.py                      # trains with the default config first
    python benchmarks/learning.py --run outputs/runs/<date>/base/042   # evaluate a finished run
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from hydra.utils import instantiate

from kbr.config import compose_config
from kbr.eval.evaluate import evaluate_image, evaluate_network, mean_metrics


def ground_plane_prior(h: int, w: int) -> np.ndarray:
    v = np.arange(h, dtype=np.float64)[:, None].repeat(w, 1)
    return np.maximum(v - h / 2, 1) / h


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, help="finished run folder (has checkpoints/last.ckpt)")
    ap.add_argument("--out", type=Path, default=Path("outputs/benchmarks/learning"))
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
    n_pix, max_d = int(ev["n_pixels"]), float(ev["max_depth"])

    untrained = instantiate(cfg.model, _partial_=True)(ar_aug=None)
    res = {"untrained": evaluate_network(untrained.depth_net, items, n_pix, ("lsqr",), max_depth=max_d)["lsqr"]}
    prior = [evaluate_image(ground_plane_prior(*it["depth"].shape), it["depth"], "lsqr", max_depth=max_d) for it in items]
    res["ground_plane_prior"] = mean_metrics(prior)

    t = time.time()
    if args.run is None:
        from kbr.cli.train import run

        run(cfg)
        res["train_wall_s"] = time.time() - t
    ckpt = torch.load(out_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    trained = instantiate(cfg.model, _partial_=True)(ar_aug=None)
    trained.load_state_dict(ckpt["state_dict"])
    res["trained"] = evaluate_network(trained.depth_net, items, n_pix, ("lsqr",), max_depth=max_d)["lsqr"]
    if trained.learn_K:
        res["learned_K"] = learned_focal(trained, datamodule)

    a = {k: res[k]["AbsRel"] for k in ("untrained", "ground_plane_prior", "trained")}
    res["summary"] = {"AbsRel_untrained": a["untrained"], "AbsRel_ground_plane_prior": a["ground_plane_prior"],
                      "AbsRel_trained": a["trained"], "ratio_vs_untrained": a["trained"] / a["untrained"],
                      "ratio_vs_prior": a["trained"] / a["ground_plane_prior"],
                      "pass_untrained(<=0.6)": a["trained"] <= 0.6 * a["untrained"],
                      "pass_prior(<=0.75)": a["trained"] <= 0.75 * a["ground_plane_prior"]}
    print(json.dumps({k: res[k] for k in ("summary",) + (("learned_K",) if "learned_K" in res else ())}, indent=2))
    (out_dir / "learning_benchmark.json").write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
