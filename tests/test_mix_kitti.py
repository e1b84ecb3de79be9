from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from kbr.data.kitti import KittiRawDataset
from kbr.data.mix import MixedDataset
from kbr.data.sampler import GroupedBatchSampler


def make_kitti(root: Path, drives=("2011_09_26/2011_09_26_drive_0001_sync", "2011_09_26/2011_09_26_drive_0002_sync"),
               n=6, h=40, w=128) -> Path:
    lines = []
    for d in drives:
        for cam in ("image_02", "image_03"):
            folder = root / d / cam / "data"
            folder.mkdir(parents=True)
            for f in range(n):
                cv2.imwrite(str(folder / f"{f:010d}.png"), np.full((h, w, 3), 10 * f, np.uint8))
        lines += [f"{d} {f} l" for f in range(1, n - 1)] + [f"{d} 2 r"]
    split = root / "split.txt"
    split.write_text("\n".join(lines) + "\n")
    return split


def test_kitti_loader(tmp_path):
    split = make_kitti(tmp_path)
    ds = KittiRawDataset(tmp_path, split_file=split, shape=(32, 96), randomize_supports=True)
    assert len(ds) == 2 * 4 + 2
    torch.manual_seed(0)
    s = ds[0]
    assert s["imgs"].shape == (3, 3, 32, 96)
    assert s["offsets"].tolist() == [-1, 1]              # automotive: always +-1
    # Frame f is filled with 10 f: target 1, supports 0 and 2.
    assert torch.allclose(s["imgs"][:, 0, 0, 0] * 255, torch.tensor([10.0, 0.0, 20.0]), atol=0.6)
    K = s["K"]
    # Normalised K at the 96-pixel-wide load: official rule cx = 0.5 W (rows scaled).
    assert K[0, 0] == pytest.approx(0.58 * 96, rel=1e-5) and K[1, 1] == pytest.approx(1.92 * 32, rel=1e-5)
    assert K[0, 2] == pytest.approx(0.5 * 96, rel=1e-5) and K[1, 2] == pytest.approx(0.5 * 32, rel=1e-5)
    corrected = KittiRawDataset(tmp_path, split_file=split, shape=(32, 96), convention="corrected")
    # Corrected: the image centre (W - 1) / 2 of the native 128 px, carried exactly through the resize.
    assert corrected[0]["K"][0, 2] == pytest.approx((95) / 2, rel=1e-5)
    assert ds.items[-1] == ("2011_09_26/2011_09_26_drive_0002_sync:r", "0000000002")


def test_kitti_bad_inputs(tmp_path):
    with pytest.raises(FileNotFoundError, match="raw .synced. layout|does not exist"):
        KittiRawDataset(tmp_path / "missing")
    split = make_kitti(tmp_path)
    split.write_text(split.read_text() + "2011_09_26/2011_09_26_drive_0001_sync 99 l\n")
    with pytest.raises(FileNotFoundError, match="0000000099"):
        KittiRawDataset(tmp_path, split_file=split)
    split.write_text("2011_09_26/2011_09_26_drive_0001_sync 3 x\n")
    with pytest.raises(ValueError, match="expected"):
        KittiRawDataset(tmp_path, split_file=split)


def test_shipped_kitti_splits():
    from kbr.data.kitti import SPLITS_DIR

    lines = (SPLITS_DIR / "eigen_zhou" / "test_files.txt").read_text().splitlines()
    assert len(lines) == 700 and lines[0].split()[2] in "lr"


class Fake(torch.utils.data.Dataset):
    def __init__(self, n, shape):
        self.n, self.shape = n, shape

    def __len__(self):
        return self.n

    def group(self, i):
        return self.shape

    def __getitem__(self, i):
        return {"i": i}


def test_mix_per_epoch_subsets_single_dataset_batches_ddp():
    mix = MixedDataset({"slow_tv": Fake(100, (384, 640)), "kitti": Fake(40, (192, 640))})
    groups = [mix.group(i) for i in range(len(mix))]
    sources = [mix.source(i) for i in range(len(mix))]
    kw = dict(batch_size=4, seed=7, sources=sources, samples_per_source={"slow_tv": 20, "kitti": 8})
    s = GroupedBatchSampler(groups, **kw)
    e0 = list(s)
    assert len(e0) == 5 + 2
    assert all(len({sources[i] for i in b}) == 1 for b in e0)
    assert Counter(sources[i] for b in e0 for i in b) == {"slow_tv": 20, "kitti": 8}
    s.set_epoch(1)
    e1 = list(s)
    assert {i for b in e1 for i in b} != {i for b in e0 for i in b}   # a fresh subset each epoch
    s.set_epoch(0)
    assert list(s) == e0                                             # reproducible from the seed
    # Over many epochs the whole of the large dataset is seen.
    seen = set()
    for ep in range(30):
        s.set_epoch(ep)
        seen |= {i for b in s for i in b if sources[i] == "slow_tv"}
    assert len(seen) == 100
    r = [list(GroupedBatchSampler(groups, rank=k, world_size=2, **kw)) for k in (0, 1)]
    assert len(r[0]) == len(r[1]) == 3
    assert not {tuple(b) for b in r[0]} & {tuple(b) for b in r[1]}
    with pytest.raises(KeyError, match="unknown datasets"):
        GroupedBatchSampler(groups, batch_size=4, sources=sources, samples_per_source={"mc": 3})
    assert mix[45]["index"] == 45 and mix.locate(105) == (1, 5)


def make_mannequin(root: Path, seqs=("aaa", "bbb"), n=8, h=36, w=64, offset=3, mode="train") -> Path:
    lines = []
    for k, seq in enumerate(seqs):
        d = root / mode / seq
        d.mkdir(parents=True)
        calib = [f"{n} {offset}"]
        for i in range(n):
            cv2.imwrite(str(d / f"{offset + i:05d}.jpg"), np.full((h, w, 3), 20 * i, np.uint8))
            np.save(d / f"{offset + i:05d}.npy", np.full((h, w), 2.0 + i, np.float32))
            calib += [f"0 {h} 0 {w}", f"{50 + i} {51 + i} {w / 2} {h / 2 + k}", "1 0 0", "0 1 0", "0 0 1", f"0 0 {0.1 * i}"]
        (d / "calibration.txt").write_text("\n".join(calib) + "\n")
        lines += [f"{seq} {offset + i:05d}" for i in range(2, n - 2)]
    (root / "split.txt").write_text("\n".join(lines) + "\n")
    return root / "split.txt"


def test_mannequin_loader(tmp_path):
    from kbr.data.mannequin import MannequinDataset, read_calibration

    split = make_mannequin(tmp_path)
    ds = MannequinDataset(tmp_path, mode="train", split_file=split, shape=(36, 64))
    assert len(ds) == 8
    torch.manual_seed(1)
    ks = set()
    for i in range(len(ds)):
        s = ds[i]
        ks.add(int(s["offsets"][1]))
        seq, stem = ds.items[s["index"]]
        i_frame = int(stem) - 3
        assert s["K"][0, 0] == pytest.approx(50 + i_frame)          # per-frame intrinsics
    assert ks <= {1, 2, 3, 4, 5} and len(ks) > 1
    item = ds.load_eval(0)
    assert item["depth"][0, 0] == pytest.approx(2.0 + 2)
    calib = read_calibration(tmp_path / "train" / "bbb" / "calibration.txt")
    assert calib["00003"]["K"][1, 2] == pytest.approx(36 / 2 + 1) and calib["00010"]["T"][2, 3] == pytest.approx(0.7)


def test_mannequin_bad_calibration_is_a_logged_redraw(tmp_path):
    from kbr.data.mannequin import MannequinDataset, read_calibration

    split = make_mannequin(tmp_path)
    cal = tmp_path / "train" / "aaa" / "calibration.txt"
    cal.write_text("\n".join(cal.read_text().splitlines()[:20]) + "\n")     # too few lines
    with pytest.raises(ValueError, match="expected 1 \\+ 6 x 8"):
        read_calibration(cal)
    ds = MannequinDataset(tmp_path, mode="train", split_file=split, shape=(36, 64))
    torch.manual_seed(0)
    s = ds[0]                                   # 'aaa' is unusable: the sample comes from 'bbb'
    assert ds.items[s["index"]][0] == "bbb" and s["redraws"] >= 1
    with pytest.raises(FileNotFoundError, match="does not exist"):
        MannequinDataset(tmp_path / "nope")


def test_reduced_jpeg_decode_matches_full_decode(tmp_path, monkeypatch):
    from kbr.data.mannequin import MannequinDataset

    split = make_mannequin(tmp_path, h=144, w=256)
    # Replace the flat frames by textured ones so the comparison means something.
    rng = np.random.default_rng(0)
    tex = cv2.resize((rng.random((18, 32, 3)) * 255).astype(np.uint8), (256, 144), interpolation=cv2.INTER_CUBIC)
    for p in tmp_path.rglob("*.jpg"):
        cv2.imwrite(str(p), tex, [cv2.IMWRITE_JPEG_QUALITY, 98])
    # The official recipe always decodes fully; the corrected one reduces in the DCT domain.
    assert MannequinDataset(tmp_path, mode="train", split_file=split, shape=(36, 64)).decode_reduction("aaa", (36, 64)) == 1
    ds = MannequinDataset(tmp_path, mode="train", split_file=split, shape=(36, 64), randomize_supports=False,
                          convention="corrected")
    assert ds.decode_reduction("aaa", (36, 64)) == 4
    fast = ds.load(0, np.random.default_rng(0))
    monkeypatch.setattr(MannequinDataset, "decode_reduction", lambda self, seq, shape: 1)
    full = ds.load(0, np.random.default_rng(0))
    assert torch.allclose(fast["K"], full["K"])
    # DCT-domain reduction vs a full decode + PIL bilinear downscale: close, not equal.
    assert (fast["imgs"] - full["imgs"]).abs().mean() < 0.03


def test_kbr_mix_trains_on_all_three_loaders(tiny_synthetic, tmp_path, monkeypatch, caplog):
    """data=kbr_mix end to end on tiny fixtures: SlowTV layout (the embedded data), Mannequin, KITTI."""
    from conftest import tiny_overrides
    from kbr.train import run
    from kbr.config import compose_config
    from kbr.module import KBRModule

    kitti_split = make_kitti(tmp_path / "kitti", n=8)
    mc_split = make_mannequin(tmp_path / "mc", n=10, h=72, w=128)
    (tmp_path / "mc" / "val").symlink_to(tmp_path / "mc" / "train")
    keep = [o for o in tiny_overrides(tiny_synthetic, tmp_path / "run") if o.split("=")[0] in
            ("model.depth_net.encoder", "model.pose_net.encoder", "model.pose_net.hidden", "logger",
             "callbacks.progress", "hydra.run.dir")]
    d = "data.dataset.datasets"
    over = keep + [
        f"{d}.slow_tv.root={tiny_synthetic}", f"{d}.slow_tv.shape=[64,96]",
        f"{d}.mannequin.root={tmp_path / 'mc'}", f"+{d}.mannequin.split_file={mc_split}", f"{d}.mannequin.shape=[64,96]",
        f"{d}.kitti.root={tmp_path / 'kitti'}", f"+{d}.kitti.split_file={kitti_split}", f"{d}.kitti.shape=[32,96]",
        "data=kbr_mix", "data.samples_per_epoch={slow_tv: 4, mannequin: 4, kitti: 4}", "data.batch_size=2",
        "data.num_workers=0", "data.val_mode=null", "trainer.max_epochs=1", "trainer.limit_val_batches=0",
        f"paths.data_dir={tmp_path / 'data'}"]
    over = [o for o in over if not o.startswith("data=")]
    cfg = compose_config(["data=kbr_mix", *over], tmp_path / "run")
    seen = []
    orig = KBRModule.forward_losses

    def spy(self, batch):
        seen.append(tuple(batch["imgs"].shape[-2:]))
        return orig(self, batch)

    monkeypatch.setattr(KBRModule, "forward_losses", spy)
    results = run(cfg)
    assert len(seen) == 6                    # 12 samples per epoch in batches of 2
    # The zero-shot test sets (kitti_eigen_zhou, mc, syns_val) are not on disk: reported, skipped.
    assert results == {}
    for name in ("kitti_eigen_zhou", "mc", "syns_val"):
        assert f"zero-shot evaluation on {name} skipped" in caplog.text
    assert str(tmp_path / "data" / "syns_patches") in caplog.text
    ckpt = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 6
