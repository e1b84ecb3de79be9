"""SlowTV builder decisions that need no COLMAP run: categories, the split rules, the COLMAP windows,
and the agreement of several windows' cameras (COLMAP replaced by a stand-in with known answers)."""

import numpy as np
import pytest

import kbr.slowtv.builder as builder
from kbr.cli.slowtv import main as slowtv_main
from kbr.slowtv.builder import (BuildConfig, BuildError, agreeing, degenerate_camera, estimate_intrinsics,
                                read_categories, split_stems, top_category, window_starts, write_splits)


def test_categories_are_required_and_checked(tmp_path, capsys):
    videos = tmp_path / "videos"
    videos.mkdir()
    for name in ("a.mp4", "b.mp4"):
        (videos / name).write_bytes(b"")
    with pytest.raises(ValueError, match="--category-file FILE .* or --category NAME"):
        builder.build(videos, tmp_path / "out")
    bad = tmp_path / "cats.txt"
    bad.write_text("Natural\nDrivng\n")
    with pytest.raises(ValueError, match=r"cats.txt:2: unknown category 'Drivng'"):
        read_categories(bad, 2)
    bad.write_text("Natural\n")
    with pytest.raises(ValueError, match="1 categories for 2 videos"):
        read_categories(bad, 2)
    bad.write_text("Natural-Snow\n\nDriving\nUnderwater\n")
    assert read_categories(bad, 2) == ["Natural-Snow", "Driving"]
    assert top_category("Natural-Snow") == "natural" and top_category("Driving") == "driving"
    # The CLI: neither option is one line from argparse (exit 2), naming both.
    with pytest.raises(SystemExit) as e:
        slowtv_main(["build", "--videos", str(videos), "--out", str(tmp_path / "o")])
    assert e.value.code == 2 and "--category-file" in capsys.readouterr().err
    assert slowtv_main(["build", "--videos", str(videos), "--out", str(tmp_path / "o"), "--category", "Forest"]) == 2
    assert "unknown category 'Forest'" in capsys.readouterr().err


def test_official_split_rule_by_hand():
    stems = [f"{i:010d}" for i in range(1000)]
    train, val = split_stems(stems, BuildConfig())                      # n = 900: [:800], [1000:]
    assert train == stems[:800] and val == []
    train, val = split_stems([f"{i}" for i in range(3000)], BuildConfig())   # n = 2700
    assert train == [f"{i}" for i in range(2600)] and val == [f"{i}" for i in range(2800, 3000)]
    train, val = split_stems([f"{i}" for i in range(3000)], BuildConfig(split_rule="tail"))
    assert train == [f"{i}" for i in range(2600)] and val == [f"{i}" for i in range(2700, 3000)]
    with pytest.raises(ValueError, match="split_rule must be one of official, tail, got 'last'"):
        split_stems(stems, BuildConfig(split_rule="last"))


def test_splits_filed_under_the_top_level_category(tmp_path):
    for seq in ("00000", "00001"):
        (tmp_path / seq).mkdir()
        for i in range(30):
            (tmp_path / seq / f"{i:010d}.png").write_bytes(b"")
    write_splits(tmp_path, ["00000", "00001"], ["Natural-Snow", "Driving"], BuildConfig(val_gap=2))
    lines = lambda g, m: (tmp_path / "splits" / g / f"{m}_files.txt").read_text().split("\n")[:-1]
    assert lines("natural", "train") == [f"00000 {i:010d}" for i in range(25)]     # n = 27: [:25], [29:]
    assert lines("natural", "val") == ["00000 0000000029"]
    assert lines("driving", "val") == ["00001 0000000029"] and len(lines("all", "train")) == 50
    assert not (tmp_path / "splits" / "natural-snow").exists()
    assert (tmp_path / "categories.txt").read_text() == "Natural-Snow\nDriving\n"


def test_windows_spread_over_the_video():
    assert window_starts(1000, 200, 3, 6) == [0, 400, 800, 160, 320, 480]
    assert window_starts(80, 40, 3, 6) == [0, 20, 40, 8, 16, 24]
    assert window_starts(30, 30, 3, 4) == [0, 0, 0, 0]                 # one window: run it again


def test_degenerate_cameras():
    assert degenerate_camera(1000, 640, 360, 1280, 720) is None
    assert "prior" in degenerate_camera(1.2 * 1280, 640, 360, 1280, 720)
    assert "0.25-4x" in degenerate_camera(100, 640, 360, 1280, 720)
    assert "principal point" in degenerate_camera(1000, 900, 360, 1280, 720)


def K_of(f):
    K = np.eye(4)
    K[0, 0] = K[1, 1] = f
    K[0, 2], K[1, 2] = 640, 360
    return K


def test_agreeing_estimates():
    assert [K[0, 0] for K in agreeing([K_of(f) for f in (400, 1000, 1030)], 0.05)] == [1000, 1030]
    assert len(agreeing([K_of(f) for f in (400, 1000)], 0.05)) == 1


@pytest.mark.parametrize("answers, expect", [
    ([400, 1000, 1020], 1010),                    # one wrong window out-voted: the median of the others
    ([400, None, 1000, 990], 995),                # disagreement: more windows until a majority agrees
    ([None, 1000, 1400, 700, 1100, 400], None),   # never a majority: no intrinsics.txt, a clear error
])
def test_several_windows_must_agree(tmp_path, monkeypatch, answers, expect):
    calls = []

    def colmap(frames, work, min_registered):
        calls.append(frames[0].name)
        f = answers[len(calls) - 1]
        return None if f is None else K_of(f)

    monkeypatch.setattr(builder, "colmap_intrinsics", colmap)
    seq = tmp_path / "00000"
    seq.mkdir()
    stems = [f"{i:010d}" for i in range(1000)]
    cfg = BuildConfig(colmap_frames=200, colmap_windows=3, colmap_attempts=6)
    if expect is None:
        with pytest.raises(BuildError, match="no agreeing intrinsics .* 6 windows .*focal 1400.0 px"):
            estimate_intrinsics(seq, stems, cfg)
        assert not (seq / "intrinsics.txt").exists()
        return
    K = estimate_intrinsics(seq, stems, cfg)
    assert K[0, 0] == pytest.approx(expect) and len(calls) == len(answers)
    assert np.loadtxt(seq / "intrinsics.txt")[0, 0] == pytest.approx(expect)
    assert calls[:3] == ["0000000000.png", "0000000400.png", "0000000800.png"]
