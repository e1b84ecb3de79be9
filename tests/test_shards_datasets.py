"""Mannequin Challenge and KITTI shards (kbr-prepare shards mannequin|kitti, kbr.data.shard_datasets):
written, resumed, verified, read into exactly the file loaders' batches (alone and in data=kbr_mix);
wrong roots and folders are one clear line."""
import json
import pickle
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from kbr.augment import AspectRatioAug, PhotometricAug
from kbr.cli.prepare import main as prepare_main
from kbr.data.kitti import KittiRawDataset
from kbr.data.mannequin import MannequinDataset, read_calibration
from kbr.data.shard_datasets import (KittiShardDataset, MannequinShardDataset, kitti_dataset,
                                     mannequin_dataset)
from kbr.data.shards import SlowTVShardDataset, load_index
from test_mix_kitti import make_kitti, make_mannequin
from test_shards import batches   # the file-vs-shard comparison's loader, seeded alike

CHUNK_MB = "0.02"   # 20 kB: several chunks per sequence
DRIVES = ("2011_09_26/2011_09_26_drive_0001_sync", "2011_09_26/2011_09_26_drive_0002_sync")


def texture(files, seed: int) -> None:
    """Each frame its own smooth random texture, so that a wrong frame, flip or crop shows in the batch."""
    rng = np.random.default_rng(seed)
    for f in sorted(files):
        h, w = cv2.imread(str(f)).shape[:2]
        small = rng.uniform(0, 255, (max(2, h // 6), max(2, w // 6), 3)).astype(np.float32)
        cv2.imwrite(str(f), np.clip(cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC), 0, 255).astype(np.uint8))


def make_mc_tree(root: Path) -> Path:
    """train/{aaa,bbb,ccc} and val/{aaa,vvv} (one name in both modes); bbb's calibration covers only its first
    6 frames, ccc's is malformed: the file loader redraws their items. Returns the split folder."""
    splits = root / "splits_src"
    splits.mkdir(parents=True)
    make_mannequin(root, seqs=("aaa", "vvv"), n=9, h=72, w=128, mode="val")
    (root / "split.txt").replace(splits / "val_files.txt")
    make_mannequin(root, seqs=("aaa", "bbb", "ccc"), n=10, h=72, w=128)
    (root / "split.txt").replace(splits / "train_files.txt")
    bbb = root / "train" / "bbb" / "calibration.txt"
    rows = bbb.read_text().splitlines()
    bbb.write_text("\n".join(["6 3", *rows[1:1 + 6 * 6]]) + "\n")
    ccc = root / "train" / "ccc" / "calibration.txt"
    ccc.write_text("\n".join(ccc.read_text().splitlines()[:20]) + "\n")
    texture(root.rglob("*.jpg"), 0)
    return splits


def make_kitti_tree(root: Path) -> Path:
    """Drives 0001 and 0002 named by the split (both cameras), 0003 on disk but named by none."""
    make_kitti(root, drives=("2011_09_26/2011_09_26_drive_0003_sync",), n=4)
    splits = root / "splits_src" / "tiny"
    splits.mkdir(parents=True)
    lines = make_kitti(root, drives=DRIVES, n=8).read_text()
    (splits / "train_files.txt").write_text(lines)
    (splits / "val_files.txt").write_text(f"{DRIVES[0]} 3 r\n{DRIVES[1]} 5 l\n")
    texture(root.rglob("*.png"), 1)
    return splits


def write(kind, root, out, *extra) -> int:
    return prepare_main(["shards", kind, "--root", str(root), "--out", str(out), "--chunk-mb", CHUNK_MB, *extra])


@pytest.fixture(scope="module")
def trees(tmp_path_factory, tiny_synthetic):
    base = tmp_path_factory.mktemp("shard_datasets")
    mc_splits, kitti_splits = make_mc_tree(base / "mc"), make_kitti_tree(base / "kitti")
    shards = base / "shards"   # the parent folder data.shards_root names: slowtv/, mannequin/, kitti/
    assert write("mannequin", base / "mc", shards / "mannequin", "--splits", str(mc_splits)) == 0
    assert write("kitti", base / "kitti", shards / "kitti", "--splits", str(kitti_splits)) == 0
    assert write("slowtv", tiny_synthetic, shards / "slowtv") == 0
    return dict(base=base, mc=base / "mc", mc_splits=mc_splits, kitti=base / "kitti", kitti_splits=kitti_splits,
                shards=shards, slowtv=tiny_synthetic)


def chunk_bytes(out) -> dict:
    return {p.name: p.read_bytes() for p in sorted(out.glob("chunk-*.bin"))}


def test_mannequin_shards_hold_every_frame_and_per_frame_K(trees, tmp_path, capsys):
    out, root = tmp_path / "mc", trees["mc"]
    assert write("mannequin", root, out, "--splits", str(trees["mc_splits"])) == 0
    line = capsys.readouterr().out
    files = sorted(root.glob("*/*/*.jpg"))
    idx, lit = load_index(out), json.loads((out / "index.json").read_text())
    # Every frame of every train/val sequence, also those no split line names (supports reach +-5).
    assert f"{len(files)} frames" in line and "5 sequences: 5 written, 0 resumed" in line and "verified" in line
    assert len(idx["stems"]) == len(files) == sum(c["chunk_size"] for c in lit["chunks"]) == 2 * 9 + 3 * 10
    assert list(idx["seqs"]) == ["train/aaa", "train/bbb", "train/ccc", "val/aaa", "val/vvv"]
    assert str(idx["kind"]) == "mannequin" and list(idx["widths"]) == [5] * 5 and set(idx["exts"]) == {".jpg"}
    assert idx["shapes"].tolist() == [[72, 128]] * 5
    blob = b"".join(chunk_bytes(out)[c["filename"]] for c in lit["chunks"])
    order = sorted(files, key=lambda f: (f.parent.parent.name, f.parent.name, int(f.stem)))
    pos = [blob.find(f.read_bytes()) for f in order]
    assert min(pos) >= 0 and pos == sorted(pos)   # the files' own bytes, in sequence then frame order
    # K per frame as read_calibration gives it; NaN without an entry; a malformed file's error kept.
    calib = read_calibration(root / "train" / "aaa" / "calibration.txt")
    K = calib["00007"]["K"]
    assert idx["frame_K"][4].tolist() == [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    assert np.isnan(idx["frame_K"][10 + 6:20]).all() and np.isfinite(idx["frame_K"][10:16]).all()
    assert "malformed Mannequin calibration" in str(idx["calib_error"][2]) and not str(idx["calib_error"][0])
    for mode in ("train", "val"):
        assert (out / "splits" / f"{mode}_files.txt").read_text() == \
            (trees["mc_splits"] / f"{mode}_files.txt").read_text()
    before = chunk_bytes(out)
    (out / "groups" / "3.index.json").unlink()   # interrupted in group 3: only it is written again
    assert write("mannequin", root, out, "--splits", str(trees["mc_splits"])) == 0
    assert "1 written, 4 resumed" in capsys.readouterr().out and chunk_bytes(out) == before
    # A sequence gone from the tree: the groups after it now hold other sequences and are written again.
    shutil.copytree(root, tmp_path / "mc2", symlinks=True)
    shutil.rmtree(tmp_path / "mc2" / "train" / "bbb")
    splits = tmp_path / "mc2" / "splits_src"
    train = splits / "train_files.txt"
    train.write_text("".join(ln for ln in train.read_text().splitlines(True) if not ln.startswith("bbb ")))
    assert write("mannequin", tmp_path / "mc2", out, "--splits", str(splits)) == 0
    assert "1 written, 3 resumed" not in (line := capsys.readouterr().out) and "3 written, 1 resumed" in line
    assert list(load_index(out)["seqs"]) == ["train/aaa", "train/ccc", "val/aaa", "val/vvv"]
    assert not [*out.glob("chunk-4-*.bin"), *(out / "groups").glob("4.*")]   # the fifth group's leftovers


def test_kitti_shards_hold_the_named_camera_folders(trees, capsys):
    out, root = trees["shards"] / "kitti", trees["kitti"]
    idx = load_index(out)
    assert str(idx["kind"]) == "kitti"
    assert list(idx["seqs"]) == [f"{d}:{s}" for d in DRIVES for s in "lr"]   # drive 0003: named by no split
    assert len(idx["stems"]) == 4 * 8 and list(idx["widths"]) == [10] * 4 and set(idx["exts"]) == {".png"}
    assert idx["shapes"].tolist() == [[40, 128]] * 4 and np.isnan(idx["K"]).all()   # K: from the shape
    assert (out / "splits" / "tiny" / "train_files.txt").read_text() == \
        (trees["kitti_splits"] / "train_files.txt").read_text()
    before = chunk_bytes(out)
    assert write("kitti", root, out, "--splits", str(trees["kitti_splits"])) == 0
    assert "0 written, 4 resumed" in capsys.readouterr().out and chunk_bytes(out) == before


def datasets(kind, trees, mode, ar, shape):
    kw = dict(shape=shape, augment=PhotometricAug(p_flip=0.5, p_jitter=0.5, jitter_after_ar_aug=True),
              convention="corrected", mode=mode)   # corrected: the JPEG DCT-domain reduction is on
    if kind == "mannequin":
        files = MannequinDataset(trees["mc"], split_file=trees["mc_splits"] / f"{mode}_files.txt", **kw)
        shard = MannequinShardDataset(trees["shards"] / "mannequin", **kw)
    else:
        files = KittiRawDataset(trees["kitti"], split_file=trees["kitti_splits"] / f"{mode}_files.txt", **kw)
        shard = KittiShardDataset(trees["shards"] / "kitti", split="tiny", **kw)
    for ds in (files, shard):
        ds.ar_aug = AspectRatioAug(ref_shape=(32, 64), p=1.0) if ar else None
    return files, shard


@pytest.mark.parametrize("kind,shape", [("mannequin", (36, 64)), ("kitti", (32, 96))])
@pytest.mark.parametrize("ar", [False, True])
def test_shards_give_the_file_loaders_batches(trees, kind, shape, ar):
    files, shard = datasets(kind, trees, "train", ar, shape)
    assert list(shard.items) == files.items
    pickle.loads(pickle.dumps(shard))   # what a DataLoader worker receives
    if kind == "mannequin":
        assert files.decode_reduction("aaa", shape) == shard.decode_reduction("aaa", shape) == 2
    n = redraws = 0
    for a, b in zip(batches(files, ar), batches(shard, ar), strict=True):
        for k in ("imgs", "imgs_aug", "K", "offsets", "index", "redraws"):
            assert torch.equal(a[k], b[k]), k
        n, redraws = n + 1, redraws + int(a["redraws"].sum())
    assert n >= 6
    assert (redraws > 0) == (kind == "mannequin")   # bbb's uncalibrated and ccc's frames: redrawn alike
    # Validation items read their own mode's frames (val/aaa, not train/aaa).
    files, shard = datasets(kind, trees, "val", False, shape)
    assert list(shard.items) == files.items
    for i in range(len(files)):
        a, b = files[(i, 11 + i, None)], shard[(i, 11 + i, None)]
        assert a["index"] == b["index"] and all(torch.equal(a[k], b[k]) for k in ("imgs", "K", "offsets"))


def mix_datamodule(trees, tmp_path, shards: bool):
    from hydra.utils import instantiate

    from kbr.config import compose_config

    d = "data.dataset.datasets"
    over = [f"paths.data_dir={tmp_path / 'data'}", "method.ar_aug=true", "recipe=corrected",
            f"{d}.slow_tv.root={trees['slowtv']}", f"{d}.slow_tv.shape=[64,96]",
            f"{d}.mannequin.root={trees['mc']}", f"{d}.mannequin.shape=[72,128]",
            f"{d}.kitti.root={trees['kitti']}", f"{d}.kitti.shape=[40,128]",
            "data.samples_per_epoch={slow_tv: 4, mannequin: 4, kitti: 4}", "data.batch_size=2",
            "data.ref_shape=[32,64]",
            "data.num_workers=0", "data.val_mode=val"]
    if shards:   # the shards' own copies of the split files
        over += ["data.format=shards", f"data.shards_root={trees['shards']}", f"{d}.kitti.split=tiny"]
    else:
        over += [f"+{d}.mannequin.split_file={trees['mc_splits'] / 'train_files.txt'}",
                 f"+{d}.kitti.split_file={trees['kitti_splits'] / 'train_files.txt'}", "data.val_mode=null"]
    cfg = compose_config(["data=kbr_mix", *over], tmp_path / "run")
    dm = instantiate(cfg.data, _partial_=True)(ar_aug=instantiate(cfg.aug.aspect_ratio))
    dm.setup("fit")
    return dm


def test_kbr_mix_from_shards_gives_the_files_batches(trees, tmp_path):
    """data=kbr_mix data.format=shards data.shards_root=DIR: the three datasets' shards, the files' batches
    (the per-epoch mix, one dataset per batch in turn, supports per category, flips, jitter, AR-Aug)."""
    from kbr.data.shards import SlowTVShardDataset

    files, shards = mix_datamodule(trees, tmp_path, False), mix_datamodule(trees, tmp_path, True)
    kinds = [KittiShardDataset, MannequinShardDataset, SlowTVShardDataset]
    assert [type(d) for d in shards.train_set.datasets] == [type(d) for d in shards.val_set.datasets] == kinds
    la, lb = files.train_dataloader(), shards.train_dataloader()
    sizes = set()
    for epoch in range(2):
        la.batch_sampler.set_epoch(epoch)
        lb.batch_sampler.set_epoch(epoch)
        n = 0
        for a, b in zip(la, lb, strict=True):
            for k in ("imgs", "imgs_aug", "K", "offsets", "index", "redraws"):
                assert torch.equal(a[k], b[k]), (epoch, n, k)
            sizes.add(tuple(a["imgs"].shape[-2:]))
            n += 1
        assert n == 6
    assert len(sizes) > 1   # AR-Aug crops: batches of several shapes


def test_factories_pick_files_or_shards(trees):
    mc, kt = trees["shards"] / "mannequin", trees["shards"] / "kitti"
    split = trees["mc_splits"] / "train_files.txt"
    assert type(mannequin_dataset(trees["mc"], split_file=split)) is MannequinDataset
    assert type(mannequin_dataset(trees["mc"], format="shards", shards_root=mc)) is MannequinShardDataset
    # Ground truth is not in the shards: the test split always reads the file tree.
    test = kitti_dataset(trees["kitti"], format="shards", shards_root=kt, mode="test",
                         split_file=trees["kitti_splits"] / "val_files.txt")
    assert type(test) is KittiRawDataset
    with pytest.raises(FileNotFoundError, match="mc/test' does not exist"):   # the file tree's own error
        mannequin_dataset(trees["mc"], format="shards", shards_root=mc, mode="test")
    assert type(kitti_dataset(trees["kitti"], format="shards", shards_root=kt, split="tiny")) is KittiShardDataset
    with pytest.raises(ValueError, match="data.format must be 'files' or 'shards', got 'tar'"):
        kitti_dataset(trees["kitti"], format="tar")
    with pytest.raises(ValueError, match="needs the KITTI shards_root"):
        kitti_dataset(trees["kitti"], format="shards")
    with pytest.raises(NotImplementedError, match="ground truth is not in the shards"):
        MannequinShardDataset(mc).load_eval(0)


def test_wrong_shard_folders_are_clear_errors(trees, tmp_path):
    with pytest.raises(ValueError, match="holds kitti shards, not mannequin"):
        MannequinShardDataset(trees["shards"] / "kitti")
    with pytest.raises(ValueError, match="holds slowtv shards, not kitti"):
        KittiShardDataset(trees["shards"] / "slowtv")
    with pytest.raises(ValueError, match="holds mannequin shards, not slowtv"):
        SlowTVShardDataset(trees["shards"] / "mannequin")
    with pytest.raises(FileNotFoundError, match="does not exist: write it with kbr-prepare shards"):
        MannequinShardDataset(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match=r"missing KITTI split file .*eigen_benchmark.*\['tiny'\]"):
        KittiShardDataset(trees["shards"] / "kitti")   # the shards hold split 'tiny' only
    bad = tmp_path / "bad_split.txt"
    bad.write_text(f"{DRIVES[0]} 3 l\n{DRIVES[0]} 7 x\n")
    with pytest.raises(ValueError, match="bad_split.txt:2: expected"):
        KittiShardDataset(trees["shards"] / "kitti", split_file=bad)
    bad.write_text(f"{DRIVES[0]} 3 l\n2011_09_26/2011_09_26_drive_0003_sync 2 l\n")
    with pytest.raises(FileNotFoundError, match="names 1 frames absent from the shards"):
        KittiShardDataset(trees["shards"] / "kitti", split_file=bad)


def test_bad_input_is_one_line(trees, tmp_path, capsys):
    missing = tmp_path / "splits_missing"
    shutil.copytree(trees["mc_splits"], missing)
    with open(missing / "train_files.txt", "a") as f:
        f.write("aaa 00077\n")
    cases = [
        (["mannequin", "--root", str(trees["slowtv"])], "is not a Mannequin Challenge root (no train/ folder)"),
        (["kitti", "--root", str(trees["mc"])], "is not a KITTI raw (synced) root: none of the"),
        (["kitti", "--root", str(trees["kitti"]), "--split", "nope"], "no shipped KITTI split 'nope'"),
        (["slowtv", "--root", str(trees["slowtv"]), "--splits", str(missing)], "a SlowTV root holds its own splits/"),
        (["mannequin", "--root", str(trees["mc"]), "--split", "x"], "--split is for kitti"),
        (["mannequin", "--root", str(trees["mc"]), "--splits", str(missing)], "names 1 frames absent from"),
        (["mannequin", "--root", str(tmp_path / "nope")], "does not exist"),
        (["kitti", "--root", str(trees["kitti"]), "--split", "eigen_zhou", "--splits", str(trees["kitti_splits"])],
         "not both"),
    ]
    for i, (args, msg) in enumerate(cases):
        assert prepare_main(["shards", *args, "--out", str(tmp_path / f"o{i}")]) == 2, args
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and msg in err, err
    # The shipped split on a tree that lacks most of its drives: named, not a traceback.
    assert prepare_main(["shards", "kitti", "--root", str(trees["kitti"]), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "camera folders split 'eigen_benchmark' names" in err, err


def test_a_url_reads_through_the_chunk_cache(trees, tmp_path):
    """shards_root as a URL (here file://): the index, the split files and the chunks come through the
    node-local cache (kbr.data.shard_store), and the items are the folder's."""
    folder = trees["shards"] / "mannequin"
    local = MannequinShardDataset(folder, shape=(36, 64))
    remote = MannequinShardDataset(f"file://{folder}", shape=(36, 64), shard_options={"cache_dir": str(tmp_path)})
    assert list(remote.items) == list(local.items) and Path(remote.shards).is_relative_to(tmp_path)
    a, b = local[(0, 3, None)], remote[(0, 3, None)]
    assert torch.equal(a["imgs"], b["imgs"]) and torch.equal(a["K"], b["K"])
