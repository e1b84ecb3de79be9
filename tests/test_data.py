import shutil

import numpy as np
import pytest
import torch

from kbr.data.base import SlowTVDataset, read_intrinsics
from kbr.data.sampler import GroupedBatchSampler
from kbr.data.synthetic.scene import random_scene
from kbr.data.synthetic.trajectory import random_trajectory
from kbr.geometry import warp_image
from kbr.losses import photometric_loss


def test_warp_rendered_frames_with_ground_truth_reproduces_target():
    """Render two frames of a procedural scene; warping the support with GT depth, pose and K
    reproduces the target wherever the point is visible in both (low photometric error)."""
    rng = np.random.default_rng(5)
    scene = random_scene(rng, "natural", 10)
    poses = random_trajectory(rng, "natural", 6)
    h, w = 96, 160
    K = np.array([[100.0, 0, 82.0, 0], [0, 100.0, 45.0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    tgt, depth = scene.render(K, poses[0], h, w)
    sup, _ = scene.render(K, poses[3], h, w)
    T = np.linalg.inv(poses[3]) @ poses[0]            # target camera -> support camera
    f = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()
    tgt_t, sup_t = f(tgt).permute(2, 0, 1)[None], f(sup).permute(2, 0, 1)[None]
    Kt, Tt = f(K)[None], f(T)[None]
    d = f(depth)[None, None]
    sky = d == 0
    d[sky] = 1e4   # sky at infinity
    warped, valid = warp_image(sup_t, d, Kt, Tt)
    # Visibility: the warped pixel's depth in the support camera matches what the support sees.
    err = photometric_loss(warped, tgt_t)
    m = valid.bool() & ~sky
    good = err[m].median().item()
    ident = photometric_loss(sup_t, tgt_t)[m].median().item()
    assert good < 0.03, good
    assert good < 0.3 * ident, (good, ident)
    # The wrong pose (identity) must not do as well.
    wrong, _ = warp_image(sup_t, d, Kt, torch.eye(4)[None])
    assert photometric_loss(wrong, tgt_t)[m].median().item() > 2 * good


def test_dataset_items(tiny_synthetic):
    ds = SlowTVDataset(tiny_synthetic, shape=(64, 96), portrait_shape=(96, 64),
                       max_offset={"natural": 3, "driving": 1})
    torch.manual_seed(0)
    s = ds[0]
    h, w = ds.output_shape(ds.items[0][0])
    assert s["imgs"].shape == (3, 3, h, w)
    assert s["K"].shape == (4, 4) and s["K"][0, 0] > 0
    assert s["offsets"][0] == -s["offsets"][1]
    # Support offsets respect the per-category limit.
    for i in range(len(ds)):
        seq = ds.items[i][0]
        k = int(ds[i]["offsets"][1])
        assert 1 <= k <= ds.offset_limit(seq)
    test = SlowTVDataset(tiny_synthetic, mode="test", shape=None)
    item = test.load_eval(0)
    assert item["depth"].shape == item["image"].shape[:2]
    assert (item["depth"] > 0).mean() > 0.3


def test_redraw_on_unreadable_frame(tiny_synthetic, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(tiny_synthetic, root)
    ds = SlowTVDataset(root, shape=(64, 96), max_offset=1, randomize_supports=False)
    seq, stem = ds.items[2]
    ds.image_path(seq, stem).write_bytes(b"not a png")
    torch.manual_seed(0)
    s = ds[2]
    assert s["redraws"] >= 1 and s["index"] != 2


def test_clear_errors(tiny_synthetic, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        SlowTVDataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="missing split file"):
        SlowTVDataset(tmp_path / "empty")
    root = tmp_path / "copy"
    shutil.copytree(tiny_synthetic, root)
    split = root / "splits" / "all" / "train_files.txt"
    split.write_text(split.read_text() + "00000 0000099999\n")
    with pytest.raises(FileNotFoundError, match="0000099999"):
        SlowTVDataset(root)
    split.write_text("")
    with pytest.raises(ValueError, match="empty"):
        SlowTVDataset(root)
    bad = tmp_path / "K.txt"
    bad.write_text("1 2 3\n4 5\n")
    with pytest.raises(ValueError, match="K.txt"):
        read_intrinsics(bad)
    bad.write_text("1 0 0\n0 1 0\n")
    with pytest.raises(ValueError, match="expected a 4x4"):
        read_intrinsics(bad)


def test_grouped_sampler_never_mixes_and_splits_ranks():
    groups = ["a"] * 20 + ["b"] * 13
    s = GroupedBatchSampler(groups, 4, seed=1)
    batches = list(s)
    assert all(len({groups[i] for i in b}) == 1 for b in batches)
    assert len(batches) == 5 + 3
    s.set_epoch(1)
    assert list(s) != batches
    r0 = list(GroupedBatchSampler(groups, 4, seed=1, rank=0, world_size=2))
    r1 = list(GroupedBatchSampler(groups, 4, seed=1, rank=1, world_size=2))
    assert len(r0) == len(r1) == 4
    assert not set(map(tuple, r0)) & set(map(tuple, r1))


def test_synthetic_dataset_is_deterministic_and_checked(tmp_path):
    from kbr.data.synthetic import ensure_synthetic_dataset

    kw = dict(n_train_seqs=2, n_test_seqs=2, frames_per_seq=4, test_frames_per_seq=2, keep=3, every=5)
    a = ensure_synthetic_dataset(tmp_path / "a", seed=1, **kw)
    b = ensure_synthetic_dataset(tmp_path / "b", seed=1, **kw)
    fa = sorted(p.relative_to(a) for p in a.rglob("*.png"))
    assert fa == sorted(p.relative_to(b) for p in b.rglob("*.png"))
    assert all((a / p).read_bytes() == (b / p).read_bytes() for p in fa)
    # Gaps as in SlowTV: keep 3 of every 5 frames.
    stems = sorted(p.stem for p in (a / "00000").glob("*.png"))
    assert stems == ["0000000000", "0000000001", "0000000002", "0000000005"]
    with pytest.raises(ValueError, match="generated with"):
        ensure_synthetic_dataset(tmp_path / "a", seed=2, **kw)
    cats = (a / "categories.txt").read_text().split()
    assert set(cats) == {"Natural", "Driving"}


def test_prepare_converts_to_training_size_jpeg(tiny_synthetic, tmp_path):
    from kbr.cli.prepare import main as prepare_main

    out = tmp_path / "jpg"
    assert prepare_main(["slowtv", "--root", str(tiny_synthetic), "--out", str(out), "--shape", "64", "96",
                         "--workers", "1"]) == 0
    src = SlowTVDataset(tiny_synthetic, shape=(64, 96), max_offset=1, randomize_supports=False)
    dst = SlowTVDataset(out, shape=(64, 96), max_offset=1, randomize_supports=False, ext=".jpg")
    assert len(src) == len(dst)
    for i in (1, len(src) - 2):   # a middle frame of the first and of the last training sequence
        a, b = src.load(i, np.random.default_rng(0)), dst.load(i, np.random.default_rng(0))
        # Same final shape, the same K (rescaled exactly), nearly the same pixels.
        assert a["imgs"].shape == b["imgs"].shape
        assert torch.allclose(a["K"], b["K"], atol=1e-3)
        assert (a["imgs"] - b["imgs"]).abs().mean() < 0.03
    assert prepare_main(["slowtv", "--root", str(tmp_path / "none"), "--out", str(out)]) == 2


def test_jitter_after_ar_aug_matches_the_official_order(tiny_synthetic):
    """Colour jitter after AR-Aug's crop and resize (the default) and before it (the official order)
    share every draw: the clean frames and K are identical, and the jittered network input differs
    only by interpolation of a per-pixel colour map (a fraction of a grey level on average). With the
    official order the jitter is exactly kornia's transform of the loaded frames, then resized."""
    from kbr.augment import ARParams, AspectRatioAug, PhotometricAug

    def dataset(late: bool):
        ds = SlowTVDataset(tiny_synthetic, shape=(64, 96), portrait_shape=(96, 64),
                           augment=PhotometricAug(p_flip=0.5, p_jitter=1.0, jitter_after_ar_aug=late))
        ds.ar_aug = AspectRatioAug(ref_shape=(64, 96), p=1.0, crop_fraction=1.0)
        return ds

    official, ours = dataset(False), dataset(True)
    ar = ARParams(crop=(48, 80), out_shape=(64, 128))         # upsampling: the map meets interpolated pixels
    diffs, checked = [], 0
    for seed in range(8):
        key = (3 + seed % (len(ours) - 6), 100 + seed, ar)
        a, b = official[key], ours[key]
        assert torch.equal(a["imgs"], b["imgs"]) and torch.equal(a["K"], b["K"])
        assert a["imgs_aug"].shape == b["imgs_aug"].shape == (3, 3, 64, 128)
        assert not torch.equal(b["imgs_aug"], b["imgs"])
        diffs.append(float((a["imgs_aug"] - b["imgs_aug"]).abs().mean()) * 255)
        if a["redraws"]:
            continue
        # The official order by hand: jitter the loaded (flipped) frames, then crop and resize.
        checked += 1
        rng = np.random.default_rng(100 + seed)
        raw = official.load(key[0], rng, None)
        expected, _ = official.ar_aug.apply(raw["imgs_aug"], raw["K"], ar)
        assert torch.allclose(a["imgs_aug"], expected, atol=1e-6)
    assert checked >= 4 and 0 < np.mean(diffs) < 0.5, (checked, diffs)


def test_loader_counts_its_wait(tiny_synthetic):
    """The training loader adds the time each batch was waited for to ``wait_s`` (what
    ``train/data_wait_s`` logs): a slow dataset makes the wait grow with the batches."""
    import time

    from kbr.datamodule import ResumableDataLoader

    class Slow(torch.utils.data.Dataset):
        def __len__(self):
            return 6

        def __getitem__(self, i):
            time.sleep(0.05)
            return torch.zeros(1)

    loader = ResumableDataLoader(Slow(), batch_size=2, num_workers=0)
    assert [b.shape[0] for b in loader] == [2, 2, 2]
    assert loader.batches_served == 3
    assert 0.27 < loader.wait_s < 1.5, loader.wait_s


def test_validation_gets_at_most_two_workers():
    from kbr.datamodule import VideoDataModule

    assert VideoDataModule(dataset=None, num_workers=8).val_num_workers == 2
    assert VideoDataModule(dataset=None, num_workers=1).val_num_workers == 1
    assert VideoDataModule(dataset=None, num_workers=0).val_num_workers == 0
    assert VideoDataModule(dataset=None, num_workers=8, val_num_workers=1).val_num_workers == 1


def test_render_processes_start_with_one_blas_thread(monkeypatch):
    import os

    from kbr.data.synthetic.generate import BLAS_THREAD_VARS, one_blas_thread_per_process

    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    with one_blas_thread_per_process():
        assert all(os.environ[k] == "1" for k in BLAS_THREAD_VARS)
    assert os.environ["OMP_NUM_THREADS"] == "7" and "OPENBLAS_NUM_THREADS" not in os.environ
