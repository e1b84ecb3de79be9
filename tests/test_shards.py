"""LitData shards (kbr-prepare shards, kbr.data.shards): written, resumed, verified, and read into exactly
the file loader's batches; bad chunks are redrawn, bad input is one clear line."""
import json
import pickle
import shutil

import pytest
import torch

from kbr.augment import AspectRatioAug, PhotometricAug
from kbr.cli.prepare import main as prepare_main
from kbr.data.base import FrameError, SlowTVDataset
from kbr.data.sampler import GroupedBatchSampler
from kbr.data.shards import INDEX_NAME, SlowTVShardDataset, load_index

CHUNK_MB = "0.05"   # 50 kB: several chunks per sequence of the tiny dataset


def frame_files(root):
    return sorted(f for f in root.glob("*/*") if f.suffix == ".png" and f.stem.isdigit())


def write(root, out, capsys) -> str:
    assert prepare_main(["shards", "slowtv", "--root", str(root), "--out", str(out), "--chunk-mb", CHUNK_MB]) == 0
    return capsys.readouterr().out


@pytest.fixture(scope="module")
def shards(tiny_synthetic, tmp_path_factory):
    out = tmp_path_factory.mktemp("shards") / "tiny"
    assert prepare_main(["shards", "slowtv", "--root", str(tiny_synthetic), "--out", str(out), "--chunk-mb", CHUNK_MB]) == 0
    return out


def chunk_bytes(out) -> dict:
    return {p.name: p.read_bytes() for p in sorted(out.glob("chunk-*.bin"))}


def test_write_verify_resume(tiny_synthetic, tmp_path, capsys):
    out = tmp_path / "s"
    line = write(tiny_synthetic, out, capsys)
    files = frame_files(tiny_synthetic)
    idx, lit = load_index(out), json.loads((out / "index.json").read_text())
    n_seqs = len({f.parent.name for f in files})
    assert f"{len(files)} frames" in line and f"{n_seqs} written, 0 resumed" in line and "verified" in line
    assert len(idx["stems"]) == len(files) == sum(c["chunk_size"] for c in lit["chunks"])
    assert len(lit["chunks"]) > n_seqs and f"in {len(lit['chunks'])} chunks" in line
    assert lit["config"]["data_format"] == ["str", "no_header_numpy:4"]
    # The frames are the files' own bytes: the chunks hold each file verbatim, in sequence then frame order.
    blob = b"".join(chunk_bytes(out)[c["filename"]] for c in lit["chunks"])
    pos = [blob.find(f.read_bytes()) for f in sorted(files, key=lambda f: (f.parent.name, int(f.stem)))]
    assert min(pos) >= 0 and pos == sorted(pos)
    assert (out / "splits" / "all" / "train_files.txt").read_text() == \
        (tiny_synthetic / "splits" / "all" / "train_files.txt").read_text()
    assert (out / "categories.txt").read_text() == (tiny_synthetic / "categories.txt").read_text()
    before = chunk_bytes(out)

    # A second run resumes every group and leaves every chunk as it was.
    line = write(tiny_synthetic, out, capsys)
    assert f"0 written, {n_seqs} resumed" in line and chunk_bytes(out) == before

    # Interrupted in group 1: its record gone, one chunk truncated, a stray partial chunk; the rerun completes it.
    (out / "groups" / "1.index.json").unlink()
    (out / INDEX_NAME).unlink()
    victim = sorted(out.glob("chunk-1-*.bin"))[0]
    victim.write_bytes(victim.read_bytes()[:100])
    (out / "chunk-1-99.bin").write_bytes(b"partial")
    line = write(tiny_synthetic, out, capsys)
    assert f"1 written, {n_seqs - 1} resumed" in line
    assert chunk_bytes(out) == before


def dataset(kind, root, shards, ar: bool):
    kw = dict(shape=(64, 96), portrait_shape=(96, 64), max_offset={"natural": 3, "driving": 1},
              augment=PhotometricAug(p_flip=0.5, p_jitter=0.5, jitter_after_ar_aug=True), convention="corrected")
    ds = SlowTVDataset(root, **kw) if kind == "files" else SlowTVShardDataset(shards, **kw)
    ds.ar_aug = AspectRatioAug(ref_shape=(64, 96), p=1.0 if ar else 0.0) if ar else None
    return ds


def batches(ds, ar: bool, epochs=2):
    sampler = GroupedBatchSampler([ds.group(i) for i in range(len(ds))], 2, shuffle=True, drop_last=True, seed=5,
                                  item_seeds=True, ar_aug=ds.ar_aug if ar else None,
                                  shapes=[ds.item_shape(i) for i in range(len(ds))])
    loader = torch.utils.data.DataLoader(ds, batch_sampler=sampler, num_workers=1)
    for e in range(epochs):
        sampler.set_epoch(e)
        yield from loader


@pytest.mark.parametrize("ar", [False, True])
def test_shards_give_the_file_loaders_batches(tiny_synthetic, shards, ar):
    files, shard = dataset("files", tiny_synthetic, None, ar), dataset("shards", None, shards, ar)
    assert list(shard.items) == files.items and shard._K.keys() == files._K.keys()
    pickle.loads(pickle.dumps(shard))   # what a DataLoader worker receives
    n = 0
    for a, b in zip(batches(files, ar), batches(shard, ar), strict=True):
        for k in ("imgs", "imgs_aug", "K", "offsets", "index", "redraws"):
            assert torch.equal(a[k], b[k]), k
        n += 1
    assert n >= 4


def corrupted_copy(shards, tmp_path, how):
    out = tmp_path / "bad"
    shutil.copytree(shards, out)
    lit = json.loads((out / "index.json").read_text())
    name = lit["chunks"][0]["filename"]
    if how == "missing":
        (out / name).unlink()
    else:   # flip bytes in the middle of the chunk's last frame payload
        raw = bytearray((out / name).read_bytes())
        for j in range(len(raw) - 300, len(raw) - 200):
            raw[j] ^= 0xFF
        (out / name).write_bytes(bytes(raw))
    return out, lit["chunks"][0]["chunk_size"]


@pytest.mark.parametrize("how", ["missing", "corrupt"])
def test_bad_chunk_is_redrawn(shards, tmp_path, how):
    out, n_bad = corrupted_copy(shards, tmp_path, how)
    ds = SlowTVShardDataset(out, shape=(64, 96), portrait_shape=(96, 64), max_offset=1, randomize_supports=False)
    good = SlowTVShardDataset(shards, shape=(64, 96), portrait_shape=(96, 64), max_offset=1, randomize_supports=False)
    f = ds.frames
    g = 0 if how == "missing" else int(f.chunk_start[1]) - 1   # the frame that is gone or damaged
    bad = (f.seqs[0], f"{int(f.stems[g]):0{int(f.widths[0])}d}")
    with pytest.raises(FrameError, match="chunk-0-0.bin"):
        ds.read_frame(*bad)
    hit = [i for i, (q, st) in enumerate(ds.items) if q == bad[0] and abs(int(st) - int(bad[1])) <= 1]
    assert hit   # items whose target or support is that frame
    redraws = 0
    for i in hit:
        s = ds[(i, 7 + i, None)]   # never raises
        redraws += s["redraws"]
        j = int(s["index"])
        assert s["imgs"].shape == good[j]["imgs"].shape and torch.isfinite(s["imgs"]).all()
        if s["redraws"]:   # a valid item of the same batch group, none of its frames the bad one
            assert j not in hit and ds.group(j) == ds.group(i)
        else:
            assert torch.equal(s["imgs"], good[(i, 7 + i, None)]["imgs"])
    assert redraws > 0 and ds.n_redraws == redraws


def test_bad_input_is_one_line(tiny_synthetic, tmp_path, capsys):
    nosplits = tmp_path / "nosplits"
    nosplits.mkdir()
    afile = tmp_path / "afile"
    afile.write_text("x")
    cases = [(["--root", str(tmp_path / "nope"), "--out", str(tmp_path / "o1")], "does not exist"),
             (["--root", str(nosplits), "--out", str(tmp_path / "o2")], "no splits/"),
             (["--root", str(tiny_synthetic), "--out", str(afile)], "not a folder"),
             (["--root", str(tiny_synthetic), "--out", "nosuch://bucket/x", "--staging", str(tmp_path / "st")],
              "cannot open shard location 'nosuch://bucket/x'")]
    for args, msg in cases:
        assert prepare_main(["shards", "slowtv", *args]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and msg in err, err


@pytest.mark.xdist_group("test_resume_exact")
def test_sigkill_mid_epoch_then_resume_from_shards_is_bit_identical(tiny_synthetic, tmp_path):
    """SIGKILL after step 5 of a run reading shards, then the same command: the final weights equal an
    uninterrupted run's reading the files (the shards give the files' batches, bit for bit)."""
    from test_resume_exact import _command, _interrupt, _train, _weights

    shards = tmp_path / "shards"
    assert prepare_main(["shards", "slowtv", "--root", str(tiny_synthetic), "--out", str(shards)]) == 0
    _train(_command(tiny_synthetic, tmp_path / "files"))
    cmd = _command(tiny_synthetic, tmp_path / "from_shards", ["data.format=shards", f"data.shards_root={shards}"])
    _interrupt(cmd, "k5")
    assert _weights(tmp_path / "from_shards")[0] == 4
    p = _train(cmd)
    assert "Resuming from" in p.stderr + p.stdout
    (step, got), (ref_step, ref) = _weights(tmp_path / "from_shards"), _weights(tmp_path / "files")
    assert step == ref_step == 12
    assert all(torch.equal(got[k], ref[k]) for k in ref)


def test_frame_items_are_the_split_lines():
    from kbr.data.shards import FrameItems

    items = FrameItems()
    lines = [("00003", "0000000007"), ("00003", "0000000008"), ("a_seq", "12"), ("00003", "0000000009")]
    for seq, stem in lines:
        items.append(seq, stem)
    assert list(items) == lines and len(items) == 4 and items[2] == ("a_seq", "12")
    assert items[1:3] == lines[1:3] and items.names == ["00003", "a_seq"]
    assert len(pickle.dumps(items)) < 400
    with pytest.raises(ValueError, match="not a frame number"):
        items.append("00003", "frame7")


def test_unknown_intrinsics_stay_unknown_in_the_shards(tiny_synthetic, tmp_path, capsys):
    """A sequence built with --intrinsics learned (the intrinsics_unknown marker, no intrinsics.txt) is
    written with NaN K, so a run from the shards refuses fixed K exactly as one from the files."""
    from kbr.data.intrinsics import UNKNOWN_MARKER

    root = tmp_path / "root"
    shutil.copytree(tiny_synthetic, root)
    seq = sorted(p.parent.name for p in root.glob("*/intrinsics.txt"))[0]
    (root / seq / "intrinsics.txt").unlink()
    (root / seq / UNKNOWN_MARKER).write_text("unknown\n")
    write(root, tmp_path / "s", capsys)
    files, shards = SlowTVDataset(root), SlowTVShardDataset(tmp_path / "s")
    assert shards.unknown_intrinsics() == files.unknown_intrinsics() == [seq]
    samples = [shards[(j, 0, None)] for j, (s, _) in enumerate(shards.items) if s == seq]
    loaded = [x for x in samples if shards.items[x["index"]][0] == seq]   # not redrawn into another sequence
    assert loaded and all(torch.isnan(torch.as_tensor(x["K"])[[0, 1, 0, 1], [0, 1, 2, 2]]).all() for x in loaded)
