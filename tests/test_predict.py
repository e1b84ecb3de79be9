"""kbr-predict and kbr.load_model on small images and a short generated video."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

import kbr
from kbr.cli.predict import build_parser, main
from kbr.predict import KBRModel, exif_intrinsics, network_shape
from kbr.viz import colourise_disparity_turbo, turbo_lut
from test_checkpoints import ENC, official_nets, perturb, save_kbr_checkpoint

W, H = 96, 96   # --width/--height used below: tiny network inputs


def quickstart_shape(h: int, w: int, width: int, height: int) -> tuple[int, int]:
    """The official quickstart's rule, written out independently."""
    if w >= h:
        nh, nw = int(width * h / w), width
    else:
        nh, nw = height, int(height * w / h)
    return round(nh / 32) * 32, round(nw / 32) * 32


def reference_disparity(net, rgb: np.ndarray, width: int = W, height: int = H) -> np.ndarray:
    """Quickstart preprocessing and postprocessing around the depth net, one image at a time."""
    x = torch.as_tensor(np.asarray(rgb, dtype=np.float32) / 255.0).permute(2, 0, 1)[None]
    small = F.interpolate(x, size=quickstart_shape(*rgb.shape[:2], width, height), mode="bilinear",
                          align_corners=False)
    with torch.no_grad():
        disp = net(small)[0]
    return F.interpolate(disp, size=rgb.shape[:2], mode="bilinear", align_corners=False)[0, 0].numpy()


def pil_rgb(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB"))


def textured(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx / w, yy / h, (xx + yy) / (h + w)], -1) * 200
    return np.clip(base + rng.normal(0, 25, (h, w, 3)), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    """A kbr-format checkpoint (small decoder, learned-K pose net) and its networks."""
    torch.manual_seed(3)
    dcfg = {"encoder": ENC, "pretrained": False, "num_scales": 4, "decoder_channels": [8, 16, 32, 64, 128]}
    pcfg = {"encoder": ENC, "pretrained": False, "learn_K": True, "hidden": 16}
    from kbr.nets import DepthNet, PoseNet

    depth, pose = DepthNet(**dcfg).eval(), PoseNet(**pcfg).eval()
    perturb(depth, pose, seed=3)
    path = save_kbr_checkpoint(tmp_path_factory.mktemp("ckpt") / "last.ckpt", depth, pose, dcfg, pcfg)
    return path, depth, pose


@pytest.fixture(scope="module")
def images(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("images")
    for i, (name, (h, w)) in enumerate({"land": (50, 75), "port": (75, 50), "exact": (64, 96),
                                         "odd": (45, 80)}.items()):
        Image.fromarray(textured(h, w, i)).save(d / f"{name}.png")
    return d


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    """12 frames of 64x96 (a texture sliding sideways), MJPG in AVI at 10 fps."""
    path = tmp_path_factory.mktemp("video") / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (96, 64))
    assert writer.isOpened()
    big = textured(64, 160, 9)
    for i in range(12):
        writer.write(np.ascontiguousarray(big[:, 4 * i:4 * i + 96, ::-1]))
    writer.release()
    return path


def decoded_frames(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while (ok_frame := cap.read())[0]:
        frames.append(cv2.cvtColor(ok_frame[1], cv2.COLOR_BGR2RGB))
    cap.release()
    return frames


def predict(ckpt: Path, *args) -> int:
    return main(["--ckpt", str(ckpt), *map(str, args), "--width", str(W), "--height", str(H), "--no-progress"])


def read_ply(path: Path) -> tuple[list[str], np.ndarray]:
    data = path.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    header = head.decode().splitlines()
    n = int(next(line for line in header if line.startswith("element vertex")).split()[-1])
    if "format ascii 1.0" in header:
        rows = np.loadtxt(body.decode().splitlines(), ndmin=2)
        return header, rows
    rec = np.frombuffer(body, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    assert len(rec) == n
    return header, np.stack([rec[k].astype(np.float64) for k in ("x", "y", "z", "r", "g", "b")], 1)


def test_network_shape_is_the_quickstart_rule():
    sizes = [(h, w) for h in (45, 64, 100, 375, 480, 720, 1080, 1242) for w in (45, 64, 100, 375, 640, 1242, 1280)]
    for h, w in sizes:
        # The quickstart gives a 0-pixel side for extreme aspect ratios (1080x45); kbr keeps 32.
        assert network_shape(h, w) == tuple(max(32, s) for s in quickstart_shape(h, w, 640, 384)), (h, w)
    assert network_shape(375, 1242) == (192, 640)     # KITTI
    assert network_shape(720, 1280) == (352, 640)     # 360 rounds down to 11 x 32
    assert network_shape(1280, 720) == (384, 224)     # portrait: fixed height
    assert network_shape(384, 640) == (384, 640)


def test_outputs_match_the_quickstart_reference(small_model, images, tmp_path):
    ckpt, depth, _ = small_model
    out = tmp_path / "out"
    assert predict(ckpt, images, "--out", out, "--depth", "--batch-size", "3") == 0
    summary = json.loads((out / "kbr_predict.json").read_text())
    assert summary["format"] == "kbr" and set(summary["items"]) == {"land", "port", "exact", "odd"}
    assert summary["items"]["exact"]["network_shape"] == [64, 96] == summary["items"]["exact"]["shape"]
    assert summary["items"]["port"]["network_shape"] == [96, 64]
    for f in sorted(images.glob("*.png")):
        rgb = pil_rgb(f)
        disp = np.load(out / f"{f.stem}.npy")
        assert disp.dtype == np.float32 and disp.shape == rgb.shape[:2]
        assert np.abs(disp - reference_disparity(depth, rgb)).max() < 1e-6, f.name
        png = np.asarray(Image.open(out / f"{f.stem}.png"))
        assert np.array_equal(png, colourise_disparity_turbo(disp))
        # Turbo's last colour marks the clipped top: at least the 5 % above the 95th percentile.
        assert (png == turbo_lut()[255]).all(-1).mean() >= 0.05
        d = np.load(out / f"{f.stem}_depth.npy")
        assert np.allclose(d, 1 / (0.01 + (10 - 0.01) * disp.astype(np.float64)), rtol=1e-6)
        d16 = cv2.imread(str(out / f"{f.stem}_depth.png"), cv2.IMREAD_UNCHANGED)
        assert d16.dtype == np.uint16 and np.array_equal(d16, np.clip(np.rint(d.astype(np.float64) * 256), 1, 65535))
    assert not list(out.glob(".*tmp*")), "temporary files left behind"


def test_official_checkpoint_through_kbr_predict(images, tmp_path):
    """An official-format checkpoint built from our networks predicts what our network does."""
    from kbr.checkpoints import to_official_checkpoint

    depth, pose = official_nets(seed=2)
    torch.save(to_official_checkpoint(depth, pose), tmp_path / "official.ckpt")
    model = kbr.load_model(tmp_path / "official.ckpt")
    assert isinstance(model, KBRModel) and model.format == "official" and model.learn_K
    assert predict(tmp_path / "official.ckpt", images / "odd.png", images / "port.png", "--out", tmp_path / "o") == 0
    for name in ("odd", "port"):
        ref = reference_disparity(depth, pil_rgb(images / f"{name}.png"))
        assert np.abs(np.load(tmp_path / "o" / f"{name}.npy") - ref).max() < 1e-6
    x = torch.rand(1, 3, 64, 96)
    assert torch.equal(model.predict(x, (50, 75)), F.interpolate(depth(x)[0], (50, 75), mode="bilinear"))


def test_bad_inputs_fail_one_line_each_and_the_rest_runs(small_model, images, tmp_path, capsys):
    ckpt = small_model[0]
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    (tmp_path / "empty").mkdir()
    (tmp_path / "tiny.png").parent.mkdir(exist_ok=True)
    Image.fromarray(textured(8, 96, 0)).save(tmp_path / "tiny.png")
    bad = [tmp_path / "missing.jpg", tmp_path / "notes.txt", tmp_path / "broken.png", tmp_path / "empty",
           tmp_path / "tiny.png"]
    code = predict(ckpt, bad[0], images / "land.png", *bad[1:], "--out", tmp_path / "out")
    err = capsys.readouterr().err.splitlines()
    assert code == 2
    assert (tmp_path / "out" / "land.npy").is_file() and (tmp_path / "out" / "land.png").is_file()
    expected = ["missing.jpg' does not exist", "notes.txt' is not an image or video file",
                "unreadable image '" + str(tmp_path / "broken.png"), "empty' holds no images",
                "tiny.png': a 96x8 image gives a 96x32 network input"]
    for e in expected:
        assert sum(e in line for line in err) == 1, (e, err)
    assert sum(line.startswith("kbr-predict: error:") for line in err) == len(bad)
    assert err[-1] == f"kbr-predict: {len(bad)} input(s) failed"

    # Checkpoint and option problems: one line, exit 2, nothing predicted.
    (tmp_path / "odd.ckpt").write_bytes(b"junk")
    torch.save({"state_dict": {"backbone.w": torch.zeros(1)}}, tmp_path / "unknown.ckpt")
    for args, msg in [(["--ckpt", tmp_path / "unknown.ckpt"], "unknown checkpoint format"),
                      (["--ckpt", tmp_path / "odd.ckpt"], "not a readable PyTorch checkpoint"),
                      (["--ckpt", tmp_path / "nope.ckpt"], "nope.ckpt' does not exist"),
                      (["--ckpt", ckpt, "--K", "1,2,3"], "--K '1,2,3'"),
                      (["--ckpt", ckpt, "--align", "-1"], "--align -1"),
                      (["--ckpt", ckpt, "--precision", "bf16", "--device", "cpu"], "bf16 is for CUDA"),
                      (["--ckpt", ckpt, "--fps", "2", "--every", "3"], "not both")]:
        assert main([*map(str, args), str(images / "land.png"), "--out", str(tmp_path / "o2"), "--no-progress"]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and msg in lines[0], lines
    assert not (tmp_path / "o2").exists()


def test_outputs_never_overwrite_inputs_or_each_other(small_model, images, video, tmp_path, capsys):
    """--out set to the images' own folder refuses those images (their bytes unchanged); a.png and
    a_depth.png collide only when --depth writes a_depth.*; a mix of an image, a folder and a video
    runs in one call; an --out that cannot be a folder is one line, exit 2, before anything runs."""
    import hashlib
    import shutil

    ckpt = small_model[0]
    own = tmp_path / "own"
    own.mkdir()
    for name in ("a", "a_depth"):
        shutil.copy(images / "land.png", own / f"{name}.png")
    digest = {f.name: hashlib.md5(f.read_bytes()).hexdigest() for f in own.iterdir()}
    assert predict(ckpt, own, "--out", own) == 2
    err = capsys.readouterr().err.splitlines()
    assert sum("would overwrite the input" in line for line in err) == 2, err
    assert {f.name: hashlib.md5(f.read_bytes()).hexdigest() for f in own.glob("*.png")} == digest
    assert not list(own.glob("*.npy"))

    assert predict(ckpt, own / "a.png", own / "a_depth.png", "--depth", "--out", tmp_path / "depth") == 2
    err = capsys.readouterr().err.splitlines()
    assert sum("would overwrite the outputs of" in line and "a_depth.npy" in line for line in err) == 1, err
    assert sorted(f.name for f in (tmp_path / "depth").glob("*.npy")) == ["a.npy", "a_depth.npy"]
    disp = np.load(tmp_path / "depth" / "a.npy")
    depth = np.load(tmp_path / "depth" / "a_depth.npy")
    assert depth.min() >= 0.1 and np.corrcoef(disp.ravel(), 1 / depth.ravel())[0, 1] > 0.99   # a's depth, kept

    assert predict(ckpt, own / "a.png", own / "a_depth.png", "--out", tmp_path / "plain") == 0
    assert sorted(f.name for f in (tmp_path / "plain").glob("*.npy")) == ["a.npy", "a_depth.npy"]

    assert predict(ckpt, images / "land.png", own, video, "--every", "4", "--out", tmp_path / "mix") == 0
    mix = tmp_path / "mix"
    assert sorted(str(f.relative_to(mix)) for f in mix.rglob("*.npy")) == [
        "a.npy", "a_depth.npy", "clip/000000.npy", "clip/000004.npy", "clip/000008.npy", "land.npy"]

    (tmp_path / "file").write_text("x")
    assert predict(ckpt, images / "land.png", "--out", tmp_path / "file" / "out") == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "is a file, not a folder" in lines[0], lines


def test_corrupt_video_is_one_line(small_model, images, tmp_path):
    """FFmpeg's own complaints are silenced: the only stderr lines are kbr-predict's (a fresh process,
    as FFmpeg's log level is read once per process)."""
    import subprocess
    import sys

    (tmp_path / "bad.mp4").write_text("not a video")
    r = subprocess.run([sys.executable, "-m", "kbr.cli.predict", "--ckpt", str(small_model[0]),
                        str(tmp_path / "bad.mp4"), str(images / "land.png"), "--out", str(tmp_path / "out"),
                        "--width", str(W), "--height", str(H), "--no-progress"], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"kbr-predict: error: unreadable video '{tmp_path / 'bad.mp4'}' "
                                             "(OpenCV cannot open it)", "kbr-predict: 1 input(s) failed"], r.stderr
    assert (tmp_path / "out" / "land.npy").is_file()


def test_video_frames_every_and_fps(small_model, video, tmp_path):
    ckpt, depth, _ = small_model
    frames = decoded_frames(video)
    assert len(frames) == 12
    assert predict(ckpt, video, "--out", tmp_path / "every", "--every", "3", "--batch-size", "2") == 0
    written = sorted(p.name for p in (tmp_path / "every" / "clip").glob("*.npy"))
    assert written == ["000000.npy", "000003.npy", "000006.npy", "000009.npy"]
    for i in (0, 3, 6, 9):
        disp = np.load(tmp_path / "every" / "clip" / f"{i:06d}.npy")
        assert np.abs(disp - reference_disparity(depth, frames[i])).max() < 1e-6
        assert (tmp_path / "every" / "clip" / f"{i:06d}.png").is_file()
    assert predict(ckpt, video, "--out", tmp_path / "fps", "--fps", "2.5") == 0     # 10 fps -> every 4th
    assert sorted(p.stem for p in (tmp_path / "fps" / "clip").glob("*.npy")) == ["000000", "000004", "000008"]


def test_point_cloud_with_given_K_binary_and_ascii(small_model, images, tmp_path):
    ckpt = small_model[0]
    fx, fy, cx, cy = 80.0, 90.0, 40.0, 20.0
    for fmt in ([], ["--ply-ascii"]):
        out = tmp_path / ("ascii" if fmt else "binary")
        assert predict(ckpt, images / "land.png", "--out", out, "--ply", "--depth", "--K", f"{fx},{fy},{cx},{cy}",
                       *fmt) == 0
        header, v = read_ply(out / "land.ply")
        depth = np.load(out / "land_depth.npy").astype(np.float64)
        rgb = pil_rgb(images / "land.png")
        h, w = depth.shape
        assert len(v) == h * w == 50 * 75
        for i, j in [(0, 0), (10, 60), (49, 74)]:
            z = depth[i, j]
            expect = [(j - cx) / fx * z, (i - cy) / fy * z, z, *rgb[i, j]]
            assert np.allclose(v[i * w + j], expect, rtol=1e-5, atol=1e-5), (i, j)
        assert any("fx=80 fy=90 cx=40 cy=20 (given)" in line for line in header)


def test_metric_alignment(small_model, images, tmp_path):
    ckpt = small_model[0]
    assert predict(ckpt, images / "land.png", "--out", tmp_path / "plain", "--depth") == 0
    base = np.load(tmp_path / "plain" / "land_depth.npy").astype(np.float64)
    assert predict(ckpt, images / "land.png", "--out", tmp_path / "fixed", "--align", "2.5") == 0
    assert np.allclose(np.load(tmp_path / "fixed" / "land_depth.npy"), 2.5 * base, rtol=1e-6)

    # Sparse depth, a folder with one .npy and one 16-bit PNG: 3x and 0.5x the prediction on ~5 % of
    # the pixels, NaN/0 elsewhere (no measurement).
    sparse = tmp_path / "sparse"
    sparse.mkdir()
    rng = np.random.default_rng(0)
    mask = rng.random(base.shape) < 0.05
    s_npy = np.where(mask, 3 * base, np.nan)
    np.save(sparse / "land.npy", s_npy)
    pred_port = tmp_path / "plain_port"
    assert predict(ckpt, images / "port.png", "--out", pred_port, "--depth") == 0
    port = np.load(pred_port / "port_depth.npy").astype(np.float64)
    pmask = rng.random(port.shape) < 0.05
    cv2.imwrite(str(sparse / "port.png"), np.where(pmask, np.rint(0.5 * port * 256), 0).astype(np.uint16))
    out = tmp_path / "aligned"
    assert predict(ckpt, images / "land.png", images / "port.png", "--out", out, "--align", sparse) == 0
    items = json.loads((out / "kbr_predict.json").read_text())["items"]
    assert items["land"]["scale"] == pytest.approx(3.0, rel=1e-6)
    expected = np.median(np.rint(0.5 * port[pmask] * 256) / 256) / np.median(port[pmask])
    assert items["port"]["scale"] == pytest.approx(expected, rel=1e-9) and items["port"]["scale"] == pytest.approx(0.5, rel=0.05)
    assert np.allclose(np.load(out / "land_depth.npy"), 3 * base, rtol=1e-6)
    # One sparse file, for one image only.
    assert predict(ckpt, images / "land.png", "--out", tmp_path / "one", "--align", sparse / "land.npy") == 0
    assert np.allclose(np.load(tmp_path / "one" / "land_depth.npy"), 3 * base, rtol=1e-6)
    assert predict(ckpt, images / "land.png", images / "port.png", "--out", tmp_path / "two",
                   "--align", sparse / "land.npy") == 2
    # A missing sparse file fails that image only.
    assert predict(ckpt, images / "land.png", images / "odd.png", "--out", tmp_path / "miss", "--align", sparse) == 2
    assert (tmp_path / "miss" / "odd.npy").is_file() and (tmp_path / "miss" / "land_depth.npy").is_file()


def test_exif_focal_length(small_model, tmp_path, capsys):
    ckpt = small_model[0]
    exif = Image.Exif()
    exif[0xA405] = 28   # FocalLengthIn35mmFilm
    Image.fromarray(textured(60, 90, 4)).save(tmp_path / "cam.jpg", exif=exif.tobytes(), quality=95)
    Image.fromarray(textured(60, 90, 5)).save(tmp_path / "plain.jpg", quality=95)
    code = predict(ckpt, tmp_path / "cam.jpg", tmp_path / "plain.jpg", "--out", tmp_path / "out", "--ply")
    assert code == 2     # plain.jpg has neither EXIF nor --K: its point cloud fails, its disparity does not
    assert "no intrinsics for" in capsys.readouterr().err
    item = json.loads((tmp_path / "out" / "kbr_predict.json").read_text())["items"]["cam"]
    assert item["K_source"] == "exif" and item["K"] == pytest.approx([28 / 36 * 90, 28 / 36 * 90, 45, 30])
    assert (tmp_path / "out" / "plain.npy").is_file() and not (tmp_path / "out" / "plain.ply").exists()
    # FocalLength (mm) with the focal-plane resolution, in the Exif sub-IFD, file resized 2x from the sensor.
    e = Image.Exif()
    sub = e.get_ifd(0x8769)
    sub.update({0x920A: 4.0, 0xA20E: 250.0, 0xA20F: 250.0, 0xA210: 3, 0xA002: 180, 0xA003: 120})
    assert exif_intrinsics(e, 60, 90) == pytest.approx([4.0 * 25.0 * 0.5, 4.0 * 25.0 * 0.5, 45, 30])
    assert exif_intrinsics(Image.Exif(), 60, 90) is None


def test_learned_intrinsics_from_video_frames(small_model, video, tmp_path):
    ckpt, _, pose = small_model
    frames = decoded_frames(video)
    assert predict(ckpt, video, "--out", tmp_path / "out", "--every", "3", "--ply") == 0
    items = json.loads((tmp_path / "out" / "kbr_predict.json").read_text())["items"]
    # Pairs of consecutive kept frames (0, 3), (3, 6), (6, 9) at the network size, K rescaled to the
    # frame size (here equal), median over the pairs.
    x = [torch.from_numpy(frames[i].astype(np.float32) / 255).permute(2, 0, 1) for i in (0, 3, 6, 9)]
    with torch.no_grad():
        _, K = pose(torch.stack(x[:-1]), torch.stack(x[1:]))
    expect = np.median(torch.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], 1).double().numpy(), axis=0)
    for i in (0, 3, 6, 9):
        item = items[f"clip/{i:06d}"]
        assert item["K_source"] == "learned" and item["K"] == pytest.approx(expect.tolist(), rel=1e-5)
        assert len(read_ply(tmp_path / "out" / "clip" / f"{i:06d}.ply")[1]) == 64 * 96


def test_help_texts_state_defaults(capsys):
    from kbr.cli.aggregate import build_parser as aggregate_parser

    for parser in (build_parser(), aggregate_parser()):
        for action in parser._actions:
            if action.option_strings and action.dest != "help" and not action.required:
                assert action.help and "(default" in action.help, (parser.prog, action.dest)
            elif action.dest != "help":
                assert action.help, (parser.prog, action.dest)


# --- CLI quality of the dataset tools ------------------------------------------------------------
def test_dataset_tool_options_have_help_with_defaults(capsys):
    from kbr.cli.prepare import main as prepare_main
    from kbr.cli.slowtv import main as slowtv_main

    for tool, argv in ((slowtv_main, ["build", "--help"]), (prepare_main, ["slowtv", "--help"])):
        with pytest.raises(SystemExit):
            tool(argv)
        text = capsys.readouterr().out
        options = [o for o in text.split() if o.startswith("--") and o != "--help"]
        assert options, text
        # Every option's help says what it does; optional ones give their default.
        blocks = text.split("\n  --")[1:]
        for block in blocks:
            name = block.split()[0]
            if name not in ("help", "videos", "out", "root"):
                assert "(default:" in " ".join(block.split()), name


def test_prepare_keeps_the_native_frame_size_by_default(tmp_path):
    from kbr.cli.prepare import main as prepare_main

    root = tmp_path / "slow_tv"
    (root / "splits").mkdir(parents=True)
    (root / "splits" / "train_files.txt").write_text("00000 0000000000\n")
    seq = root / "00000"
    seq.mkdir()
    for i in range(2):
        cv2.imwrite(str(seq / f"{i:010d}.png"), textured(72, 128, i))
    K = np.array([[100.0, 0, 64, 0], [0, 100, 36, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.savetxt(seq / "intrinsics.txt", K)
    assert prepare_main(["slowtv", "--root", str(root), "--out", str(tmp_path / "jpg"), "--workers", "1"]) == 0
    out = tmp_path / "jpg" / "00000"
    assert cv2.imread(str(out / "0000000001.jpg")).shape == (72, 128, 3)
    assert np.allclose(np.loadtxt(out / "intrinsics.txt"), K)
    assert prepare_main(["slowtv", "--root", str(root), "--out", str(tmp_path / "small"), "--shape", "36", "64",
                         "--workers", "1"]) == 0
    assert cv2.imread(str(tmp_path / "small" / "00000" / "0000000000.jpg")).shape == (36, 64, 3)
    assert np.allclose(np.loadtxt(tmp_path / "small" / "00000" / "intrinsics.txt")[:2, :3],
                       [[50, 0, 32], [0, 50, 18]])


def test_video_point_cloud_without_any_intrinsics_fails_once(video, tmp_path, capsys):
    from kbr.checkpoints import to_official_checkpoint

    torch.save(to_official_checkpoint(*official_nets(learn_K=False)), tmp_path / "no_K.ckpt")
    assert predict(tmp_path / "no_K.ckpt", video, "--out", tmp_path / "out", "--every", "4", "--ply") == 2
    err = capsys.readouterr().err.splitlines()
    assert sum("does not learn K" in line for line in err) == 1, err
    assert sorted(p.name for p in (tmp_path / "out" / "clip").glob("*.npy")) == ["000000.npy", "000004.npy",
                                                                                 "000008.npy"]
