"""End-to-end SlowTV builder on a video rendered from the procedural scenes with a known K."""
from pathlib import Path

import cv2
import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from kbr.cli.slowtv import main as slowtv_main  # noqa: E402
from kbr.data.synthetic.scene import random_scene, random_trajectory  # noqa: E402
from kbr.slowtv.builder import BuildConfig, BuildError, build, extract_frames  # noqa: E402

pytestmark = pytest.mark.xdist_group("test_slowtv_builder")   # one worker: the COLMAP reconstruction is built once

H, W, SRC_FPS, N_SRC = 216, 384, 20, 200
FOCAL = 0.8 * W


def render_video(path: Path, seed: int = 11) -> Path:
    rng = np.random.default_rng(seed)
    scene = random_scene(rng, "natural", 25)
    # The plain gradient sky (dataset version 4): COLMAP's focal estimate on this short 40-frame clip
    # is 37% off with the cloudy sky at infinity (features without parallax outnumber the ground's).
    scene.sky = None
    poses = random_trajectory(rng, "natural", N_SRC)
    K = np.array([[FOCAL, 0, (W - 1) / 2], [0, FOCAL, (H - 1) / 2], [0, 0, 1.0]])
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), SRC_FPS, (W, H))
    assert writer.isOpened()
    for i in range(N_SRC):
        rgb, _ = scene.render(K, poses[i], H, W)
        img = (rgb[..., ::-1] * 255).astype(np.uint8)
        writer.write(img)
    writer.release()
    return path


@pytest.fixture(scope="module")
def video_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("videos")
    render_video(d / "a_walk.mp4")
    return d


CFG = BuildConfig(fps=10, trim_s=0.5, keep=40, every=45, colmap_frames=40, colmap_attempts=3, val_gap=3)


@pytest.fixture(scope="module")
def built(video_dir, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("built")
    cats = tmp / "categories.txt"
    cats.write_text("Natural\n")
    out = tmp / "slowtv"
    return out, cats, build(video_dir, out, CFG, cats, progress=False)


# Known defect, tracked in the issue notes: on this 40-frame clip COLMAP's focal estimate is bimodal
# between runs (errors of 1.4-9.9% or 56-62%: 5 of 10 runs here were off), also with RANSAC seeded and
# one mapper thread. Not strict: the number is reported either way; a pass is not a fix.
@pytest.mark.xfail(strict=False, reason="COLMAP's focal estimate on the short synthetic clip is bimodal between runs")
def test_colmap_focal_is_within_10_percent(built):
    out, _, status = built
    assert status == {"00000": "ok"}
    K = np.loadtxt(out / "00000" / "intrinsics.txt")
    err = abs(K[0, 0] / FOCAL - 1)
    print(f"COLMAP focal {K[0, 0]:.2f} px vs true {FOCAL:.2f} px: {100 * err:.2f}% error")
    assert err < 0.10


def test_build_end_to_end(video_dir, built):
    out, cats, status = built
    assert status == {"00000": "ok"}
    stems = sorted(p.stem for p in (out / "00000").glob("*.png"))
    # 10 s of video, 0.5 s trimmed at each end: 90 samples at 10 fps; keep 40 of every 45.
    expected = [f"{n:010d}" for n in range(90) if n % 45 < 40]
    assert stems == expected
    img = cv2.imread(str(out / "00000" / f"{stems[0]}.png"))
    assert img.shape == (H, W, 3)
    K = np.loadtxt(out / "00000" / "intrinsics.txt")
    assert K.shape == (4, 4) and K[0, 1] == 0 and K[1, 0] == 0 and K[3, 3] == 1
    assert 0.25 * W < K[0, 0] < 4 * W and 0 < K[0, 2] < W and 0 < K[1, 2] < H   # a camera, if not an exact one
    train = (out / "splits" / "all" / "train_files.txt").read_text().split("\n")
    val = (out / "splits" / "natural" / "val_files.txt").read_text().split()
    n_val = round(0.1 * len(stems))
    assert len([ln for ln in train if ln]) == len(stems) - n_val - 3
    assert val[1::2] == stems[-n_val:]
    assert (out / "splits" / "00000" / "train_files.txt").is_file()
    # Restartable: a second run finds everything done and changes nothing.
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*.png")}
    assert build(video_dir, out, CFG, cats, progress=False) == {"00000": "ok"}
    assert before == {p: p.stat().st_mtime_ns for p in out.rglob("*.png")}
    assert not list(out.rglob("*.tmp*"))


def test_bad_videos(tmp_path):
    bad = tmp_path / "vids"
    bad.mkdir()
    (bad / "broken.mp4").write_bytes(b"this is not a video")
    with pytest.raises(BuildError, match="cannot open or decode|reports no frame"):
        extract_frames(bad / "broken.mp4", tmp_path / "seq", CFG, progress=False)
    # A featureless video: COLMAP fails on every attempt; the sequence is skipped with the reason.
    flat = tmp_path / "flat"
    flat.mkdir()
    w = cv2.VideoWriter(str(flat / "grey.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), SRC_FPS, (W, H))
    for _ in range(N_SRC):
        w.write(np.full((H, W, 3), 128, np.uint8))
    w.release()
    status = build(flat, tmp_path / "out", CFG, progress=False)
    assert "COLMAP could not estimate" in status["00000"]
    assert slowtv_main(["build", "--videos", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2


def test_url_list_offline_is_a_clear_skip(tmp_path):
    urls = tmp_path / "urls.txt"
    urls.write_text("https://www.youtube.com/watch?v=oSmUI3m2kLk\n")
    status = build(urls, tmp_path / "out", CFG, progress=False)
    assert list(status) == ["00000"]
    assert "yt-dlp" in status["00000"] or "online" in status["00000"]
