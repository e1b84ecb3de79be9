"""End-to-end SlowTV builder on a video rendered from the procedural scenes with a known K."""
from pathlib import Path

import cv2
import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from kbr.cli.slowtv import main as slowtv_main  # noqa: E402
from kbr.data.synthetic.scene import random_scene  # noqa: E402
from kbr.data.synthetic.trajectory import random_trajectory  # noqa: E402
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
    # A sideways sway of +-1 m on top of the walk: the parallax pins the focal length. On the plain
    # forward walk COLMAP's focal length from 40 (or 60) frames was bimodal, within 3 % or 53-65 % short,
    # from one run of a window to the next; with the sway every window of 2 x 3 runs was within 3 %.
    poses[:, 0, 3] += 1.0 * np.sin(4 * np.pi * np.arange(N_SRC) / N_SRC)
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


CFG = BuildConfig(fps=10, trim_s=0.5, keep=40, every=45, colmap_frames=40, colmap_windows=3, colmap_attempts=6,
                  val_gap=3)


@pytest.fixture(scope="module")
def built(video_dir, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("built")
    cats = tmp / "categories.txt"
    cats.write_text("Natural\n")
    out = tmp / "slowtv"
    return out, cats, build(video_dir, out, CFG, cats, progress=False)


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
    train = (out / "splits" / "all" / "train_files.txt").read_text().split()
    val = (out / "splits" / "natural" / "val_files.txt").read_text().split()
    n = int(0.9 * len(stems))                     # the official rule: [:n - gap], [n + gap:]
    assert train[1::2] == stems[:n - 3] and val[1::2] == stems[n + 3:]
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
    few = BuildConfig(**{**CFG.__dict__, "colmap_attempts": 3})
    status = build(flat, tmp_path / "out", few, category="Natural", progress=False)
    assert "no agreeing intrinsics" in status["00000"] and "3 windows" in status["00000"]
    assert not (tmp_path / "out" / "00000" / "intrinsics.txt").exists()
    assert slowtv_main(["build", "--videos", str(tmp_path / "missing"), "--out", str(tmp_path / "o"),
                        "--category", "Natural"]) == 2


def test_url_list_offline_is_a_clear_skip(tmp_path):
    urls = tmp_path / "urls.txt"
    urls.write_text("https://www.youtube.com/watch?v=oSmUI3m2kLk\n")
    status = build(urls, tmp_path / "out", CFG, category="Natural", progress=False)
    assert list(status) == ["00000"]
    assert "yt-dlp" in status["00000"] or "online" in status["00000"]
