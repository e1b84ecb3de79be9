"""Data faults are named, routine redraws are not: a support frame past a sequence's end is counted
without a warning; a damaged file or shard chunk is warned about once, by name, however often drawn."""
import logging
import shutil

import pytest

from kbr.cli.prepare import main as prepare_main
from kbr.data.base import SlowTVDataset
from kbr.data.shards import SlowTVShardDataset

KW = dict(shape=(64, 96), portrait_shape=(96, 64), max_offset=3, randomize_supports=True)


def draw_all(ds, rounds: int = 3) -> tuple[int, int]:
    redraws = damaged = 0
    for r in range(rounds):
        for i in range(len(ds)):
            s = ds[(i, 1000 * r + i, None)]
            redraws += s["redraws"]
            damaged += s["redraws_damaged"]
    return redraws, damaged


def warnings_of(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING and r.name.startswith("kbr.data")]


def test_routine_redraws_are_counted_without_a_warning(tiny_synthetic, caplog):
    ds = SlowTVDataset(tiny_synthetic, **KW)
    with caplog.at_level(logging.INFO):
        redraws, damaged = draw_all(ds)
    assert redraws > 0 and damaged == 0      # supports up to 3 frames away run past the sequences' ends
    assert ds.n_redraws == redraws and ds.n_damaged == 0
    assert warnings_of(caplog) == []


def test_a_damaged_file_is_named_once(tiny_synthetic, tmp_path, caplog):
    root = tmp_path / "copy"
    shutil.copytree(tiny_synthetic, root)
    ds = SlowTVDataset(root, **KW)
    seq, stem = ds.items[1]
    bad = ds.image_path(seq, stem)
    bad.write_bytes(b"not a png")
    with caplog.at_level(logging.INFO):
        redraws, damaged = draw_all(ds)
    assert damaged >= 3 and redraws > damaged   # drawn in every round, beside the routine redraws
    msgs = warnings_of(caplog)
    assert len(msgs) == 1 and str(bad) in msgs[0], msgs


@pytest.fixture(scope="module")
def shards(tiny_synthetic, tmp_path_factory):
    out = tmp_path_factory.mktemp("shards") / "tiny"
    assert prepare_main(["shards", "slowtv", "--root", str(tiny_synthetic), "--out", str(out), "--chunk-mb", "0.05"]) == 0
    return out


def test_a_damaged_chunk_is_named_once_and_routine_redraws_stay_quiet(shards, tmp_path, caplog):
    """The issue's case: a quarter of one chunk overwritten. Before, the worker warned about its first
    redraw only (a routine one) and no line named the chunk."""
    out = tmp_path / "bad"
    shutil.copytree(shards, out)
    chunk = sorted(out.glob("chunk-*.bin"))[1]
    raw = bytearray(chunk.read_bytes())
    q = len(raw) // 4
    raw[q:2 * q] = bytes(q)            # a quarter of the chunk zeroed, its header intact
    chunk.write_bytes(bytes(raw))
    ds = SlowTVShardDataset(out, **KW)
    ds.frames.retries, ds.frames.retry_wait_s = 0, 0.0
    clean = SlowTVShardDataset(shards, **KW)
    with caplog.at_level(logging.INFO):
        redraws, damaged = draw_all(ds)
        routine, none = draw_all(clean)
    assert damaged > 1 and none == 0 and routine > 0
    msgs = warnings_of(caplog)
    assert len(msgs) == 1 and chunk.name in msgs[0], msgs
