"""Your own video in, with learned intrinsics: `kbr-slowtv build --intrinsics learned` (no COLMAP) on a
rendered clip with a known camera, the unknown-K layout, training on it alone with `data=videos`
(intrinsics_learned.txt beside the checkpoints), the refusal without learned K, kbr-predict on the clip,
and the bad inputs of the build."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from kbr.cli.predict import main as predict_main
from kbr.cli.slowtv import main as slowtv_main
from kbr.config import ConfigurationError, compose_config
from kbr.data.base import SlowTVDataset
from kbr.data.intrinsics import UNKNOWN_MARKER, read_intrinsics
from kbr.data.synthetic.video import render_video
from kbr.learned_intrinsics import read_table, sequence_items
from kbr.train import run

H, W, N_FRAMES, FOCAL = 64, 96, 30, 0.8
BUILD = ["--intrinsics", "learned", "--category", "Natural", "--trim-s", "0", "--val-gap", "2", "--split-rule", "tail"]


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> tuple[Path, np.ndarray]:
    d = tmp_path_factory.mktemp("own_videos")
    K = render_video(d / "walk.mp4", N_FRAMES, (H, W), focal=FOCAL, seed=5)
    return d / "walk.mp4", K


@pytest.fixture(scope="module")
def root(clip, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("own_built") / "videos"
    assert slowtv_main(["build", "--videos", str(clip[0]), "--out", str(out), *BUILD]) == 0
    return out


def train_overrides(root: Path, out: Path) -> list[str]:
    """data=videos alone, seconds on the CPU: tiny networks, 2 steps of 2 frames."""
    return ["data=videos", f"data.root={root}", "data.dataset.shape=[64,96]", "data.dataset.portrait_shape=[96,64]",
            "data.ref_shape=[64,96]", "data.batch_size=2", "data.num_workers=0", "+trainer.limit_train_batches=2",
            "trainer.max_epochs=1", "trainer.limit_val_batches=1", "trainer.log_every_n_steps=1", "model.depth_net.encoder=test_resnet",
            "model.pose_net.encoder=test_resnet", "model.pose_net.hidden=16", "logger=csv", "callbacks.progress=null",
            f"hydra.run.dir={out}"]


@pytest.fixture(scope="module")
def trained(root, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("own_run")
    results = run(compose_config(train_overrides(root, out), out))
    return out, results


def test_learned_build_layout_marks_the_intrinsics_unknown(root):
    frames = sorted(p.stem for p in (root / "00000").glob("*.png"))
    assert frames == [f"{i:010d}" for i in range(N_FRAMES)]
    # No made-up K: the marker instead of intrinsics.txt, which an old reader asks for by name.
    assert (root / "00000" / UNKNOWN_MARKER).is_file() and not (root / "00000" / "intrinsics.txt").exists()
    with pytest.raises(FileNotFoundError, match="missing intrinsics file .*intrinsics.txt.*method.learn_K=true"):
        read_intrinsics(root / "00000" / "intrinsics.txt")
    assert (root / "categories.txt").read_text() == "Natural\n"
    val = (root / "splits" / "all" / "val_files.txt").read_text().split()[1::2]
    train = (root / "splits" / "natural" / "train_files.txt").read_text().split()[1::2]
    assert val == frames[-3:] and train == frames[:N_FRAMES - 3 - 2]
    # The category sets the support offsets as in the mix (conf/data/videos.yaml's max_offset).
    ds = SlowTVDataset(root, mode="train", shape=(H, W), max_offset={"natural": 5, "underwater": 5, "driving": 1})
    assert ds.unknown_intrinsics() == ["00000"] and ds.category("00000") == "Natural" and ds.offset_limit("00000") == 5
    item = ds[(0, 1, None)]
    assert torch.isnan(item["K"][:2, :3]).sum() == 4 and item["K"][2, 2] == 1   # fx, fy, cx, cy unknown
    assert torch.isfinite(item["imgs"]).all()


def test_train_on_the_video_alone_writes_the_learned_K(trained):
    out, results = trained
    assert results == {}   # no ground truth in a user's video: no final evaluation, and no error
    assert (out / "checkpoints" / "last.ckpt").is_file() and not (out / "results").exists()
    (row,) = read_table(out / "checkpoints" / "intrinsics_learned.txt")
    assert row["seq"] == "00000" and row["pairs"] >= 1 and math.isnan(row["data_fx/W"])
    assert 0.2 < row["fx/W"] < 3 and 0.2 < row["fy/H"] < 3 and 0 < row["cx/W"] < 1 and 0 < row["cy/H"] < 1
    assert (row["h"], row["w"], row["H"], row["W"]) == (64, 96, H, W)
    assert row["fx"] == pytest.approx(row["fx/W"] * row["w"], rel=1e-4)
    assert row["fx_native"] == pytest.approx(row["fx/W"] * W, rel=1e-4)
    metrics = (out / "csv" / "version_0" / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"K_learned/fx", "K_learned/fy", "K/fx"} <= set(metrics) and "K/fx_rel_err" not in metrics


def test_fixed_K_on_unknown_intrinsics_refuses_before_training(root, tmp_path):
    with pytest.raises(ConfigurationError, match=r"unknown .*method.learn_K=false.*method.learn_K=true"):
        run(compose_config([*train_overrides(root, tmp_path), "method.learn_K=false"], tmp_path))
    assert not (tmp_path / "checkpoints" / "last.ckpt").exists()
    # As typed: one line, exit code 2.
    r = subprocess.run([sys.executable, "-m", "kbr.cli.train", *train_overrides(root, tmp_path / "cli"),
                        "method.learn_K=false"], capture_output=True, text=True, env={**__import__("os").environ,
                                                                                      "WANDB_MODE": "disabled"})
    assert r.returncode == 2, r.stderr[-2000:]
    errors = [ln for ln in r.stderr.splitlines() if "error" in ln.lower()]
    assert len(errors) == 1 and errors[0].startswith("kbr-train: error: the dataset intrinsics"), r.stderr[-2000:]


def test_fine_tune_from_a_checkpoint_and_predict_with_the_learned_K(trained, root, clip, tmp_path):
    out, _ = trained
    ckpt = out / "checkpoints" / "last.ckpt"
    tuned = tmp_path / "tuned"
    run(compose_config([*train_overrides(root, tuned), f"init_from={ckpt}"], tuned))
    assert (tuned / "checkpoints" / "intrinsics_learned.txt").is_file()
    preds = tmp_path / "preds"
    assert predict_main(["--ckpt", str(tuned / "checkpoints" / "last.ckpt"), str(clip[0]), "--every", "10", "--ply",
                         "--width", str(W), "--out", str(preds), "--no-progress"]) == 0
    report = json.loads((preds / "kbr_predict.json").read_text())
    item = report["items"]["walk/000010"]
    assert item["K_source"] == "learned" and 0.2 * W < item["K"][0] < 3 * W
    assert (preds / "walk" / "000010.ply").is_file()


def test_paper_scale_composes_for_your_videos(root):
    cfg = compose_config(["preset=paper", "data=videos", f"data.root={root}", "init_from=kbr.ckpt"], "/tmp/kbr-test-out")
    ds = cfg.data.dataset
    assert cfg.data.name == "videos" and cfg.model.depth_net.encoder == "convnext_base.fb_in1k"
    assert list(ds.shape) == [720, 1280] and list(ds.val_shape) == [384, 640] and cfg.data.batch_size == 4
    assert cfg.data.test_mode is None and list(cfg.data.eval.datasets) == [] and cfg.init_from == "kbr.ckpt"
    demo = compose_config(["data=videos", f"data.root={root}"], "/tmp/kbr-test-out")
    assert list(demo.data.dataset.shape) == [96, 160] and demo.model.depth_net.encoder == "resnet10t"


def test_bad_inputs_are_one_line_each_and_write_nothing(clip, tmp_path, capsys):
    vids = tmp_path / "vids"
    vids.mkdir()
    (vids / "broken.mp4").write_bytes(b"not a video at all")
    (vids / "good.mp4").write_bytes(clip[0].read_bytes())
    out = tmp_path / "out"
    assert slowtv_main(["build", "--videos", str(vids), "--out", str(out), *BUILD]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"kbr-slowtv: error: cannot open video '{vids / 'broken.mp4'}' (OpenCV cannot read it: not a video, or a "
        "codec it lacks)"]
    assert not out.exists()   # nothing half-written: not even the good video's frames
    empty = tmp_path / "empty"
    empty.mkdir()
    assert slowtv_main(["build", "--videos", str(empty), "--out", str(out), *BUILD]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"kbr-slowtv: error: no video files (.mp4, .mkv, .webm, "
                                                            f".mov, .avi) in '{empty}'"]
    assert slowtv_main(["build", "--videos", str(clip[0]), "--out", str(out), "--intrinsics", "learned",
                        "--category", "Natural"]) == 2        # 3 s of video against the default --trim-s 300
    assert "lasts 3.0 s" in capsys.readouterr().err and not out.exists()
    with pytest.raises(SystemExit) as e:
        slowtv_main(["build", "--videos", str(vids), "--out", str(out), "--intrinsics", "exif", "--category", "Natural"])
    assert e.value.code == 2 and "invalid choice: 'exif'" in capsys.readouterr().err


def test_list_file_of_local_videos(clip, tmp_path):
    (tmp_path / "clips").mkdir()
    (tmp_path / "clips" / "a.mp4").write_bytes(clip[0].read_bytes())
    lst = tmp_path / "mine.txt"
    lst.write_text("# my videos\nclips/a.mp4\n" + str(clip[0]) + "\n")
    out = tmp_path / "out"
    assert slowtv_main(["build", "--videos", str(lst), "--out", str(out), *BUILD]) == 0
    assert all((out / s / UNKNOWN_MARKER).is_file() for s in ("00000", "00001"))
    lst.write_text("clips/missing.mp4\n")
    assert slowtv_main(["build", "--videos", str(lst), "--out", str(tmp_path / "o2"), *BUILD]) == 2


def test_colmap_build_replaces_the_marker(root, tmp_path, monkeypatch):
    """Rebuilt with --intrinsics colmap, a sequence gets intrinsics.txt and loses its marker (COLMAP
    replaced by a stand-in); the JPEG copy of kbr-prepare keeps an unknown K unknown."""
    import shutil

    import kbr.slowtv.builder as builder
    from kbr.data.prepare import prepare_slowtv
    from kbr.slowtv.builder import BuildConfig, estimate_intrinsics

    jpg = prepare_slowtv(root, tmp_path / "jpg")
    assert jpg == {"00000": N_FRAMES} and (tmp_path / "jpg" / "00000" / UNKNOWN_MARKER).is_file()
    seq = tmp_path / "00000"
    shutil.copytree(root / "00000", seq)
    K = np.eye(4)
    K[0, 0] = K[1, 1] = 77.0
    monkeypatch.setattr(builder, "colmap_intrinsics", lambda frames, work, min_registered: K)
    estimate_intrinsics(seq, [f"{i:010d}" for i in range(N_FRAMES)], BuildConfig(colmap_frames=10))
    assert (seq / "intrinsics.txt").is_file() and not (seq / UNKNOWN_MARKER).exists()


def test_pairs_spread_over_each_sequence():
    items = [("a", f"{i}") for i in range(10)] + [("b", "0"), ("c", "0")]
    assert sequence_items(items, 3, 2) == {"a": [0, 4, 9], "b": [10]}


def test_benchmark_quick(tmp_path):
    """benchmarks/own_video_K.py at its tiniest: it runs and reports the K before and after against the truth."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import own_video_K

    out = tmp_path / "k.json"
    assert own_video_K.main(["--quick", "--work", str(tmp_path / "work"), "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["true"]["fx/W"] == pytest.approx(1.0) and res["true"]["cx/W"] == pytest.approx(0.5)
    assert res["steps"] == 2 and res["curve"] and res["curve"][-1]["step"] == 2
    for name in ("before", "after"):
        assert 0 <= res[name]["fx/W_rel_err"] < 1 and math.isfinite(res[name]["fy/H"])
    # The probe: with the true depth and pose the training loss is lowest at the true focal (an exact
    # warp), and the networks' pose is scored against the clip's true motion.
    assert res["probe"]["true_depth_and_pose"]["pull_fx/W"] == pytest.approx(1.0)
    for name in ("before", "after"):
        pr = res["probe"][name]
        assert len(pr["loss_vs_focal"]) == len(own_video_K.FOCAL_GRID) and pr["pose"]["pairs"] == 8
        assert all(math.isfinite(r["loss"]) for r in pr["loss_vs_focal"]) and -1 <= pr["pose"]["t_dir_cos"] <= 1


def test_the_training_loss_descends_to_the_true_focal():
    """Given the true depth and pose of a rendered clip, the photometric term of training (minimum over
    two supports, automasking) pulls the focal-length head's softplus output from where an untrained
    head starts (about 0.7) to the renderer's focal: K receives the loss's gradient through the warp,
    in pixels of the input size, and its minimum is the true one (the tests above check the plumbing,
    this the signal the plumbing carries)."""
    from kbr.data.synthetic.video import clip_triplets
    from kbr.geometry import intrinsics_from_normalised, warp_supports
    from kbr.losses import reconstruction_loss

    h, w, focal = 48, 80, 1.0
    ts = (8, 20, 32)
    clip = clip_triplets(40, 3, (h, w), focal, ts)
    target, supports, depth, T = clip["target"], clip["supports"], clip["depth"][None], clip["T"]
    centre = torch.tensor([[0.5, 0.5]]).expand(len(ts), 2)

    def loss_at(raw: torch.Tensor) -> torch.Tensor:
        f = torch.nn.functional.softplus(raw).expand(len(ts), 2)
        warped = warp_supports(supports, depth, intrinsics_from_normalised(f, centre, h, w, "corrected"), T, "corrected")
        torch.manual_seed(0)
        return reconstruction_loss(target, warped, supports)[0]

    raw = torch.full((1, 2), 0.0, requires_grad=True)          # softplus(0) = 0.693
    opt = torch.optim.Adam([raw], lr=0.05)
    for _ in range(60):
        opt.zero_grad()
        loss = loss_at(raw)
        loss.backward()
        opt.step()
    fx_w, fy_h = torch.nn.functional.softplus(raw.detach())[0]
    assert float(fx_w) == pytest.approx(focal, rel=0.03)
    assert float(fy_h) == pytest.approx(focal * w / h, rel=0.03)
    assert float(loss_at(raw.detach())) < 0.5 * float(loss_at(torch.zeros(1, 2)))
