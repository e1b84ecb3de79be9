"""Shards from a URL through the node-local chunk cache (kbr.data.shard_store): the same frames as the
folder itself, one download per chunk per node whatever the number of processes, a bounded size with
least-recently-used eviction, a retry that repairs a bad cached copy, and bad locations as one line."""
import multiprocessing as mp
import os
import shutil
import zlib

import numpy as np
import pytest
import torch

from kbr.cli.prepare import main as prepare_main
from kbr.data.base import FrameError
from kbr.data.sampler import GroupedBatchSampler
from kbr.data.shard_store import ChunkCache, publish
from kbr.data.shards import ShardFrames, SlowTVShardDataset, open_shards

CHUNK_MB = "0.05"


@pytest.fixture(scope="module")
def remote(tiny_synthetic, tmp_path_factory):
    """Shards written locally, then published to a file:// URL (the code path of s3:// and gs://)."""
    base = tmp_path_factory.mktemp("store")
    local = base / "local"
    assert prepare_main(["shards", "slowtv", "--root", str(tiny_synthetic), "--out", str(local), "--chunk-mb", CHUNK_MB]) == 0
    published = base / "bucket" / "tiny"
    copied, _ = publish(local, f"file://{published}")
    assert copied == sum(p.stat().st_size for p in local.rglob("*") if p.is_file())
    return local, f"file://{published}"


def all_keys(frames: ShardFrames) -> list[tuple[str, str]]:
    keys = []
    for q, s in enumerate(frames.seqs):
        for g in range(int(frames.seq_start[q]), int(frames.seq_start[q + 1])):
            keys.append((s, f"{int(frames.stems[g]):0{int(frames.widths[q])}d}"))
    return keys


def test_url_reads_the_same_batches_as_the_folder(remote, tmp_path):
    local, url = remote
    kw = dict(split="all", mode="train", shape=(48, 80), max_offset={"natural": 5, "driving": 1})
    a = SlowTVShardDataset(local, **kw)
    b = SlowTVShardDataset(url, shard_options={"cache_dir": tmp_path / "cache"}, **kw)
    assert list(a.items) == list(b.items) and len(a) > 0
    sampler = GroupedBatchSampler([a.group(i) for i in range(len(a))], 4, seed=3, item_seeds=True)
    for batch in list(sampler)[:4]:
        for key in batch:
            x, y = a[key], b[key]
            assert torch.equal(x["imgs"], y["imgs"]) and torch.equal(x["imgs_aug"], y["imgs_aug"])
            assert np.array_equal(x["K"], y["K"]) and torch.equal(x["offsets"], y["offsets"])
    # Only the chunks those batches touched were copied, each once; the metadata came along.
    cached = sorted(p.name for p in (tmp_path / "cache").glob("chunk-*.bin"))
    assert 0 < len(cached) <= len(b.frames.chunk_files) and b.frames.cache.downloads == len(cached)
    assert (tmp_path / "cache" / "splits" / "all" / "train_files.txt").is_file()
    for name in cached:
        assert (tmp_path / "cache" / name).read_bytes() == (local / name).read_bytes()


def _read_all(url, cache_dir, seed):
    frames = ShardFrames(url, cache_dir=cache_dir)
    keys = all_keys(frames)
    order = np.random.default_rng(seed).permutation(len(keys))
    crcs = [zlib.crc32(frames.read(*keys[i])) for i in order]
    return frames.cache.downloads, len(crcs)


def test_the_processes_of_a_node_share_one_copy_of_each_chunk(remote, tmp_path):
    local, url = remote
    n_chunks = len(list(local.glob("chunk-*.bin")))
    cache = tmp_path / "node-cache"
    ShardFrames(url, cache_dir=cache)   # the main process syncs the metadata, as the datamodule does
    with mp.get_context("spawn").Pool(3) as pool:
        results = pool.starmap(_read_all, [(url, str(cache), s) for s in range(3)])
    downloads = sum(d for d, _ in results)
    # Three processes read every frame in different orders: every chunk was downloaded exactly once.
    assert downloads == n_chunks, results
    assert len(list(cache.glob("chunk-*.bin"))) == n_chunks
    assert not list(cache.glob(".*.tmp"))


def test_the_cache_stays_under_its_bound_evicting_the_least_recently_used(remote, tmp_path):
    local, url = remote
    sizes = {p.name: p.stat().st_size for p in local.glob("chunk-*.bin")}
    bound = int(2.5 * max(sizes.values()))
    frames = ShardFrames(url, cache_dir=tmp_path / "c", cache_bytes=bound)
    keys = all_keys(frames)
    for seq, stem in keys + keys[::-1]:
        data = frames.read(seq, stem)
        cached = {p.name: p.stat().st_size for p in (tmp_path / "c").glob("chunk-*.bin")}
        assert sum(cached.values()) <= bound, cached
        g = frames.lookup(seq, stem)
        assert frames.chunk_files[frames.chunk_of(g)] in cached          # the chunk in use is never evicted
        assert zlib.crc32(data) == int(frames.crc[g])
    # More chunks than fit: some were evicted and downloaded again on the way back.
    assert len(sizes) > 3 and frames.cache.downloads > len(sizes)

    # Least recently used first: after touching chunks a, b, c in that order, evicting down to one
    # chunk's worth keeps c.
    cache = ChunkCache(url, tmp_path / "lru", max_bytes=10 * sum(sizes.values()))
    names = sorted(sizes)[:3]
    for i, name in enumerate(names):
        cache.chunk(name, sizes[name])
        os.utime(tmp_path / "lru" / name, ns=(10 ** 18 + i, 10 ** 18 + i))
    cache.max_bytes = sizes[names[2]]
    assert cache.evict() == 2 and [p.name for p in (tmp_path / "lru").glob("chunk-*.bin")] == [names[2]]


def test_a_bad_cached_copy_is_retried_and_repaired_before_any_redraw(remote, tmp_path):
    local, url = remote
    frames = ShardFrames(url, cache_dir=tmp_path / "c", retry_wait_s=0.0)
    seq, stem = all_keys(frames)[0]
    good = bytes(frames.read(seq, stem))
    name = frames.chunk_files[frames.chunk_of(frames.lookup(seq, stem))]
    cached = tmp_path / "c" / name
    blob = bytearray(cached.read_bytes())
    blob[len(blob) // 2:] = bytes(len(blob) - len(blob) // 2)   # the copy on the node went bad
    cached.write_bytes(bytes(blob))
    frames._reader, frames._pid = None, None
    assert bytes(frames.read(seq, stem)) == good and frames.n_retries == 1
    assert cached.read_bytes() == (local / name).read_bytes()


def test_a_chunk_bad_at_the_source_is_retried_then_redrawn(remote, tmp_path, tiny_synthetic):
    local, _ = remote
    src = tmp_path / "bucket"
    shutil.copytree(local, src)
    frames = ShardFrames(f"file://{src}", cache_dir=tmp_path / "c", retries=2, retry_wait_s=0.0)
    keys = all_keys(frames)
    name = frames.chunk_files[frames.chunk_of(frames.lookup(*keys[0]))]
    (src / name).write_bytes(b"\0" * (src / name).stat().st_size)
    with pytest.raises(FrameError, match=f"{name}"):
        frames.read(*keys[0])
    assert frames.n_retries == 2   # two retries, each with a fresh download, then the redraw's FrameError
    ds = SlowTVShardDataset(f"file://{src}", split="all", mode="train", shape=(48, 80),
                            shard_options={"cache_dir": tmp_path / "c2", "retry_wait_s": 0.0})
    i = next(j for j, (s, t) in enumerate(ds.items) if (s, t) == keys[0])
    sample = ds[(i, 0, None)]
    assert sample["redraws"] >= 1 and ds.n_redraws >= 1


def test_bad_locations_are_one_clear_error(remote, tmp_path):
    _, url = remote
    with pytest.raises(ValueError, match=r"cannot open shard location 'nosuch://x/y'"):
        ShardFrames("nosuch://x/y", cache_dir=tmp_path / "c")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"'file://.*empty' is not a finished shard folder"):
        ShardFrames(f"file://{tmp_path / 'empty'}", cache_dir=tmp_path / "c2")
    with pytest.raises(FileNotFoundError, match=r"shard folder '.*nope' does not exist"):
        open_shards(tmp_path / "nope")
    with pytest.raises(ValueError, match=r"data.shards_cache_gb must be a positive number of GiB, got 0"):
        open_shards(url, {"cache_gb": 0})
    with pytest.raises(ValueError, match=r"unknown shard options \['cache_size'\]"):
        open_shards(url, {"cache_size": 3})


def test_a_rewritten_remote_folder_drops_the_stale_cache(remote, tmp_path):
    local, _ = remote
    src = tmp_path / "bucket"
    shutil.copytree(local, src)
    frames = ShardFrames(f"file://{src}", cache_dir=tmp_path / "c")
    frames.read(*all_keys(frames)[0])
    assert list((tmp_path / "c").glob("chunk-*.bin"))
    (src / "index.json").write_text((src / "index.json").read_text().replace('"chunks"', '"chunks" ', 1))
    ShardFrames(f"file://{src}", cache_dir=tmp_path / "c")
    assert not list((tmp_path / "c").glob("chunk-*.bin"))


def test_s3_through_a_local_s3_server(remote, tmp_path):
    """s3:// with s3fs against moto's S3 server on localhost (the protocol, not a mock of our code)."""
    pytest.importorskip("s3fs", reason="s3fs is not installed (pip install 'kbr[shards]')")
    server_mod = pytest.importorskip("moto.server", reason="moto[server] is not installed")
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=port)
    server.start()
    try:
        opts = {"key": "test", "secret": "test", "client_kwargs": {"endpoint_url": f"http://127.0.0.1:{port}",
                                                                   "region_name": "us-east-1"}}
        import boto3

        boto3.client("s3", endpoint_url=f"http://127.0.0.1:{port}", aws_access_key_id="test",
                     aws_secret_access_key="test", region_name="us-east-1").create_bucket(Bucket="kbr-bucket")
        local, _ = remote
        publish(local, "s3://kbr-bucket/tiny", opts)
        frames = ShardFrames("s3://kbr-bucket/tiny", cache_dir=tmp_path / "c", storage_options=opts)
        ref = ShardFrames(local)
        for seq, stem in all_keys(ref):
            assert bytes(frames.read(seq, stem)) == bytes(ref.read(seq, stem))
        assert frames.cache.downloads == len(ref.chunk_files)
        with pytest.raises(FileNotFoundError, match=r"'s3://kbr-bucket/missing' is not a finished shard folder"):
            ShardFrames("s3://kbr-bucket/missing", cache_dir=tmp_path / "c2", storage_options=opts)
    finally:
        server.stop()


def test_prepare_writes_to_a_url_through_a_staging_folder(tiny_synthetic, tmp_path, capsys):
    dst, stage = tmp_path / "bucket" / "tiny", tmp_path / "stage"
    args = ["shards", "slowtv", "--root", str(tiny_synthetic), "--out", f"file://{dst}", "--staging", str(stage),
            "--chunk-mb", CHUNK_MB]
    assert prepare_main(args) == 0
    line = capsys.readouterr().out
    assert f"copied to file://{dst}" in line and f"staged in {stage}" in line
    local = {p.relative_to(stage): p.read_bytes() for p in stage.rglob("*") if p.is_file()}
    remote = {p.relative_to(dst): p.read_bytes() for p in dst.rglob("*") if p.is_file()}
    assert remote == local and (dst / "index.json").is_file()
    # A rerun resumes the writing and copies only the index again.
    assert prepare_main(args) == 0
    line = capsys.readouterr().out
    assert "0 written" in line and f"copied to file://{dst} (0.0 MB" in line
    # An unknown protocol: one line, exit 2, nothing written.
    bad = ["shards", "slowtv", "--root", str(tiny_synthetic), "--out", "nosuch://b/x", "--staging", str(tmp_path / "s2")]
    assert prepare_main(bad) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot open shard location 'nosuch://b/x'" in err[0]
    assert not (tmp_path / "s2").exists()
