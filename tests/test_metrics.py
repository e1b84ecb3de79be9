import numpy as np
import pytest
import yaml

from kbr.cli.evaluate import main as eval_main
from kbr.eval.align import align_depth, lsqr_scale_shift
from kbr.eval.evaluate import crop_mask, evaluate_image, mean_metrics
from kbr.eval.metrics import benchmark_metrics, eigen_metrics, metric_direction
from kbr.eval.pointcloud import pointcloud_metrics


def test_benchmark_metrics_hand_computed():
    gt = np.array([2.0, 4.0])
    pred = np.array([1.0, 5.0])
    m = benchmark_metrics(pred, gt)
    assert m["AbsRel"] == pytest.approx(100 * (0.5 + 0.25) / 2)
    assert m["SqRel"] == pytest.approx(100 * (1 / 2 + 1 / 4) / 2)
    assert m["RMSE"] == pytest.approx(1.0)
    assert m["MAE"] == pytest.approx(1.0)
    inv = np.array([1 - 0.5, 0.2 - 0.25])
    assert m["InvMAE"] == pytest.approx(1000 * np.abs(inv).mean())
    assert m["InvRMSE"] == pytest.approx(1000 * np.sqrt((inv ** 2).mean()))
    lg = np.log([0.5, 1.25])
    assert m["LogRMSE"] == pytest.approx(100 * np.sqrt((lg ** 2).mean()))
    assert m["LogMAE"] == pytest.approx(100 * np.abs(lg).mean())
    assert m["LogSI"] == pytest.approx(100 * np.sqrt((lg ** 2).mean() - lg.mean() ** 2))


def test_eigen_thresholds_hand_computed():
    gt = np.ones(5)
    pred = np.array([1.04, 1.09, 1.2, 1.5, 3.0])
    m = eigen_metrics(pred, gt)
    assert m[r"$\delta_{.05}$"] == 20 and m[r"$\delta_{.1}$"] == 40 and m[r"$\delta_{.25}$"] == 60
    assert m[r"$\delta_{.25^2}$"] == 80 and m[r"$\delta_{.25^3}$"] == 80


def test_lsqr_in_disparity_space_and_singular():
    gt_disp = np.array([0.1, 0.2, 0.5, 1.0])
    pred_disp = (gt_disp - 0.05) / 3.0
    s, t = lsqr_scale_shift(pred_disp, gt_disp)
    assert s == pytest.approx(3.0) and t == pytest.approx(0.05)
    assert lsqr_scale_shift(np.ones(4), gt_disp) == (0.0, 0.0)
    aligned, s, t = align_depth(1 / pred_disp, 1 / gt_disp, "lsqr")
    assert np.allclose(aligned, 1 / gt_disp)
    aligned, s, _ = align_depth(np.array([1.0, 2.0, 3.0]), np.array([2.0, 4.0, 6.0]), "median")
    assert s == 2.0
    aligned, s, _ = align_depth(np.array([1.0]), np.array([2.0]), 5.4)
    assert s == 5.4 and aligned[0] == 5.4
    with pytest.raises(ValueError, match="unknown alignment"):
        align_depth(np.ones(2), np.ones(2), "bogus")


def test_evaluate_image_sparse_low_res_and_empty():
    gt = np.zeros((8, 12))
    gt[::2, ::3] = np.linspace(1, 20, 16).reshape(4, 4)       # sparse LiDAR-like
    disp_full = np.where(gt > 0, 1 / np.maximum(gt, 1e-9), 0.05)
    # A ground-plane-like ramp of disparity; a prediction at half resolution (sampled at the low-res
    # pixel centres) upsamples exactly inside the image, so only the border rows err.
    ramp = 0.02 + 0.01 * np.arange(8.0)[:, None].repeat(12, 1)
    plane = 1 / ramp
    m = evaluate_image(3 * ramp + 0.1, plane, "lsqr")
    assert m["AbsRel"] == pytest.approx(0.0, abs=1e-4) and m["Scale"] == pytest.approx(1 / 3, rel=1e-5)
    low = 0.02 + 0.01 * (2 * np.arange(4.0) + 0.5)[:, None].repeat(6, 1)
    m_low = evaluate_image(low, plane, "lsqr")
    assert 0 < m_low["AbsRel"] < 5
    # A constant prediction makes the least-squares system singular: scale and shift are (0, 0).
    m = evaluate_image(np.full((4, 6), 0.37), plane, "lsqr")
    assert m["Scale"] == 0 and m["Shift"] == 0
    m = evaluate_image(disp_full * 0.3, gt, "median")
    assert m["AbsRel"] == pytest.approx(0.0, abs=1e-4)
    assert evaluate_image(np.ones((4, 6)), np.zeros((8, 12))) is None
    assert mean_metrics([None, {"AbsRel": 2.0}, {"AbsRel": 4.0}])["AbsRel"] == 3.0
    with pytest.raises(ValueError, match="NaN"):
        evaluate_image(np.full((4, 6), np.nan), plane)
    # max-depth mask and clipping
    far = np.full((8, 12), 150.0)
    assert evaluate_image(np.ones((8, 12)), far, max_depth=100) is None


def test_crops():
    m = crop_mask((480, 640), "nyud")
    assert m.sum() == (471 - 45) * (601 - 41) and m[45, 41] and not m[44, 41]
    g = crop_mask((375, 1242), "garg")
    assert g[int(0.40810811 * 375) + 1, 100] and not g[10, 100]


def test_pointcloud_hand_computed():
    K = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1]])
    gt = np.ones((2, 2))
    mask = np.ones((2, 2), bool)
    m = pointcloud_metrics(gt.copy(), gt, K, mask)
    assert m["Chamfer"] == 0 and m["F-Score (10)"] == pytest.approx(100 * 2 / (2 + 1e-5))
    # Every point 7.5 cm further (a long focal keeps the lateral change negligible): inside 10 cm,
    # outside 5 cm.
    K_long = np.array([[1000.0, 0, 0.5], [0, 1000.0, 0.5], [0, 0, 1]])
    m = pointcloud_metrics(gt + 0.075, gt, K_long, mask, subsample=1)
    assert m["F-Score (5)"] == 0.0 and m["IoU (5)"] == 0.0
    assert m["F-Score (20)"] == pytest.approx(100 * 2 / (2 + 1e-5))
    assert m["IoU (10)"] == pytest.approx(100 / (1 + 1e-5))
    # With f = 1 the lateral offsets grow with depth: distances 0.075, 0.106, 0.106, 0.130 m.
    m = pointcloud_metrics(gt + 0.075, gt, np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]]), mask, subsample=1)
    assert m["F-Score (10)"] == pytest.approx(100 * 2 * 0.0625 / (0.5 + 1e-5))
    assert m["IoU (10)"] == pytest.approx(100 * 0.0625 / (0.5 - 0.0625 + 1e-5))
    with pytest.raises(ValueError, match="ground-truth K"):
        pointcloud_metrics(gt, gt, None, mask)


def test_metric_directions():
    assert metric_direction("AbsRel") and not metric_direction("F-Score (10)")
    assert metric_direction("AbsRel-Edges")
    with pytest.raises(KeyError, match="direction"):
        metric_direction("Mystery")


def test_kbr_eval_cli(tmp_path, capsys):
    v, u = np.mgrid[0:16, 0:24]
    dense = np.stack([5 + 20 * v / 16 + 10 * u / 24 + k for k in range(4)])  # smooth: survives 2x downsampling
    depth = dense.copy()
    depth[0, :4] = 0   # invalid ground truth
    K = np.tile(np.array([[20.0, 0, 12, 0], [0, 20, 8, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), (4, 1, 1))
    pred = 1 / dense[:, ::2, ::2] * 7.0
    np.savez(tmp_path / "p.npz", pred=pred)
    np.savez(tmp_path / "t.npz", depth=depth, K=K)
    out = tmp_path / "r.yaml"
    rc = eval_main(["--preds", str(tmp_path / "p.npz"), "--targets", str(tmp_path / "t.npz"), "--align", "lsqr",
                    "--metrics", "eigen,benchmark,pointcloud", "--out", str(out), "--workers", "2"])
    assert rc == 0
    res = yaml.safe_load(out.read_text())
    assert list(res)[:3] == ["Scale", "Shift", "AbsRel"] and res["AbsRel"] < 10
    assert "F-Score (10)" in res
    np.savez(tmp_path / "bad.npz", pred=np.full((3, 8, 12), np.nan))
    assert eval_main(["--preds", str(tmp_path / "bad.npz"), "--targets", str(tmp_path / "t.npz")]) == 2
    assert "count mismatch" in capsys.readouterr().err
    np.savez(tmp_path / "nan.npz", pred=np.full((4, 8, 12), np.nan))
    assert eval_main(["--preds", str(tmp_path / "nan.npz"), "--targets", str(tmp_path / "t.npz")]) == 2
    assert "NaN" in capsys.readouterr().err
    np.savez(tmp_path / "noK.npz", depth=depth)
    assert eval_main(["--preds", str(tmp_path / "p.npz"), "--targets", str(tmp_path / "noK.npz"),
                      "--metrics", "pointcloud"]) == 2
    assert "'K'" in capsys.readouterr().err


def test_depth_edges_and_ibims_hand_computed():
    from kbr.eval.edges import depth_edges, ibims_metrics

    gt = np.full((40, 60), 20.0)
    gt[:, 30:] = 5.0                          # one vertical depth boundary
    assert np.unique(np.nonzero(depth_edges(gt))[1]).tolist() == [29]
    ramp = 2.0 + 0.5 * np.arange(40.0)[:, None].repeat(60, 1)
    assert not depth_edges(ramp).any()        # smooth surfaces have no depth edge
    gt_edges = np.zeros(gt.shape, bool)
    gt_edges[:, 29] = True
    pred = np.full(gt.shape, 20.0)
    pred[:, 32:] = 5.0                        # the boundary predicted 2 px to the right
    m = ibims_metrics(pred, gt, gt_edges, np.ones(gt.shape, bool))
    assert m["EdgeAcc"] == pytest.approx(2.0) and m["EdgeComp"] == pytest.approx(2.0)
    # Columns 30, 31 are near (5 m) but predicted far: over-estimated, 2 of 60 columns.
    assert m["Dir (+)"] == pytest.approx(100 * 2 / 60) and m["Dir (-)"] == 0
    assert m["DirAcc"] == pytest.approx(100 * 58 / 60)
    flat = ibims_metrics(np.full(gt.shape, 7.0), gt, gt_edges, np.ones(gt.shape, bool))
    assert flat["EdgeAcc"] == 10 and flat["EdgeComp"] == 10       # no predicted edge at all


def test_edge_pass_suffixes_every_metric(tmp_path):
    gt = np.full((48, 64), 20.0)
    gt[:, 32:] = 5.0
    gt[:6] = 0                                # no ground truth at the top
    edge = np.zeros(gt.shape, bool)
    edge[:, 31:33] = True                     # boundary pixels on both sides, as in SYNS-Patches
    disp = 1 / np.where(gt > 0, gt, 30.0)
    K = np.array([[40.0, 0, 32, 0], [0, 40, 24, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    out = evaluate_image(disp, gt, "lsqr", metrics=["eigen", "benchmark", "pointcloud", "ibims"], K=K,
                         edge=edge)
    for k in ("AbsRel", "F-Score (10)", "Scale"):
        assert k in out and f"{k}-Edges" in out
    assert "EdgeAcc" not in out and out["EdgeAcc-Edges"] <= 1.0 and out["DirAcc-Edges"] == pytest.approx(100)
    assert out["AbsRel-Edges"] == pytest.approx(0, abs=1e-6) and out["Scale-Edges"] == pytest.approx(1)
    with pytest.raises(ValueError, match="edge"):
        evaluate_image(disp, gt, "lsqr", metrics=["eigen", "ibims"])


def test_kbr_eval_crops_padded_targets_and_needs_edges(tmp_path):
    rng = np.random.default_rng(0)
    # Map 1 is smaller (10x14), zero-padded into the 12x16 array. Its disparity is a horizontal
    # ramp; the 12x16 prediction is the same ramp sampled so that a bilinear resize to 10x14
    # reproduces it exactly (pixel centres, no border clamping).
    small = 1 / (0.05 + 0.02 * np.arange(14.0))[None].repeat(10, 0)
    xs = np.arange(16.0)
    pred_small = (0.05 + 0.02 * ((xs + 0.5) * 14 / 16 - 0.5))[None].repeat(12, 0)
    depth = np.zeros((2, 12, 16))
    depth[0] = rng.uniform(2, 30, (12, 16))
    depth[1, :10, :14] = small
    shapes = np.array([[12, 16], [10, 14]])
    pred = np.stack([1 / depth[0], pred_small])
    np.savez(tmp_path / "p.npz", pred=pred)
    np.savez(tmp_path / "t.npz", depth=depth, K=np.tile(np.eye(4), (2, 1, 1)), shape=shapes)
    out = tmp_path / "r.yaml"
    assert eval_main(["--preds", str(tmp_path / "p.npz"), "--targets", str(tmp_path / "t.npz"), "--align", "1",
                      "--out", str(out), "--workers", "1"]) == 0
    # Each prediction is resized to its own map's size, so a perfect prediction stays perfect.
    assert yaml.safe_load(out.read_text())["AbsRel"] == pytest.approx(0, abs=1e-4)
    np.savez(tmp_path / "t2.npz", depth=depth, K=np.tile(np.eye(4), (2, 1, 1)))     # without 'shape'
    assert eval_main(["--preds", str(tmp_path / "p.npz"), "--targets", str(tmp_path / "t2.npz"), "--align", "1",
                      "--out", str(out), "--workers", "1"]) == 0
    assert yaml.safe_load(out.read_text())["AbsRel"] > 1
    assert eval_main(["--preds", str(tmp_path / "p.npz"), "--targets", str(tmp_path / "t.npz"),
                      "--metrics", "eigen,ibims"]) == 2
