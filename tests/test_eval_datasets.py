"""Each evaluation loader on a tiny fixture in its dataset's real format, the targets export, and
clear errors for datasets that are not on disk."""
import numpy as np
import pytest

from eval_fixtures import (make_ddad, make_diode, make_kitti, make_nyud, make_sintel, make_syns, make_tum,
                           write_dpt)
from kbr.eval.datasets import DatasetNotFound, create_eval_dataset, export_targets
from kbr.eval.datasets.syns import syns_intrinsics


def load_npz(path):
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def test_kitti_improved_gt_real_K_and_padded_targets(tmp_path):
    split = make_kitti(tmp_path / "raw", tmp_path / "annotated")
    ds = create_eval_dataset("kitti_eigen_zhou", tmp_path / "raw", depth_root=tmp_path / "annotated", split_file=split)
    assert len(ds) == 4
    item = ds.load(0)
    assert item["image"].shape == (24, 80, 3) and item["depth"].shape == (24, 80)
    assert item["depth"][12, 0] == pytest.approx(8.0) and item["depth"][12, 1] == 0 and item["depth"][0, 0] == 0
    # protocol=official (default): the unrectified K_02 the official export stores; corrected: P_rect_02.
    assert item["K"][0, 0] == pytest.approx(959.791) and item["K"][1, 2] == pytest.approx(224.1806)
    cor = create_eval_dataset("kitti_eigen_zhou", tmp_path / "raw", protocol="corrected",
                              depth_root=tmp_path / "annotated", split_file=split).load(0)
    assert cor["K"][0, 0] == pytest.approx(721.5377) and cor["K"][1, 2] == pytest.approx(172.854)
    assert np.array_equal(cor["depth"], item["depth"])
    t = load_npz(export_targets(ds, tmp_path / "t.npz", progress=False))
    assert str(t["protocol"]) == "official" and int(t["version"]) >= 2
    # Drives differ in size: zero-padded to the largest, each item's own size kept.
    assert t["depth"].shape == (4, 24, 80) and t["K"].shape == (4, 4, 4)
    assert t["shape"].tolist() == [[24, 80], [24, 80], [22, 76], [22, 76]]
    assert (t["depth"][2, 22:] == 0).all() and (t["depth"][2, :, 76:] == 0).all()
    assert t["depth"][3, 11, 0] == pytest.approx(10.0)
    assert str(t["names"][2]).startswith("2011_09_26/2011_09_26_drive_0005_sync 0000000003")


def test_kitti_missing_ground_truth_names_the_file(tmp_path):
    split = make_kitti(tmp_path / "raw", tmp_path / "annotated")
    ds = create_eval_dataset("kitti_eigen_benchmark", tmp_path / "raw", split_file=split)   # no depth_root
    with pytest.raises(FileNotFoundError, match="proj_depth/groundtruth/image_02/0000000003.png"):
        ds.load(0)


def test_syns_patches_edges_categories_and_K(tmp_path):
    make_syns(tmp_path)
    ds = create_eval_dataset("syns_val", tmp_path)
    a, b = ds.load(0), ds.load(1)
    assert a["depth"].shape == (376, 1242) and a["edge"].dtype == bool and a["edge"][100, 620]
    assert (a["cat"], a["subcat"]) == ("Urban", "Residential") and (b["cat"], b["subcat"]) == ("Natural", "Woodland")
    K = syns_intrinsics()
    # Virtual camera from the field of view: cx / tan(FOVx / 2) = fx.
    assert K[0, 0] == pytest.approx(621 / np.tan(np.deg2rad(84.10) / 2)) and K[0, 2] == 621 and K[1, 2] == 188
    t = load_npz(export_targets(ds, tmp_path / "t.npz", progress=False))
    assert t["edge"].shape == (2, 376, 1242) and "shape" not in t
    assert t["cat"].tolist() == ["Urban", "Natural"] and t["subcat"].tolist() == ["Residential", "Woodland"]


def test_sintel_dpt_and_cam(tmp_path):
    split = make_sintel(tmp_path)
    ds = create_eval_dataset("sintel", tmp_path, split_file=split)
    item = ds.load(1)
    assert item["depth"].shape == (20, 48)
    assert item["depth"][0, 0] == pytest.approx(2.0) and item["depth"][-1, -1] == pytest.approx(100.0)
    assert item["K"][0, 0] == 1120.0 and item["K"][1, 2] == 217.5
    bad = tmp_path / "training" / "depth" / "alley_1" / "frame_0001.dpt"
    bad.write_bytes(np.array([1.0], np.float32).tobytes() + bad.read_bytes()[4:])
    with pytest.raises(ValueError, match="frame_0001.dpt.*not a Sintel file"):
        ds.load(0)


def test_diode_mask_csv_order_and_scan_fallback(tmp_path):
    make_diode(tmp_path)
    ds = create_eval_dataset("diode_indoors", tmp_path)
    first = ds.load(0)          # the csv lists scene_00020 first
    assert "scene_00020" in first["name"]
    assert (first["depth"][:, :4] == 0).all() and first["depth"][0, 5] == pytest.approx(3.3)
    assert first["K"][0, 0] == pytest.approx(886.81 * 32 / 1024)
    (tmp_path / "data_list" / "val_indoors.csv").unlink()
    assert "scene_00019" in create_eval_dataset("diode_indoors", tmp_path).load(0)["name"]   # sorted listing
    with pytest.raises(DatasetNotFound, match="val/outdoor"):
        create_eval_dataset("diode_outdoor", tmp_path)


def test_nyud_labeled_mat_and_official_test_indices(tmp_path):
    imgs, depths = make_nyud(tmp_path, n=4, test=(3, 1))
    ds = create_eval_dataset("nyud", tmp_path, protocol="corrected")
    assert ds.items == [3, 1]                       # 1-based MATLAB indices as listed
    item = ds.load(0)
    assert np.array_equal(item["image"], imgs[2]) and np.allclose(item["depth"], depths[2])
    assert item["K"][0, 0] == pytest.approx(518.8579) and item["name"] == "0003"
    # protocol=official: each listed frame's predecessor; frame 1 wraps to the last frame.
    off = create_eval_dataset("nyud", tmp_path, protocol="official")
    assert [off.item_name(i) for i in range(2)] == ["0002", "0004"]
    assert np.array_equal(off.load(0)["image"], imgs[1]) and np.allclose(off.load(1)["depth"], depths[3])


def test_tum_depth_scale_and_freiburg_K(tmp_path):
    split = make_tum(tmp_path)
    ds = create_eval_dataset("tum", tmp_path, split_file=split)
    item = ds.load(1)
    assert item["depth"][5, 5] == pytest.approx(2.5) and (item["depth"][0] == 0).all()
    assert item["K"][0, 0] == pytest.approx(535.4)          # freiburg3


def test_ddad_lidar_projected_through_poses(tmp_path):
    pts_cam, K = make_ddad(tmp_path)
    ds = create_eval_dataset("ddad", tmp_path, protocol="corrected", max_items=2)
    assert len(ds) == 2
    item = ds.load(0)
    d = item["depth"]
    assert item["K"][0, 0] == 20.0 and item["K"][1, 2] == pytest.approx(14.2)
    # (0, 0, 10) -> pixel (u=19, v=14); (1, .5, 5) and (2, 1, 10) share (23, 16): the nearer wins;
    # (1, .5, 9) -> (21, 15); the point behind the camera is dropped.
    assert d[14, 19] == pytest.approx(10.0, abs=1e-5) and d[16, 23] == pytest.approx(5.0, abs=1e-5)
    assert d[15, 21] == pytest.approx(9.0, abs=1e-5)
    assert (d > 0).sum() == 3
    # Without per-datum poses the calibration extrinsics (same vehicle frame) give the same map.
    import json

    scene = tmp_path / "ddad_train_val" / "000150" / "scene_5c5616b2.json"
    doc = json.loads(scene.read_text())
    lidar_pose = next(x for x in doc["data"] if x["id"]["name"] == "LIDAR")["datum"]["point_cloud"]["pose"]
    for x in doc["data"]:
        x["datum"][next(iter(x["datum"]))].pop("pose")
    scene.write_text(json.dumps(doc))
    calib = tmp_path / "ddad_train_val" / "000150" / "calibration" / "c0ffee.json"
    c = json.loads(calib.read_text())
    c["extrinsics"] = [{"translation": {"x": 0.0}, "rotation": {"qw": 1.0}}, lidar_pose]
    calib.write_text(json.dumps(c))
    assert np.array_equal(create_eval_dataset("ddad", tmp_path, protocol="corrected", max_items=1).load(0)["depth"], d)


def test_ddad_official_projection_truncates_and_last_point_wins(tmp_path):
    make_ddad(tmp_path)
    d = create_eval_dataset("ddad", tmp_path, protocol="official", max_items=1).load(0)["depth"]
    # (0, 0, 10) -> u = 19.2, v = 14.2 -> (14, 19) either way; (1, .5, 5) and (2, 1, 10) -> u 23.2, v
    # 16.4 (cy 14.2 + 22 * 0.1): truncated to (16, 23) and the later point (10 m) wins;
    # (1, .5, 9) -> u 21.42, v 15.42 -> (15, 21).
    assert d[14, 19] == pytest.approx(10.0, abs=1e-5) and d[16, 23] == pytest.approx(10.0, abs=1e-5)
    assert d[15, 21] == pytest.approx(9.0, abs=1e-5) and (d > 0).sum() == 3


def test_mannequin_test_with_colmap_depth(tmp_path):
    from test_mix_kitti import make_mannequin

    split = make_mannequin(tmp_path, mode="test")
    ds = create_eval_dataset("mc", tmp_path, protocol="corrected", split_file=split)
    item = ds.load(0)
    assert item["depth"].shape == (36, 64) and item["depth"][0, 0] == pytest.approx(4.0)
    assert item["K"][0, 0] == pytest.approx(52.0)
    assert ds.item_name(0) == item["name"]
    # protocol=official: K rescaled from a fixed 1080x1920 frame to the 36x64 depth grid.
    off = create_eval_dataset("mc", tmp_path, protocol="official", split_file=split).load(0)
    raw = ds.ds.load_eval(0)["K"]
    assert off["K"][0, 0] == pytest.approx(raw[0, 0] * 64 / 1920) and off["K"][1, 2] == pytest.approx(raw[1, 2] * 36 / 1080)


@pytest.mark.parametrize("name, folder", [("kitti_eigen_zhou", "raw synced layout"), ("syns_val", "syns_patches.zip"),
                                          ("ddad", "DDAD.tar"), ("sintel", "MPI-Sintel"), ("diode_indoors", "val.tar.gz"),
                                          ("nyud", "nyu_depth_v2_labeled.mat"), ("tum", "cvg.cit.tum.de"),
                                          ("mc", "mannequinchallenge")])
def test_missing_dataset_names_folder_and_source(tmp_path, name, folder):
    with pytest.raises(DatasetNotFound) as e:
        create_eval_dataset(name, tmp_path / "nowhere")
    assert str(tmp_path / "nowhere") in str(e.value) and folder in str(e.value)


def test_unknown_dataset_lists_available():
    with pytest.raises(KeyError, match="syns_val"):
        create_eval_dataset("syns_vall", "/tmp")


def test_malformed_files_are_named(tmp_path):
    split = make_sintel(tmp_path)
    write_dpt(tmp_path / "training" / "depth" / "alley_1" / "frame_0002.dpt", np.ones((3, 3)))
    ds = create_eval_dataset("sintel", tmp_path, split_file=split)
    with pytest.raises(ValueError, match="alley_1/frame_0002.*depth \\(3, 3\\) vs image \\(20, 48\\)"):
        ds.load(1)
    (tmp_path / "bad_split.txt").write_text("alley_1\n")
    with pytest.raises(ValueError, match="bad_split.txt:1"):
        create_eval_dataset("sintel", tmp_path, split_file=tmp_path / "bad_split.txt")


def test_targets_are_memory_mapped_when_stored(tmp_path):
    from kbr.eval.pipeline import load_npz as cli_load_npz

    depth = np.random.default_rng(0).uniform(1, 9, (3, 4, 5)).astype(np.float32)
    np.savez(tmp_path / "t.npz", depth=depth, K=np.tile(np.eye(4), (3, 1, 1)))
    np.savez_compressed(tmp_path / "c.npz", depth=depth)
    t = cli_load_npz(str(tmp_path / "t.npz"), ["depth", "K"])
    assert isinstance(t["depth"], np.memmap) and np.array_equal(t["depth"], depth)
    c = cli_load_npz(str(tmp_path / "c.npz"), ["depth"])
    assert not isinstance(c["depth"], np.memmap) and np.array_equal(c["depth"], depth)
