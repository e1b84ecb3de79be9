import numpy as np
import pytest
import yaml

from kbr.cli.evaluate_arrays import main as eval_main
from kbr.eval.align import align_depth, lsqr_scale_shift
from kbr.eval.evaluate import crop_mask, evaluate_image, mean_metrics
from kbr.eval.metrics import benchmark_metrics, eigen_metrics, metric_direction
from kbr.eval.pointcloud import pointcloud_metrics


def test_benchmark_metrics_hand_computed():
    gt = np.array([2.0, 4.0])
    pred = np.array([1.0, 5.0])
    m = benchmark_metrics(pred, gt)
    assert m["AbsRel"] == pytest.approx(100 * (0.5 + 0.25) / 2)
    # The KITTI benchmark's relative squared error: 100 * mean(e^2 / t^2) = 100 * (1/4 + 1/16) / 2.
    assert m["SqRel"] == pytest.approx(100 * (1 / 4 + 1 / 16) / 2) == pytest.approx(15.625)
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
    # The Eigen group's own error keys: fractions, natural log, SqRel = mean(e^2 / t).
    m = eigen_metrics(np.array([1.0, 5.0]), np.array([2.0, 4.0]))
    assert m["AbsRel"] == pytest.approx((0.5 + 0.25) / 2) and m["SqRel"] == pytest.approx((1 / 2 + 1 / 4) / 2)
    assert m["LogRMSE"] == pytest.approx(np.sqrt((np.log(0.5) ** 2 + np.log(1.25) ** 2) / 2))


def test_later_group_wins_shared_keys():
    """Eigen and benchmark both define AbsRel/SqRel/RMSE/LogRMSE; the later one in the list wins (the
    published files list [eigen, benchmark]: AbsRel in %, SqRel relative)."""
    gt = np.full((4, 4), 2.0)
    disp = np.full((4, 4), 1 / 3.0)                 # depth 3 everywhere: e = 1, e/t = 0.5
    eb = evaluate_image(disp, gt, 1.0, metrics=["eigen", "benchmark"])
    be = evaluate_image(disp, gt, 1.0, metrics=["benchmark", "eigen"])
    assert eb["AbsRel"] == pytest.approx(50) and eb["SqRel"] == pytest.approx(25)
    assert be["AbsRel"] == pytest.approx(0.5) and be["SqRel"] == pytest.approx(0.5)
    assert eb["MAE"] == be["MAE"] == pytest.approx(1)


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
    # A constant prediction makes the least-squares system singular: scale and shift are (0, 0)
    # with the corrected (relative) test; the official test (det <= 0, float32 sums) only catches
    # an exactly singular system, e.g. a single valid pixel.
    m = evaluate_image(np.full((4, 6), 0.37), plane, "lsqr", protocol="corrected")
    assert m["Scale"] == 0 and m["Shift"] == 0
    one = np.zeros((8, 12))
    one[3, 4] = 7.0
    m = evaluate_image(np.full((4, 6), 0.5), one, "lsqr", protocol="official")   # A = [[.25, .5], [.5, 1]]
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


def test_crops_each_own_dataset_when_corrected_swapped_when_official():
    nyu = crop_mask((480, 640), "nyud", "corrected")
    assert nyu.sum() == (471 - 45) * (601 - 41) and nyu[45, 41] and not nyu[44, 41]
    g = crop_mask((375, 1242), "garg", "corrected")
    # rows int(0.408 * 375) = 153 .. int(0.992 * 375) = 371, columns 44 .. 1197
    assert g.sum() == (371 - 153) * (1197 - 44) and g[153, 44] and not g[152, 44] and not g[10, 100]
    # official: the NYU-D config gets the Garg fractions of its 480x640 maps (rows 195:476, cols 23:616)
    off = crop_mask((480, 640), "nyud", "official")
    assert off.sum() == (476 - 195) * (616 - 23) and off[195, 23] and not off[194, 23] and not off[45, 41]
    assert np.array_equal(crop_mask((480, 640), "garg", "official"), nyu)
    with pytest.raises(ValueError, match="480x640.*protocol=official"):
        crop_mask((375, 1242), "garg", "official")
    with pytest.raises(ValueError, match="unknown evaluation crop 'eigen'"):
        crop_mask((480, 640), "eigen")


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


def brute_edge_errors(pred_edges: np.ndarray, gt_edges: np.ndarray, radius: float = 10.0):
    """EdgeAcc/EdgeComp by exhaustive nearest-pixel search (independent of the distance transform)."""
    P, G = np.argwhere(pred_edges), np.argwhere(gt_edges)
    d_pg = np.sqrt(((P[:, None] - G[None]) ** 2).sum(-1)).min(1)
    d_gp = np.sqrt(((G[:, None] - P[None]) ** 2).sum(-1)).min(1)
    return d_pg[d_pg < radius].mean(), d_gp.mean()


def test_depth_edges_and_ibims_hand_computed():
    from kbr.eval.edges import depth_edges, ibims_metrics

    gt = np.full((40, 60), 20.0)
    gt[:, 30:] = 5.0                          # one vertical depth boundary
    # Canny of log depth: the maxima lie on both sides of the step (29, 30), never on the 1-px border.
    edges = depth_edges(gt)
    rows, cols = np.nonzero(edges)
    assert set(cols) == {29, 30} and rows.min() >= 1 and rows.max() <= 38 and edges[1:39, 30].all()
    ramp = 20.0 + 0.05 * np.arange(40.0)[:, None].repeat(60, 1)
    assert not depth_edges(ramp).any()        # a smooth far surface has no depth edge
    # ...but the thresholds apply to unnormalised log depth: the same slope close by is an "edge".
    assert depth_edges(ramp - 19.5).any()
    gt_edges = np.zeros(gt.shape, bool)
    gt_edges[:, 29] = True
    pred = np.full(gt.shape, 20.0)
    pred[:, 32:] = 5.0                        # the boundary predicted 2 px to the right
    pred_edges = depth_edges(pred)
    assert set(np.nonzero(pred_edges)[1]) == {31, 32}
    acc, comp = brute_edge_errors(pred_edges, gt_edges)
    assert 2 < acc < 3 and 2 <= comp < 2.3
    for protocol in ("official", "corrected"):
        m = ibims_metrics(pred, gt, gt_edges, np.ones(gt.shape, bool), protocol)
        assert m["EdgeAcc"] == pytest.approx(acc) and m["EdgeComp"] == pytest.approx(comp)
        # Columns 30, 31 are near (5 m) but predicted far: over-estimated, 2 of 60 columns.
        assert m["Dir (+)"] == pytest.approx(100 * 2 / 60) and m["Dir (-)"] == 0
        assert m["DirAcc"] == pytest.approx(100 * 58 / 60)
        flat = ibims_metrics(np.full(gt.shape, 7.0), gt, gt_edges, np.ones(gt.shape, bool), protocol)
        assert flat["EdgeAcc"] == 10 and flat["EdgeComp"] == 10       # no predicted edge at all


def test_ibims_protocol_differences():
    from kbr.eval.edges import depth_edges, ibims_metrics

    gt = np.full((40, 60), 20.0)
    gt[:, 30:] = 5.0
    gt[:10] = 0                                # no ground truth in the top quarter (sky)
    valid = gt > 0
    gt_edges = np.zeros(gt.shape, bool)
    gt_edges[10:, 29] = True
    pred = np.full(gt.shape, 20.0)
    pred[:, 45:] = 5.0                         # edges at columns 44/45: 15+ px from the GT edge
    off = ibims_metrics(pred, gt, gt_edges, valid, "official")
    cor = ibims_metrics(pred, gt, gt_edges, valid, "corrected")
    # dir_pixels: official counts the sky too (gt 0 = "near", predicted far left of column 45).
    near_wrong_valid = 15 * 30                 # columns 30..44 of the 30 valid rows: near, predicted far
    assert cor["Dir (+)"] == pytest.approx(100 * near_wrong_valid / (30 * 60))
    assert off["Dir (+)"] == pytest.approx(100 * (near_wrong_valid + 10 * 45) / (40 * 60))
    assert off["Dir (-)"] == cor["Dir (-)"] == 0
    # edge_comp_guard: no predicted edge within 10 px -> official caps EdgeComp at 10, corrected
    # measures it (>= 15 px).
    assert off["EdgeAcc"] == cor["EdgeAcc"] == 10
    assert off["EdgeComp"] == 10
    assert cor["EdgeComp"] == pytest.approx(brute_edge_errors(depth_edges(pred), gt_edges, 1e9)[1]) and cor["EdgeComp"] >= 15


def test_mean_keys_protocol():
    a, b = {"AbsRel": 1.0}, {"AbsRel": 3.0, "EdgeAcc-Edges": 2.0}
    assert mean_metrics([a, b], "corrected") == {"AbsRel": 2.0, "EdgeAcc-Edges": 2.0}
    assert mean_metrics([a, b], "official") == {"AbsRel": 2.0}      # the first image's keys only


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
    # Predicted edges on both sides of the step (GT edges there) plus the sky boundary nearby.
    assert "EdgeAcc" not in out and 0 <= out["EdgeAcc-Edges"] < 2
    # Directional errors: official counts the 6 sky rows (gt 0 = near, predicted 30 m) as wrong.
    assert out["DirAcc-Edges"] == pytest.approx(100 * 42 / 48) and out["Dir (+)-Edges"] == pytest.approx(100 * 6 / 48)
    cor = evaluate_image(disp, gt, "lsqr", metrics=["eigen", "ibims"], K=K, edge=edge, protocol="corrected")
    assert cor["DirAcc-Edges"] == pytest.approx(100)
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


def test_kbr_eval_reads_raw_sigmoid_predictions_of_older_runs(tmp_path):
    """Older kbr runs stored the raw sigmoid: --disparity sigmoid scales it (median/fixed results
    change, lsqr does not); a file saying disparity=sigmoid is scaled by itself."""
    rng = np.random.default_rng(1)
    depth = rng.uniform(2, 50, (2, 8, 12))
    sigmoid = (1 / depth - 0.01) / 9.99                  # what the network output for these depths
    np.savez(tmp_path / "t.npz", depth=depth, K=np.tile(np.eye(4), (2, 1, 1)))
    np.savez(tmp_path / "raw.npz", pred=sigmoid)
    np.savez(tmp_path / "tagged.npz", pred=sigmoid, disparity=np.array("sigmoid"))
    res = {}
    for name, args in {"as_is": ["--preds", str(tmp_path / "raw.npz")],
                       "flag": ["--preds", str(tmp_path / "raw.npz"), "--disparity", "sigmoid"],
                       "tagged": ["--preds", str(tmp_path / "tagged.npz")]}.items():
        for align in ("median", "lsqr"):
            out = tmp_path / f"{name}_{align}.yaml"
            assert eval_main([*args, "--targets", str(tmp_path / "t.npz"), "--align", align, "--workers", "1",
                              "--out", str(out)]) == 0
            res[name, align] = yaml.safe_load(out.read_text())["AbsRel"]
    assert res["flag", "median"] == pytest.approx(0, abs=1e-3) == res["tagged", "median"]
    assert res["as_is", "median"] > 1                       # the raw sigmoid is not a disparity
    assert res["as_is", "lsqr"] == pytest.approx(res["flag", "lsqr"], abs=1e-4)   # lsqr: affine-invariant
