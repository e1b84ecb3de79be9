"""A tiny, format-exact ``$KBR_DATA_DIR``: every dataset the project reads, in its own on-disk layout.

``make_data_dir(root)`` writes under ``root`` (the folder to use as ``KBR_DATA_DIR``)::

    kitti_raw_sync/<date>/calib_cam_to_cam.txt                       (K_0X, P_rect_0X, ... of the stored size)
    kitti_raw_sync/<date>/<date>_drive_<id>_sync/image_0{2,3}/data/<frame:010d>.png
    kitti_depth_annotated/{train,val}/<drive>_sync/proj_depth/groundtruth/image_0{2,3}/<frame:010d>.png
    MannequinChallenge/{train,val,test}/<seq>/<frame:05d>.jpg, <seq>/calibration.txt, test: <frame:05d>.npy
    slow_tv/<seq>/<frame:010d>.png, <seq>/intrinsics.txt, slow_tv/categories.txt,
    slow_tv/splits/{all,natural,driving,underwater,<seq>}/{train,val}_files.txt   (kbr-slowtv build's layout)
    syns_patches/   DDAD/   Sintel/training/   DIODE/   NYUD_v2/   TUM_RGBD/        (conf/eval/*.yaml roots)
    .complete

The training loaders (kbr.data.base.VideoDataset.read_split) and the KITTI/Mannequin/Sintel/TUM
evaluation loaders read the split files shipped in kbr/data/splits and refuse a split naming a frame
absent on disk (KITTI's evaluation when it exports the targets), so every frame those splits name
exists here: KITTI drives hold frames 0..<last listed> of both cameras (as the raw download),
Mannequin sequences every frame from their first to their last listed one. To stay small and fast
these ~220k frames are hard links to a few tiny encoded images per size (a copy where the
filesystem refuses links): a test must not modify a frame in place. The datasets whose split lives
in the data folder (SlowTV, SYNS, DIODE, NYUD, DDAD) hold a handful of frames. DDAD and DIODE
indoors are eval_fixtures' makers; the eval_fixtures KITTI/Sintel/TUM makers write their own split
files instead of covering the shipped ones, make_syns full-size patches and make_nyud 48 x 64
frames (the NYU-D crop needs 480 x 640), so those have their own makers here, in the same formats.

Idempotent and safe across processes: the first caller builds under a lock (``root/.build.lock``)
into a hidden temporary folder, moves the datasets in and writes ``root/.complete`` last; other
callers wait on the lock and find the marker.

    python tests/doc_fixtures.py OUT_DIR        # build from the command line
"""
from __future__ import annotations

import os
import shutil
import sys
import time
import uuid
import zlib
from pathlib import Path

import cv2
import numpy as np

try:
    from eval_fixtures import _png, make_ddad, make_diode, write_cam, write_dpt
except ImportError:   # imported as tests.doc_fixtures, or tests/ not on sys.path
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from eval_fixtures import _png, make_ddad, make_diode, write_cam, write_dpt

VERSION = "doc_fixtures 3"
SPLITS = Path(__file__).resolve().parents[1] / "kbr" / "data" / "splits"
POOL = 10   # distinct images per stored size; frame n links to image n % POOL

# KITTI raw, per recording date: stored (h, w) (the real size / 6) and the real calibration's
# rectified focal length, principal point and P_rect_02 translation (full resolution).
KITTI_DATES = {
    "2011_09_26": ((62, 207), (1242, 375), (7.215377e+02, 6.095593e+02, 1.728540e+02, 4.485728e+01)),
    "2011_09_28": ((62, 204), (1224, 370), (7.070493e+02, 6.040814e+02, 1.805066e+02, 4.575831e+01)),
    "2011_09_29": ((62, 206), (1238, 374), (7.183351e+02, 6.003891e+02, 1.815122e+02, 4.450382e+01)),
    "2011_09_30": ((62, 204), (1226, 370), (7.070912e+02, 6.018873e+02, 1.831104e+02, 4.688783e+01)),
    "2011_10_03": ((63, 207), (1241, 376), (7.188560e+02, 6.071928e+02, 1.852157e+02, 4.538225e+01)),
}
MC_SHAPES = ((72, 128), (54, 96))      # 720p and 540p videos, scaled by 1/10
SLOWTV_SHAPE = (72, 128)
SLOWTV_CATEGORIES = ("Natural", "Driving", "Underwater", "Natural")
SYNS_SHAPE = (63, 207)                 # 376 x 1242 / 6
SINTEL_SHAPE = (44, 104)               # 436 x 1024 / 10
TUM_SHAPE = (48, 64)                   # 480 x 640 / 10
NYUD_SHAPE = (480, 640)                # full size: the NYU-D border crop is defined on 480 x 640


# --- helpers ---------------------------------------------------------------------------------
def _texture(h: int, w: int, seed: int, shift: int = 2) -> list[np.ndarray]:
    """POOL frames (h, w, 3) RGB of one smooth random texture panned by ``shift`` px per frame."""
    rng = np.random.default_rng(seed)
    wide = w + shift * POOL
    small = rng.uniform(0, 255, (max(2, h // 4), max(2, wide // 4), 3)).astype(np.float32)
    tex = cv2.resize(small, (wide, h), interpolation=cv2.INTER_CUBIC)
    tex += rng.normal(0, 12, tex.shape).astype(np.float32)         # fine detail for the photometric loss
    tex = np.clip(tex, 0, 255).astype(np.uint8)
    return [np.ascontiguousarray(tex[:, k * shift: k * shift + w]) for k in range(POOL)]


def _encode(img: np.ndarray, ext: str) -> bytes:
    ok, buf = cv2.imencode(ext, img if img.ndim == 2 else img[..., ::-1])
    assert ok, ext
    return buf.tobytes()


class _Linker:
    """Writes each distinct file once (in a pool folder) and hard-links every other copy to it;
    falls back to copying where links fail (link count limit, filesystems without hard links)."""

    def __init__(self, pool_dir: Path):
        self.pool_dir = pool_dir
        pool_dir.mkdir(parents=True)
        self.sources: dict[str, str] = {}
        self.made_dirs: set[str] = set()

    def source(self, key: str, data: bytes) -> str:
        if key not in self.sources:
            p = str(self.pool_dir / f"{len(self.sources):05d}")
            with open(p, "wb") as f:
                f.write(data)
            self.sources[key] = p
        return self.sources[key]

    def place(self, key: str, dst: str) -> None:
        d = os.path.dirname(dst)
        if d not in self.made_dirs:
            os.makedirs(d, exist_ok=True)
            self.made_dirs.add(d)
        try:
            os.link(self.sources[key], dst)
        except OSError:
            shutil.copyfile(self.sources[key], dst)
            self.sources[key] = dst    # a fresh inode for the following links

    def close(self) -> None:
        shutil.rmtree(self.pool_dir)   # the links keep the data


def _split_rows(path: Path) -> list[list[str]]:
    return [ln.split() for ln in path.read_text().splitlines() if ln.strip()]


def _npy_bytes(a: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


# --- KITTI raw synced + improved ground truth ----------------------------------------------------
def _kitti_calib(date: str) -> str:
    """A calib_cam_to_cam.txt of the raw download, its pixel quantities scaled to the stored size."""
    (h, w), (W, H), (f, cx, cy, tx) = KITTI_DATES[date]
    sx, sy = w / W, h / H
    fmt = lambda vals: " ".join(f"{v:.6e}" for v in vals)   # noqa: E731
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for cam, (ku, baseline) in enumerate([(9.842439e+02, 0.0), (9.895267e+02, -0.537), (9.597910e+02, 0.06),
                                          (9.037596e+02, -0.475)]):
        K = [ku * sx, 0, 6.9e+02 * sx, 0, ku * 0.997 * sy, 2.33e+02 * sy, 0, 0, 1]
        P = [f * sx, 0, cx * sx, (tx if cam == 2 else baseline * f) * sx,
             0, f * sy, cy * sy, 2.163791e-01 * sy, 0, 0, 1, 2.745884e-03]
        lines += [f"S_0{cam}: {fmt([1392 * sx, 512 * sy])}", f"K_0{cam}: {fmt(K)}",
                  f"D_0{cam}: {fmt([-3.728755e-01, 2.037299e-01, 2.219027e-03, 1.383707e-03, -7.233722e-02])}",
                  f"R_0{cam}: {fmt([1, 0, 0, 0, 1, 0, 0, 0, 1])}", f"T_0{cam}: {fmt([baseline, 0, 0])}",
                  f"S_rect_0{cam}: {fmt([w, h])}", f"R_rect_0{cam}: {fmt([1, 0, 0, 0, 1, 0, 0, 0, 1])}",
                  f"P_rect_0{cam}: {fmt(P)}"]
    return "\n".join(lines) + "\n"


def make_kitti_raw(root: Path, depth_root: Path, linker: _Linker) -> None:
    """Every drive of the shipped KITTI splits, frames 0..last listed, both cameras; improved ground
    truth (uint16 PNG, metres x 256, sparse) for every test frame of eigen_zhou and eigen_benchmark."""
    last: dict[str, int] = {}
    tests: set[tuple[str, int]] = set()
    for split_file in sorted((SPLITS / "kitti_raw_sync").glob("*/*_files.txt")):
        for drive, frame, _side in _split_rows(split_file):
            last[drive] = max(last.get(drive, 0), int(frame))
            if split_file.name == "test_files.txt":
                tests.add((drive, int(frame)))
    for k, date in enumerate(KITTI_DATES):
        (h, w), _, _ = KITTI_DATES[date]
        for i, img in enumerate(_texture(h, w, seed=100 + k, shift=3)):
            linker.source(f"kitti/{date}/{i}", _encode(img, ".png"))
        for i in range(4):
            depth = np.zeros((h, w), np.uint16)
            rows = np.arange(h // 3, h)[:, None]
            depth[h // 3:, (i % 3)::3] = np.uint16(256 * (4.0 + 60.0 * (h - rows) / h + i))   # nearer at the bottom
            linker.source(f"kitti_gt/{date}/{i}", _encode(depth, ".png"))
    dates = set()
    for drive, n in sorted(last.items()):
        date = drive.split("/")[0]
        dates.add(date)
        for cam in ("image_02", "image_03"):
            base = f"{root}/{drive}/{cam}/data/"
            for f in range(n + 1):
                linker.place(f"kitti/{date}/{f % POOL}", f"{base}{f:010d}.png")
    for date in sorted(dates):
        (root / date / "calib_cam_to_cam.txt").write_text(_kitti_calib(date))
    for drive, f in sorted(tests):
        date, name = drive.split("/")
        part = "train" if zlib.crc32(name.encode()) % 3 == 0 else "val"   # the download splits drives in two
        for cam in ("image_02", "image_03"):
            linker.place(f"kitti_gt/{date}/{f % 4}",
                         f"{depth_root}/{part}/{name}/proj_depth/groundtruth/{cam}/{f:010d}.png")


# --- Mannequin Challenge -----------------------------------------------------------------------------
def _mc_shape(seq: str) -> tuple[int, int]:
    return MC_SHAPES[1] if zlib.crc32(seq.encode()) % 4 == 0 else MC_SHAPES[0]


def _mc_calibration(seq: str, first: int, n: int) -> str:
    """``n offset``, then per frame: crop ``y_min y_max x_min x_max``, ``fx fy cx cy``, R (3 rows), t."""
    h, w = _mc_shape(seq)
    f = w * (0.8 + (zlib.crc32(seq.encode()) % 100) / 250)
    head = f"0 {h} 0 {w}\n{f:.6f} {f:.6f} {w / 2:.6f} {h / 2:.6f}\n" \
           "1.000000 0.000000 0.000000\n0.000000 1.000000 0.000000\n0.000000 0.000000 1.000000\n"
    return f"{n} {first}\n" + "".join(f"{head}0.000000 0.000000 {0.01 * i:.6f}\n" for i in range(n))


def make_mannequin(root: Path, linker: _Linker) -> None:
    """Every frame between the first and last listed frame of each sequence of the shipped
    train/val/test splits; COLMAP depth (float32 .npy, 0 = invalid) for the test frames."""
    for k, (h, w) in enumerate(MC_SHAPES):
        for i, img in enumerate(_texture(h, w, seed=200 + k, shift=2)):
            linker.source(f"mc/{h}/{i}", _encode(img, ".jpg"))
        for i in range(3):
            depth = np.linspace(1.5 + i, 8.0 + i, h * w, dtype=np.float32).reshape(h, w)
            depth[: h // 6] = 0                                  # unreconstructed background
            linker.source(f"mc_depth/{h}/{i}", _npy_bytes(depth))
    for mode in ("train", "val", "test"):
        spans: dict[str, list[int]] = {}
        listed: dict[str, list[int]] = {}
        for seq, stem in _split_rows(SPLITS / "mannequin" / f"{mode}_files.txt"):
            s = spans.setdefault(seq, [int(stem), int(stem)])
            s[0], s[1] = min(s[0], int(stem)), max(s[1], int(stem))
            listed.setdefault(seq, []).append(int(stem))
        for seq, (first, lst) in spans.items():
            h, _ = _mc_shape(seq)
            base = f"{root}/{mode}/{seq}/"
            for f in range(first, lst + 1):
                linker.place(f"mc/{h}/{f % POOL}", f"{base}{f:05d}.jpg")
            with open(f"{base}calibration.txt", "w") as fh:
                fh.write(_mc_calibration(seq, first, lst - first + 1))
            if mode == "test":
                for f in listed[seq]:
                    linker.place(f"mc_depth/{h}/{f % 3}", f"{base}{f:05d}.npy")


# --- SlowTV --------------------------------------------------------------------------------------------
def make_slowtv(root: Path) -> None:
    """The layout ``kbr-slowtv build`` writes: frames numbered at the extraction rate (the first 40
    of every 50 samples kept), one COLMAP-like K per sequence, categories, splits per category
    (its own ``write_splits``: the last 10% of a sequence for validation, after a gap)."""
    from kbr.slowtv.builder import BuildConfig, kept, write_splits

    cfg = BuildConfig(keep=40, every=50, val_fraction=0.1, val_gap=10)
    h, w = SLOWTV_SHAPE
    seqs = [f"{i:05d}" for i in range(len(SLOWTV_CATEGORIES))]
    for i, seq in enumerate(seqs):
        d = root / seq
        d.mkdir(parents=True)
        frames = [n for n in range(3 * cfg.every) if kept(n, cfg.keep, cfg.every)]
        # One panned texture per sequence, long enough for every sample.
        rng = np.random.default_rng(300 + i)
        wide = w + 2 * (frames[-1] + 1)
        tex = cv2.resize(rng.uniform(0, 255, (h // 4, wide // 4, 3)).astype(np.float32), (wide, h),
                         interpolation=cv2.INTER_CUBIC)
        tex = np.clip(tex + rng.normal(0, 12, tex.shape), 0, 255).astype(np.uint8)
        for n in frames:
            assert cv2.imwrite(str(d / f"{n:010d}.png"), np.ascontiguousarray(tex[:, 2 * n: 2 * n + w, ::-1]))
        (d / ".frames_done").write_text(f"{len(frames)}\n")
        K = np.eye(4)
        K[0, 0] = K[1, 1] = w * (0.9 + 0.05 * i)
        K[0, 2], K[1, 2] = (w - 1) / 2 + i, (h - 1) / 2 - i
        (d / "intrinsics.txt").write_text("\n".join(" ".join(f"{v:.6f}" for v in row) for row in K) + "\n")
    write_splits(root, seqs, list(SLOWTV_CATEGORIES), cfg)


# --- evaluation-only datasets ------------------------------------------------------------------------
def make_syns_full(root: Path) -> None:
    """SYNS-Patches (val: two scenes, test: one), the official download's layout at 1/6 of the
    376 x 1242 patch size (the loader scales the virtual camera). Not eval_fixtures.make_syns: its
    full-size dense maps make the smoke run's point-cloud metrics take minutes per image."""
    h, w = SYNS_SHAPE
    splits = {"val": [], "test": []}
    for scene, cat, mode, n in (("01", "Urban: Residential", "val", 1), ("07", "Natural - Woodland", "val", 1),
                                ("03", "Industry: Warehouse", "test", 2)):
        d = root / scene
        for i in range(n):
            stem = f"{i:02d}"
            _png(d / "images" / f"{stem}.png", _texture(h, w, seed=700 + 10 * int(scene) + i)[0])
            rows = np.arange(h, dtype=np.float32)[:, None]
            depth = np.broadcast_to(80.0 / (1.0 + np.maximum(rows - h / 3, 0)), (h, w)).astype(np.float32)
            depth[h // 3:, w // 2: w // 2 + w // 6] = 6.0 + i           # an object in front of the ground
            depth[: h // 4] = np.nan if scene == "07" else 0.0          # sky: no LiDAR return
            (d / "depths").mkdir(parents=True, exist_ok=True)
            np.save(d / "depths" / f"{stem}.npy", depth)
            edge = np.zeros((h, w), np.uint8)
            edge[h // 3:, [w // 2 - 1, w // 2 + w // 6]] = 255
            edge[h // 4 - 1] = 255
            _png(d / "edges" / f"{stem}.png", edge)
            splits[mode].append(f"{scene} {stem}.png")
        (d / f"{scene}.txt").write_text(f"Scene {scene}\nScene Category: {cat}\nLocation: n/a\n", encoding="latin-1")
    (root / "splits").mkdir(parents=True)
    for mode, lines in splits.items():
        (root / "splits" / f"{mode}_files.txt").write_text("\n".join(lines) + "\n")


def make_sintel_full(root: Path, linker: _Linker) -> None:
    """MPI Sintel training set: every frame of the shipped split (final pass, .dpt depth, .cam)."""
    h, w = SINTEL_SHAPE
    rows = _split_rows(SPLITS / "sintel" / "train_files.txt")
    for k, scene in enumerate(sorted({s for s, _ in rows})):
        for i, img in enumerate(_texture(h, w, seed=400 + k, shift=2)[:4]):
            linker.source(f"sintel/{scene}/png/{i}", _encode(img, ".png"))
            tmp = linker.pool_dir / "tmp"
            write_dpt(tmp, np.linspace(1.0 + k, 40.0 + i, h * w, dtype=np.float32).reshape(h, w))
            linker.source(f"sintel/{scene}/dpt/{i}", tmp.read_bytes())
            write_cam(tmp, np.array([[109.1 + k, 0, 51.5], [0, 109.1 + k, 21.5], [0, 0, 1]]))
            linker.source(f"sintel/{scene}/cam/{i}", tmp.read_bytes())
            tmp.unlink()
    for scene, stem in rows:
        i = int(stem.split("_")[1]) % 4
        linker.place(f"sintel/{scene}/png/{i}", f"{root}/training/final/{scene}/{stem}.png")
        linker.place(f"sintel/{scene}/dpt/{i}", f"{root}/training/depth/{scene}/{stem}.dpt")
        linker.place(f"sintel/{scene}/cam/{i}", f"{root}/training/camdata_left/{scene}/{stem}.cam")


def make_diode_full(root: Path) -> None:
    """DIODE val: eval_fixtures.make_diode (indoors, with the devkit list) plus outdoor scans."""
    make_diode(root)
    h, w = 24, 32
    rels = []
    for scene, scan, n in (("scene_00022", "scan_00195", 0), ("scene_00023", "scan_00197", 4)):
        stem = f"{scene[-5:]}_{scan[-5:]}_outdoor_000_{n:03d}"
        d = root / "val" / "outdoor" / scene / scan
        _png(d / f"{stem}.png", np.random.default_rng(n).integers(0, 255, (h, w, 3), dtype=np.uint8))
        depth = np.full((h, w, 1), 25.0 + n, np.float32)
        depth[h // 2:, :, 0] = 8.0
        mask = np.ones((h, w), np.float32)
        mask[:5] = 0                                          # sky
        depth[:5] = 0
        np.save(d / f"{stem}_depth.npy", depth)
        np.save(d / f"{stem}_depth_mask.npy", mask)
        rels.append(f"val/outdoor/{scene}/{scan}/{stem}.png")
    (root / "data_list" / "val_outdoor.csv").write_text(
        "".join(f"{r},{r[:-4]}_depth.npy,{r[:-4]}_depth_mask.npy\n" for r in rels))


def make_nyud_full(root: Path, n: int = 4, test=(3, 1, 4)) -> None:
    """NYU Depth v2 at its real 480 x 640 (the NYU-D border crop needs it): the labelled .mat
    (MATLAB v7.3 = HDF5, column-major) and splits.mat (1-based indices)."""
    import h5py
    from scipy.io import savemat

    root.mkdir(parents=True)
    h, w = NYUD_SHAPE
    imgs = np.stack([_texture(h, w, seed=500 + i)[0] for i in range(n)])
    depths = np.stack([np.full((h, w), 1.0 + i, np.float32) + np.linspace(0, 3, w, dtype=np.float32) for i in range(n)])
    with h5py.File(root / "nyu_depth_v2_labeled.mat", "w") as f:
        f.create_dataset("images", data=imgs.transpose(0, 3, 2, 1))
        f.create_dataset("depths", data=depths.transpose(0, 2, 1))
    savemat(root / "splits.mat", {"testNdxs": np.array(test, np.float64)[:, None],
                                  "trainNdxs": np.array([2], np.float64)[:, None]})


def make_tum_full(root: Path, linker: _Linker) -> None:
    """TUM RGB-D: every pair of the shipped split, rgb/ and depth/ (uint16, metres x 5000) plus the
    sequences' rgb.txt / depth.txt lists."""
    h, w = TUM_SHAPE
    rows = _split_rows(SPLITS / "tum" / "test_files.txt")
    for i, img in enumerate(_texture(h, w, seed=600, shift=1)):
        linker.source(f"tum/rgb/{i}", _encode(img, ".png"))
        depth = np.full((h, w), 5000 * (1.2 + 0.1 * i), np.uint16)
        depth[:, : w // 4] = 5000 * 3
        depth[0] = 0                                          # no Kinect return
        linker.source(f"tum/depth/{i}", _encode(depth, ".png"))
    lists: dict[str, tuple[list[str], list[str]]] = {}
    for k, (seq, rgb, dep) in enumerate(rows):
        linker.place(f"tum/rgb/{k % POOL}", f"{root}/{seq}/{rgb}")
        linker.place(f"tum/depth/{k % POOL}", f"{root}/{seq}/{dep}")
        r, d = lists.setdefault(seq, ([], []))
        r.append(f"{Path(rgb).stem} {rgb}")
        d.append(f"{Path(dep).stem} {dep}")
    for seq, (r, d) in lists.items():
        (root / seq / "rgb.txt").write_text(f"# color images\n# file: '{seq}.bag'\n# timestamp filename\n"
                                            + "\n".join(r) + "\n")
        (root / seq / "depth.txt").write_text(f"# depth maps\n# file: '{seq}.bag'\n# timestamp filename\n"
                                              + "\n".join(d) + "\n")


# --- the whole data folder ---------------------------------------------------------------------------
def _build(out: Path) -> None:
    linker = _Linker(out / ".pool")
    make_kitti_raw(out / "kitti_raw_sync", out / "kitti_depth_annotated", linker)
    make_mannequin(out / "MannequinChallenge", linker)
    make_sintel_full(out / "Sintel", linker)
    make_tum_full(out / "TUM_RGBD", linker)
    linker.close()
    make_slowtv(out / "slow_tv")
    make_syns_full(out / "syns_patches")
    make_ddad(out / "DDAD")
    make_diode_full(out / "DIODE")
    make_nyud_full(out / "NYUD_v2")


def make_data_dir(root: Path) -> Path:
    """Build (once) the tiny data folder under ``root`` and return ``root`` (use it as KBR_DATA_DIR)."""
    from kbr.io import atomic_write_text, file_lock

    root = Path(root)
    marker = root / ".complete"
    if marker.is_file() and marker.read_text().strip() == VERSION:
        return root
    root.mkdir(parents=True, exist_ok=True)
    with file_lock(root / ".build"):
        if marker.is_file() and marker.read_text().strip() == VERSION:
            return root                       # built by another process while we waited
        for stale in root.glob(".tmp-*"):     # interrupted builds (we hold the lock: nobody else is building)
            shutil.rmtree(stale, ignore_errors=True)
        marker.unlink(missing_ok=True)
        tmp = root / f".tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            _build(tmp)
            for child in sorted(tmp.iterdir()):
                dst = root / child.name
                if dst.is_dir():
                    shutil.rmtree(dst)        # a half-moved or older build
                os.replace(child, dst)
            atomic_write_text(marker, VERSION + "\n")
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return root


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python tests/doc_fixtures.py OUT_DIR")
    t0 = time.time()
    out = make_data_dir(Path(sys.argv[1]))
    print(f"{out} ready in {time.time() - t0:.1f}s")
