"""Two DDP processes (gloo, CPU), two dataloader workers each, training from shards behind a URL: every
rank reads a distinct share of each epoch's draw, together the whole draw, through one node cache."""
import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

from conftest import tiny_overrides

from kbr.cli.prepare import main as prepare_main
from kbr.data.sampler import GroupedBatchSampler
from kbr.data.shard_store import publish
from kbr.data.shards import SlowTVShardDataset

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent


def test_two_ranks_split_each_epoch_of_shards_without_overlap(tiny_synthetic, tmp_path):
    local = tmp_path / "local"
    assert prepare_main(["shards", "slowtv", "--root", str(tiny_synthetic), "--out", str(local), "--chunk-mb", "0.05"]) == 0
    url = f"file://{tmp_path / 'bucket'}"
    publish(local, url)
    cache, record = tmp_path / "node-cache", tmp_path / "record"
    over = [o for o in tiny_overrides(tiny_synthetic, tmp_path / "run") if not o.startswith("data.num_workers")]
    cmd = [sys.executable, str(ROOT / "train.py"), *over, "data.batch_size=1", "data.num_workers=2",
           "data.format=shards", f"data.shards_root={url}", f"data.shard_options.cache_dir={cache}",
           "trainer.devices=2", "+trainer.strategy=ddp", "global_batch=2", "trainer.max_epochs=2",
           "trainer.limit_val_batches=1", "evaluate=false", "checkpoint_every_n_steps=null",
           "+callbacks.rec._target_=train_hooks.RecordItems", f"+callbacks.rec.folder={record}"]
    env = {**os.environ, "WANDB_MODE": "disabled",
           "PYTHONPATH": f"{TESTS}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]

    seen = {rank: [json.loads(x) for x in (record / f"rank{rank}.jsonl").read_text().splitlines()] for rank in (0, 1)}
    ds = SlowTVShardDataset(local, split="all", mode="train", shape=(64, 96), portrait_shape=(96, 64))
    for epoch in (0, 1):
        per_rank = [Counter(i for row in seen[rank] if row["epoch"] == epoch for i in row["requested"]) for rank in (0, 1)]
        assert sum(per_rank[0].values()) == sum(per_rank[1].values()) > 0
        # Sampling here is without replacement: no item on both ranks, none twice on one.
        assert not set(per_rank[0]) & set(per_rank[1]) and max((per_rank[0] + per_rank[1]).values()) == 1
        # Together: the draw a single process makes for this epoch, cut to a multiple of the world size.
        one = GroupedBatchSampler([ds.group(i) for i in range(len(ds))], 1, seed=0, item_seeds=True)
        one.set_epoch(epoch)
        draw = [i for _, batch in one._epoch_batches() for i in batch]
        assert per_rank[0] + per_rank[1] == Counter(draw[:len(draw) // 2 * 2])
    # Four readers on the node, one copy of each chunk they needed, nothing half-downloaded.
    chunks = list(cache.glob("chunk-*.bin"))
    assert chunks and len(chunks) == len({c.name for c in chunks}) and not list(cache.glob(".*.tmp"))
    assert all(c.read_bytes() == (local / c.name).read_bytes() for c in chunks)
