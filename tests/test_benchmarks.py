"""The benchmark scripts at their tiniest settings: they run, and their JSON has the promised keys.

Each script's ``main`` runs in this process with ``--quick`` (the inference script still starts its
per-model subprocess). The epoch-overhead script's training run takes too long for the suite: its timing
callback is checked on a tiny Lightning model here, and its train.py overrides are composed (not run).
``KBR_BENCH_E2E=1`` also runs ``python benchmarks/epoch_overhead.py --quick`` end to end.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "benchmarks"
sys.path.insert(0, str(BENCH))

import data_loading  # noqa: E402
import epoch_overhead  # noqa: E402
import eval_speed  # noqa: E402
import gpu_check  # noqa: E402
import inference  # noqa: E402
import jitter_order  # noqa: E402
import train_step  # noqa: E402
from epoch_timing import EpochTiming  # noqa: E402


def positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def run_main(mod, argv: list[str], tmp_path: Path) -> dict:
    out = tmp_path / f"{mod.__name__}.json"
    assert mod.main([*argv, "--out", str(out)]) == 0
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def fixture_cache(tmp_path_factory) -> Path:
    """One fixture cache for the data-loading tests (frames are made once per cache)."""
    return tmp_path_factory.mktemp("bench_cache")


def test_data_loading_quick(tmp_path, fixture_cache, capsys):
    res = run_main(data_loading, ["--quick", "--cache-dir", str(fixture_cache)], tmp_path)
    assert {"config", "cases", "gpu"} <= set(res)
    (case,) = res["cases"]
    assert case["case"] == "slowtv_jpg" and case["dataset"] == "SlowTVDataset" and case["load_shape"] == [720, 1280]
    assert 50 < case["frame_kb"] < 2000 and case["redraws"] == 0
    assert set(case["split_ms"]) == set(data_loading.SPLIT_KEYS)
    assert positive(case["sample_ms"]) and positive(case["split_ms"]["decode"])
    (run,) = case["loader"]
    assert run["workers"] == 1 and positive(run["samples_per_s"]) and positive(run["first_batch_s"])
    gpu = res["gpu"]
    assert gpu["gpu_step_s"] == 0.25 and not gpu["gpu_step_s_measured"] and gpu["needed_samples_per_s"] == 16
    assert positive(gpu["cases"][0]["paper_workers_samples_per_s"]) and positive(gpu["cases"][0]["headroom"])
    assert "samples/s" in capsys.readouterr().out


def test_jitter_order_quick(tmp_path, fixture_cache):
    """Both jitter orders on the same draws: same clean frames (the script raises otherwise), inputs
    close, every statistic and its noise reference reported."""
    res = run_main(jitter_order, ["--quick", "--cache-dir", str(fixture_cache)], tmp_path)
    px, dist, loss = res["pixels"], res["distribution"], res["loss"]
    assert 0 < px["mean"] < 1 and px["p99"] <= px["max"] and positive(px["interpolation_ref"])
    assert 0 <= dist["w1_orders"] < dist["sampling_ref"]
    assert loss["batches"] == 1 and loss["rel_diff_orders"] >= 0 and positive(loss["jitter_draw_ref"])
    assert isinstance(res["within_noise"], bool)


def test_gpu_check_tiny(tmp_path, fixture_cache):
    """The first-GPU script at smoke sizes on the CPU: every part runs and reports its numbers."""
    res = run_main(gpu_check, ["--tiny", "--cache-dir", str(fixture_cache)], tmp_path)
    assert res["tiny"] and res["device"] == "cpu"
    step = res["step"]
    for name in ("fp32_tf32", "bf16_mixed", "cudnn_benchmark_off", "channels_last_off"):
        assert positive(step[name]["step_s_median"]) and positive(step[name]["vs_fp32_tf32"]), (name, step[name])
    assert step["bf16_mixed"]["precision"] == "bf16-mixed" and step["channels_last_off"]["channels_last"] is False
    data = res["data"]
    assert data["batches_timed"] == 3 and 0 <= data["data_wait_frac"] <= 1 and positive(data["samples_per_s"])
    smoke = res["smoke"]
    assert smoke["rc"] == 0 and positive(smoke["AbsRel"]), smoke
    assert res["predict"]["results"] and positive(res["wall_s"])


def test_train_step_demo_smoke(tmp_path, monkeypatch):
    """The demo preset composes the default configuration (KBR_SMOKE=1: its tiny render and frames) and
    reports the five-part split, the networks' FLOPs and the fixed-batch loss."""
    monkeypatch.setenv("KBR_SMOKE", "1")
    res = run_main(train_step, ["--preset", "demo", "--steps", "2", "--warmup", "1", "--data-root",
                                str(tmp_path / "data"), "--out-dir", str(tmp_path / "run")], tmp_path)
    (r,) = res
    assert r["preset"] == "demo" and r["depth"] == "resnet10t" and r["pose"] == "flow_pyramid"
    assert sorted(r["shape"]) == [64, 96] and r["batch_size"] == 2 and r["supports"] == 2 and r["keep_freed_memory"] is True
    assert set(r["split_s_median"]) >= {"data_wait", "forward", "loss", "backward", "optimiser"}
    assert all(positive(r["split_s_median"][k]) for k in ("data_wait", "forward", "backward", "optimiser"))
    f = r["flops"]
    assert positive(f["depth"]["gflop_fwd_bwd"]) and positive(f["pose"]["gflop_fwd_bwd"])
    assert f["gflop_per_step"] == pytest.approx(f["depth"]["gflop_fwd_bwd"] + f["pose"]["gflop_fwd_bwd"])
    assert f["achieved_gflops"] == pytest.approx(f["gflop_per_step"] / f["networks_s"])
    assert positive(r["fixed_batch_loss"]) and len(r["losses"]) == 3 and positive(r["step_s_median"])


def test_data_loading_fixture_layouts(fixture_cache):
    """Every case's fixture loads through its real class at the paper's shapes (no loader run)."""
    for case in ("slowtv_png", "kitti_png", "mannequin_jpg"):
        root = data_loading.ensure_fixture(fixture_cache, data_loading.CASES[case]["dataset"], "noise")
        ds = data_loading.build_dataset(case, root)
        key = next(iter(data_loading.build_sampler(ds, 1)))[0]
        sample = ds[key]
        assert sample["redraws"] == 0 and sample["imgs"].shape[0] == 3
        assert sample["imgs"].shape[-2] * sample["imgs"].shape[-1] <= 384 * 640   # AR-Aug's pixel budget
    kitti = fixture_cache / f"kitti_noise_v{data_loading.FIXTURE_VERSION}"
    assert (kitti / "2011_09_26" / "2011_09_26_drive_0001_sync" / "image_03" / "data").is_dir()


def test_eval_speed_quick(tmp_path):
    res = run_main(eval_speed, ["--quick"], tmp_path)
    groups = res["per_image"]["groups"]
    assert set(groups) == set(eval_speed.GROUPS)
    assert all(positive(g["images_per_s"]) and positive(g["s_median"]) for g in groups.values())
    assert [r["workers"] for r in res["kbr_eval"]] == sorted({1, res["config"]["cpus"]})
    assert all(positive(r["images_per_s"]) and r["images"] == 4 for r in res["kbr_eval"])


def test_inference_quick(tmp_path):
    res = run_main(inference, ["--quick"], tmp_path)
    r, ort = res["results"]
    assert r["model"] == "small" and r["backend"] == "eager" and r["shape"] == [96, 160] and r["params"] > 0
    assert positive(r["peak_rss_mib"]) and r["peak_rss_mib"] >= r["peak_rss_network_mib"]
    assert positive(r["network"][0]["images_per_s"]) and r["network"][0]["threads"] == 1
    assert r["kbr_predict"][0]["images"] == 2 and positive(r["kbr_predict"][0]["images_per_s"])
    # onnxruntime in its own process, without PyTorch: its RSS is its own (VmHWM, not the parent's ru_maxrss)
    assert ort["model"] == "small" and ort["backend"] == "onnxruntime" and ort["shape"] == [96, 160]
    assert not ort["torch_imported"] and positive(ort["network"][0]["images_per_s"]) and ort["kbr_predict"] == []
    assert positive(ort["peak_rss_mib"]) and ort["peak_rss_mib"] < r["peak_rss_mib"] and ort["max_abs_diff"] <= 1e-4
    assert res["skipped_backends"] == {}


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the clean skip on machines without CUDA")
def test_inference_skips_without_cuda(tmp_path):
    res = run_main(inference, ["--device", "cuda", "--precision", "bf16"], tmp_path)
    assert res["results"] == [] and "CUDA" in res["skipped"]


def test_epoch_timing_callback(tmp_path, capsys):
    """The callback's per-epoch parts add up, on a tiny Lightning model with validation and checkpoints."""
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint
    from torch.utils.data import DataLoader, TensorDataset

    class Model(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.net = torch.nn.Linear(4, 1)

        def training_step(self, batch, i):
            return self.net(batch[0]).pow(2).mean()

        def validation_step(self, batch, i):
            self.log("val/loss", self.net(batch[0]).pow(2).mean())

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    data = DataLoader(TensorDataset(torch.randn(12, 4)), batch_size=4)
    out = tmp_path / "timing.json"
    trainer = L.Trainer(max_epochs=2, limit_val_batches=1, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=tmp_path, num_sanity_val_steps=0,
                        callbacks=[EpochTiming(str(out)), ModelCheckpoint(dirpath=tmp_path)])   # saves every epoch
    trainer.fit(Model(), data, data)
    timing = json.loads(out.read_text())
    assert [e["epoch"] for e in timing["epochs"]] == [0, 1]
    for e in timing["epochs"]:
        assert e["steps"] == 3 and e["val_batches"] == 1
        assert positive(e["wall_s"]) and positive(e["steps_s"]) and positive(e["validation_s"])
        assert positive(e["checkpoint_s"]) and e["checkpoints"]
        assert abs(e["overhead_s"] - (e["wall_s"] - e["steps_s"])) < 1e-9
        assert abs(e["other_s"]) < 0.05 * e["wall_s"] + 1e-3
    assert timing["fit_end"] >= timing["train_end"] > 0
    summary = epoch_overhead.summarise(timing, timing["fit_start_unix"] - 1.0, 60.0)
    res = {"epochs": timing["epochs"], "summary": summary}
    assert res["summary"]["steps_per_epoch"] == [3, 3] and res["summary"]["steady_epochs"] == [1]
    assert abs(res["summary"]["startup_s"] - 1.0) < 1e-6
    epoch_overhead.print_table(res)
    assert "overhead" in capsys.readouterr().out


def test_epoch_overhead_overrides_compose(tmp_path, monkeypatch):
    """The script's train.py overrides compose, and the timing callback instantiates from them."""
    from hydra.utils import instantiate

    from kbr.config import compose_config

    args = epoch_overhead.argparse.Namespace(epochs=3, num_workers=1, evaluate=False, persistent_workers="false",
                                             quick=True, overrides=["trainer.limit_val_batches=1"])
    params = {**epoch_overhead.TINY, "version": 5}
    cmd = epoch_overhead.train_command(tmp_path / "data", params, tmp_path / "run", tmp_path / "t.json", args)
    assert Path(cmd[1]) == ROOT / "train.py"
    cfg = compose_config([o for o in cmd[2:] if not o.startswith("hydra.")], tmp_path)
    assert cfg.trainer.max_epochs == 3 and cfg.data.num_workers == 1 and cfg.data.persistent_workers is False
    assert cfg.trainer.limit_val_batches == 1 and cfg.evaluate is False and cfg.callbacks.progress is None
    assert cfg.data.prepare.n_train_seqs == 3 and cfg.data.prepare.frames_per_seq == 12
    assert isinstance(instantiate(cfg.callbacks.timing), EpochTiming)


@pytest.mark.skipif(os.environ.get("KBR_BENCH_E2E") != "1", reason="30-60 s on 2 cores: set KBR_BENCH_E2E=1")
def test_epoch_overhead_end_to_end(tmp_path):
    out = tmp_path / "eo.json"
    proc = subprocess.run([sys.executable, str(BENCH / "epoch_overhead.py"), "--quick", "--cache-dir", str(tmp_path),
                           "--out", str(out), "--", "+trainer.limit_train_batches=1", "trainer.limit_val_batches=1"],
                          cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(out.read_text())
    assert len(res["epochs"]) == 2 and all(e["steps"] == 1 for e in res["epochs"])
    assert positive(res["summary"]["steady_mean"]["overhead_s"]) and positive(res["summary"]["startup_s"])


def test_learning_disparity_correlation_and_sky_order():
    """The learning benchmark's depth-order numbers on hand-made maps: the true disparity correlates
    perfectly, its inverse (near shown far, which lsqr alignment can still fit) negatively; a sky
    predicted at the lowest disparity is farther than the median ground pixel, one at the highest is not."""
    import learning

    depth = np.tile(np.linspace(2.0, 50.0, 6)[:, None], (1, 5)).astype(np.float32)   # rows from 2 to 50
    depth[0] = 0.0                                                                    # top row: sky (GT 0)
    valid_disp = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-6), 0.0)
    assert learning.disparity_correlation(valid_disp, depth, 1e-3, 100) == pytest.approx(1.0)
    assert learning.disparity_correlation(-valid_disp, depth, 1e-3, 100) == pytest.approx(-1.0)
    ground = depth > 0
    far_sky = valid_disp.copy()
    far_sky[0] = 0.001
    c = learning.sky_counts(far_sky, depth, ground)
    assert c == {"sky": 5, "farther": 5, "farther_p90": 5, "nearer_near_ground": 0, "ground_ordered": True}
    near_sky = valid_disp.copy()
    near_sky[0] = 1.0
    c = learning.sky_counts(near_sky, depth, ground)
    assert c["farther"] == 0 and c["nearer_near_ground"] == 5 and c["ground_ordered"]
    # ground upside down (far ground brightest), sky between: farther than the median, not nearest
    flipped = np.where(depth > 0, depth / 50.0, 0.0)
    flipped[0] = 0.5
    c = learning.sky_counts(flipped, depth, ground)
    assert not c["ground_ordered"] and c["nearer_near_ground"] == 0
    s = learning.sky_summary([learning.sky_counts(far_sky, depth, ground), c, None])
    assert s["sky_nearer_near_ground"] == 0.0 and s["ground_ordered_images"] == 0.5 and s["sky_images"] == 2


def _pose(yaw_deg: float, pitch_deg: float, t) -> np.ndarray:
    from kbr.data.synthetic.trajectory import euler_to_matrix

    T = np.eye(4)
    T[:3, :3] = euler_to_matrix(np.radians(yaw_deg), np.radians(pitch_deg), 0.0)
    T[:3, 3] = t
    return T


def test_learning_pose_errors_on_hand_made_transforms():
    """The learning benchmark's pose numbers: the truth scores cosine 1, error 0, correlations 1; a
    translation reversed for every pair scores cosine -1; a constant prediction that ignores the
    direction of motion (the same for a forward and a backward pair) scores cosine 0 and no yaw
    correlation; a yaw off by 2 degrees is a 2-degree error whatever the scale of the translation."""
    import learning

    yaws, pitches = [1.0, -0.5, 0.8, -1.2], [0.3, -0.2, 0.1, 0.4]
    true = np.stack([_pose(y, p, [0.1 * s, 0.0, 1.0 * s]) for y, p, s in zip(yaws, pitches, [1, -1, 1, -1])])
    same = learning.pose_errors(true, true)
    assert same["t_dir_cos"] == pytest.approx(1.0) and same["t_dir_right"] == 1.0
    assert same["rot_err_deg"] == pytest.approx(0.0, abs=1e-5)
    assert same["yaw_corr"] == pytest.approx(1.0) and same["pitch_corr"] == pytest.approx(1.0)
    assert same["rot_true_deg"] == pytest.approx(same["rot_pred_deg"])

    reversed_t = true.copy()
    reversed_t[:, :3, 3] *= -1
    assert learning.pose_errors(reversed_t, true)["t_dir_cos"] == pytest.approx(-1.0)

    constant = np.stack([_pose(-1.0, 0.0, [0.0, 0.0, 0.01])] * 4)
    c = learning.pose_errors(constant, true)
    assert c["t_dir_cos"] == pytest.approx(0.0, abs=0.05) and c["t_dir_right"] == 0.5
    assert c["yaw_corr"] == 0.0

    off = np.stack([_pose(y + 2.0, p, 100 * T[:3, 3]) for y, p, T in zip(yaws, pitches, true)])
    assert learning.pose_errors(off, true)["rot_err_deg"] == pytest.approx(2.0, abs=0.02)
    assert learning.pose_errors(off, true)["t_dir_cos"] == pytest.approx(1.0)


def test_learning_pose_correlation_is_within_sequences():
    """A per-sequence yaw bias that follows the sequences' mean yaw is not a sign of seeing the
    motion: pooled, it correlates; within the groups, the constant-per-sequence prediction scores 0."""
    import learning

    true = np.stack([_pose(y, 0.0, [0, 0, 1]) for y in [0.9, 1.1, 1.0, -1.1, -0.9, -1.0]])
    biased = np.stack([_pose(b, 0.0, [0, 0, 1]) for b in [1.0] * 3 + [-1.0] * 3])
    groups = np.array(["a"] * 3 + ["b"] * 3)
    assert learning.pose_errors(biased, true)["yaw_corr"] > 0.9
    assert learning.pose_errors(biased, true, groups)["yaw_corr"] == 0.0
    assert learning.pose_errors(true, true, groups)["yaw_corr"] == pytest.approx(1.0)


def test_shards_quick(tmp_path, fixture_cache):
    import shards as bench_shards

    res = run_main(bench_shards, ["--quick", "--cache-dir", str(fixture_cache)], tmp_path)
    c = res["copy"]
    assert c["frames"] == 32 and c["shard_mb"] == pytest.approx(c["tree_mb"], rel=0.01) and positive(c["seconds"])
    for kind in ("files", "shards", "url"):
        (run,) = res["rate"][kind]
        assert run["workers"] == 1 and positive(run["samples_per_s_per_worker"]) and len(run["rounds"]) == 1
    b = res["bytes"]
    assert b["rchar_files"] > 0.5 * b["encoded_per_sample"] > 5 * b["rchar_shards"]   # files read(), shards mmap
    s = res["startup"]
    assert s["frames"] == 5000 and s["files"]["items"] == s["shards"]["items"] == 5 * 998
    assert positive(s["shards"]["build_s"]) and positive(s["files"]["build_s"])
