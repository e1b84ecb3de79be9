"""`kbr-eval ckpt=... eval=...`: a real (tiny) training run evaluated from its checkpoint."""
import csv

import numpy as np
import pytest
import torch
import yaml
from PIL import Image

from conftest import tiny_overrides
from kbr.cli.aggregate import main as aggregate_main
from kbr.cli.evaluate import main as eval_main
from kbr.train import run
from kbr.config import compose_config
from kbr.eval.predict import load_depth_net


@pytest.fixture(scope="module")
def trained_run(tiny_synthetic, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "exp" / "base" / "042"
    cfg = compose_config([*tiny_overrides(tiny_synthetic, run_dir), "+trainer.limit_train_batches=2",
                          "trainer.max_epochs=1", "evaluate=false"], run_dir)
    run(cfg)
    return run_dir


def test_checkpoint_mode_writes_results_in_the_run_folder(trained_run, tiny_synthetic, tmp_path):
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert state["kbr_config"]["model"]["depth_net"]["encoder"] == "test_resnet"
    args = [f"ckpt={ckpt}", "eval=synthetic", f"eval.dataset.root={tiny_synthetic}",
            f"eval_targets_dir={tmp_path / 'targets'}", "eval.shape=[64,96]", "align=[lsqr,median]",
            "workers=1", "progress=false"]
    assert eval_main(args) == 0
    res = {a: yaml.safe_load((trained_run / "results" / f"synthetic_last_{a}.yaml").read_text())
           for a in ("lsqr", "median")}
    for m in res.values():
        assert {"AbsRel", "F-Score (10)", r"$\delta_{.25}$", "Chamfer", "Scale", "Shift"} <= set(m)
        assert 0 < m["AbsRel"] < 200
    assert res["median"]["Shift"] == 0 and res["lsqr"]["Shift"] != 0

    # The exported predictions are the network's own output on each resized test image, scaled to
    # disparities in [1/100, 1/0.1] as the official predictor stores them.
    with np.load(trained_run / "predictions" / "synthetic_last.npz") as f:
        pred, kind, protocol = f["pred"], str(f["disparity"]), str(f["protocol"])
    assert kind == "scaled" and protocol == "official" and 0.01 <= pred.min() and pred.max() <= 10
    with np.load(tmp_path / "targets" / "synthetic_v7.npz") as f:
        n_targets = len(f["depth"])
    assert pred.shape == (n_targets, 64, 96)
    from kbr.eval.datasets import create_eval_dataset

    ds = create_eval_dataset("synthetic", tiny_synthetic)
    net = load_depth_net(ckpt)
    img = np.asarray(Image.fromarray(ds.load(1)["image"]).resize((96, 64), resample=Image.Resampling.BILINEAR))
    with torch.no_grad():
        sigmoid = net(torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255)[0][0, 0].numpy()
    assert np.allclose(9.99 * sigmoid + 0.01, pred[1], atol=1e-5)

    # Results land where kbr-aggregate looks: <root>/<variant>/<seed>/results.
    out_csv = tmp_path / "table.csv"
    assert aggregate_main([str(trained_run.parent.parent), "--datasets", "synthetic", "--metrics", "AbsRel",
                           "--csv", str(out_csv)]) == 0
    rows = list(csv.DictReader(out_csv.open()))
    assert rows[0]["variant"] == "base" and float(rows[0]["synthetic/AbsRel"]) == pytest.approx(res["lsqr"]["AbsRel"])


def test_checkpoint_mode_bad_input(trained_run, tmp_path, capsys):
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    assert eval_main(["eval=synthetic"]) == 2
    assert "ckpt=PATH is required" in capsys.readouterr().err
    assert eval_main([f"ckpt={tmp_path / 'nope.ckpt'}", "eval=synthetic"]) == 2
    assert "nope.ckpt' does not exist" in capsys.readouterr().err
    assert eval_main([f"ckpt={ckpt}", "eval=syns_vall"]) == 2
    assert "syns_vall" in capsys.readouterr().err
    assert eval_main([f"ckpt={ckpt}", "eval=sintel", f"paths.data_dir={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "Sintel") in err and "MPI-Sintel" in err
    assert eval_main([f"ckpt={ckpt}", "--align", "lsqr"]) == 2
    err = capsys.readouterr().err
    assert "unknown option(s) ['--align']" in err and "kbr-eval-arrays" in err and len(err.splitlines()) == 1


def test_training_evaluates_zero_shot_datasets(tiny_synthetic, tmp_path):
    """data.eval.datasets: after training, last.ckpt is evaluated on each conf/eval dataset."""
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    (data_dir / "synthetic_v7").symlink_to(tiny_synthetic)       # where conf/eval/synthetic.yaml looks
    run_dir = tmp_path / "exp" / "base" / "042"
    cfg = compose_config([*tiny_overrides(tiny_synthetic, run_dir), "+trainer.limit_train_batches=2",
                          "trainer.max_epochs=1", "+data.test_mode=null", "+data.eval.datasets=[synthetic,nyud]",
                          f"paths.data_dir={data_dir}"], run_dir)
    results = run(cfg)
    assert set(results) == {"synthetic/lsqr", "synthetic/median"}      # nyud is not on disk: skipped
    on_disk = yaml.safe_load((run_dir / "results" / "synthetic_last_lsqr.yaml").read_text())
    assert on_disk["AbsRel"] == pytest.approx(results["synthetic/lsqr"]["AbsRel"])
    assert (data_dir / "targets" / "synthetic_v7.npz").is_file()


def _ckpt_args(ckpt, tiny_synthetic, targets_dir, *extra):
    return [f"ckpt={ckpt}", "eval=synthetic", f"eval.dataset.root={tiny_synthetic}", f"eval_targets_dir={targets_dir}",
            "eval.shape=[64,96]", "align=lsqr", "workers=1", "progress=false", *extra]


def test_corrected_protocol_never_touches_the_published_layout(trained_run, tiny_synthetic, tmp_path):
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    targets = tmp_path / "targets"
    assert eval_main(_ckpt_args(ckpt, tiny_synthetic, targets)) == 0
    official = trained_run / "results" / "synthetic_last_lsqr.yaml"
    before = official.read_text()
    assert eval_main(_ckpt_args(ckpt, tiny_synthetic, targets, "protocol=corrected")) == 0
    corrected = trained_run / "results_corrected" / "synthetic_last_lsqr.yaml"
    assert official.read_text() == before and corrected.is_file()
    with np.load(trained_run / "predictions_corrected" / "synthetic_last.npz") as f:
        assert str(f["protocol"]) == "corrected"
    with np.load(tmp_path / "targets_corrected" / "synthetic_v7.npz") as f:
        assert str(f["protocol"]) == "corrected"
    with np.load(targets / "synthetic_v7.npz") as f:
        assert str(f["protocol"]) == "official"
    # kbr-aggregate reads the published layout only: the official numbers.
    out_csv = tmp_path / "t.csv"
    assert aggregate_main([str(trained_run.parent.parent), "--datasets", "synthetic", "--metrics", "AbsRel",
                           "--csv", str(out_csv)]) == 0
    row = next(csv.DictReader(out_csv.open()))
    assert float(row["synthetic/AbsRel"]) == pytest.approx(yaml.safe_load(before)["AbsRel"])


def test_cached_predictions_reused_and_raw_sigmoid_files_redone(trained_run, tiny_synthetic, tmp_path):
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    preds = trained_run / "predictions" / "synthetic_last.npz"
    assert eval_main(_ckpt_args(ckpt, tiny_synthetic, tmp_path / "t")) == 0
    stamp = preds.stat().st_mtime_ns
    assert eval_main(_ckpt_args(ckpt, tiny_synthetic, tmp_path / "t")) == 0
    assert preds.stat().st_mtime_ns == stamp                     # valid cache: reused
    with np.load(preds) as f:
        good = f["pred"]
    np.savez(preds, pred=(good - 0.01) / 9.99)                    # an older run's raw sigmoid, no metadata
    assert eval_main(_ckpt_args(ckpt, tiny_synthetic, tmp_path / "t")) == 0
    with np.load(preds) as f:
        assert str(f["disparity"]) == "scaled" and np.allclose(f["pred"], good, atol=1e-6)


def test_challenge_export_writes_the_mdec_zip(trained_run, tmp_path):
    import zipfile

    from eval_fixtures import make_syns

    make_syns(tmp_path / "syns")
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    assert eval_main([f"ckpt={ckpt}", "eval=syns_val", f"eval.dataset.root={tmp_path / 'syns'}", "eval.shape=[64,192]",
                      f"eval_targets_dir={tmp_path / 'targets'}", "export=challenge", "progress=false"]) == 0
    sub = trained_run / "challenge" / "syns_val_last.zip"
    with zipfile.ZipFile(sub) as zf:
        assert zf.namelist() == ["pred.npz"]
        with zf.open("pred.npz") as f, np.load(f) as npz:
            assert npz.files == ["pred"]
            pred = npz["pred"]
    assert pred.shape == (2, 64, 192) and pred.dtype == np.float32 and 0.01 <= pred.min() and pred.max() <= 10
    with np.load(trained_run / "predictions" / "syns_val_last.npz") as f:
        assert np.array_equal(f["pred"], pred) and list(f["names"]) == ["01 00.png", "07 00.png"]   # split order
    assert not (tmp_path / "targets").exists()                  # no ground truth needed
