"""SlowTV dataset builder. Every step skips what is already done and writes atomically.

    <out>/videos/<seq>.mp4            downloaded videos (URL lists only)
    <out>/<seq>/<frame:010d>.png      kept frames, numbered at the extraction rate (gaps between chunks)
    <out>/<seq>/intrinsics.txt        4x4 K from COLMAP (one shared camera)
    <out>/categories.txt              one category per sequence, in order
    <out>/splits/{all,<category>,<seq>}/{train,val}_files.txt
"""
from __future__ import annotations

import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from kbr.io import atomic_output, atomic_write_text

log = logging.getLogger(__name__)
VIDEO_EXTS = (".mp4", ".mkv", ".webm", ".mov", ".avi")


class BuildError(RuntimeError):
    """A step that cannot succeed for a sequence (undecodable video, COLMAP failing everywhere)."""


@dataclass
class BuildConfig:
    fps: float = 10.0
    trim_s: float = 300.0
    keep: int = 100
    every: int = 250
    colmap_frames: int = 200
    colmap_attempts: int = 3
    min_registered: float = 0.5   # fraction of the COLMAP frames a reconstruction must register
    val_fraction: float = 0.1
    val_gap: int = 100


# --- 1. videos ---------------------------------------------------------------------------------
def list_videos(videos: str | Path, out: Path) -> list[tuple[str, Path, str | None]]:
    """(seq, local path, url or None) per sequence, in sequence order."""
    videos = Path(videos)
    if videos.is_dir():
        files = sorted(p for p in videos.iterdir() if p.suffix.lower() in VIDEO_EXTS)
        if not files:
            raise FileNotFoundError(f"no video files ({', '.join(VIDEO_EXTS)}) in '{videos}'")
        return [(f"{i:05d}", f, None) for i, f in enumerate(files)]
    if not videos.is_file():
        raise FileNotFoundError(f"--videos '{videos}' is neither a URL list file nor a folder of videos")
    urls = [ln.strip() for ln in videos.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    return [(f"{i:05d}", out / "videos" / f"{i:05d}.mp4", u) for i, u in enumerate(urls)]


def download(url: str, dest: Path) -> Path:
    """720p video-only download with yt-dlp; resumable (.part files are continued)."""
    if dest.is_file():
        return dest
    try:
        import yt_dlp
    except ImportError as e:
        raise BuildError("downloading needs yt-dlp: pip install yt-dlp (or pass a folder of local videos)") from e
    dest.parent.mkdir(parents=True, exist_ok=True)
    opts = {"format": "bv*[height<=720][ext=mp4]/bv*[height<=720]", "outtmpl": str(dest.with_suffix(".dl.%(ext)s")),
            "continuedl": True, "quiet": True, "noprogress": False, "retries": 3}
    try:
        with yt_dlp.YoutubeDL(opts) as ydl:
            ydl.download([url])
    except Exception as e:  # noqa: BLE001 - yt-dlp raises many types
        raise BuildError(f"could not download '{url}' ({type(e).__name__}: {e}); are you online? "
                         "Re-running resumes the download.") from e
    got = sorted(dest.parent.glob(dest.stem + ".dl.*"))
    got = [g for g in got if not g.name.endswith(".part")]
    if not got:
        raise BuildError(f"yt-dlp finished but wrote no file for '{url}'")
    os.replace(got[0], dest)
    return dest


# --- 2. frames ---------------------------------------------------------------------------------
def kept(n: int, keep: int, every: int) -> bool:
    return n % every < keep


def extract_frames(video: Path, seq_dir: Path, cfg: BuildConfig, progress: bool = True) -> list[str]:
    """Sample the video at ``cfg.fps`` after trimming ``trim_s`` at both ends; keep the first
    ``keep`` of every ``every`` samples, named by their sample number. Returns the kept stems."""
    done = seq_dir / ".frames_done"
    if done.is_file():
        return sorted(p.stem for p in seq_dir.glob("*.png"))
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise BuildError(f"cannot open or decode video '{video}'")
    src_fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    n_src = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    if src_fps <= 0 or n_src <= 0:
        raise BuildError(f"video '{video}' reports no frame rate or frame count")
    duration = n_src / src_fps
    start, end = cfg.trim_s, duration - cfg.trim_s
    if end <= start:
        raise BuildError(f"video '{video}' lasts {duration:.1f}s: nothing left after trimming {cfg.trim_s}s at each end")
    seq_dir.mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    n_samples = int(np.floor((end - start) * cfg.fps))
    bar = tqdm(total=n_samples, desc=f"frames {seq_dir.name}", disable=not progress)
    stems, sample, i_src = [], 0, 0
    while sample < n_samples:
        ok, frame = cap.read()
        if not ok:
            break
        t = i_src / src_fps
        i_src += 1
        target = start + sample / cfg.fps
        if t + 0.5 / src_fps < target:      # not yet at the next sample time
            continue
        if kept(sample, cfg.keep, cfg.every):
            stem = f"{sample:010d}"
            path = seq_dir / f"{stem}.png"
            if not path.is_file():
                with atomic_output(path, keep_suffix=True) as tmp:
                    if not cv2.imwrite(str(tmp), frame):
                        raise BuildError(f"could not write '{path}'")
            stems.append(stem)
        sample += 1
        bar.update()
    bar.close()
    cap.release()
    if not stems:
        raise BuildError(f"no frame could be decoded from '{video}'")
    if sample < n_samples:
        log.warning("video '%s' ended early: %d of %d samples decoded", video, sample, n_samples)
    done.write_text(f"{len(stems)}\n")
    return stems


# --- 3. intrinsics -----------------------------------------------------------------------------
def colmap_intrinsics(frames: list[Path], work: Path, min_registered: float = 0.5) -> np.ndarray | None:
    """Focal length and principal point of one shared SIMPLE_RADIAL camera, or None on failure."""
    import pycolmap

    if work.exists():
        shutil.rmtree(work)
    (work / "images").mkdir(parents=True)
    for f in frames:
        os.symlink(f.resolve(), work / "images" / f.name)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    db = work / "database.db"
    pycolmap.extract_features(db, work / "images", camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader)
    pycolmap.match_sequential(db)
    maps = pycolmap.incremental_mapping(db, work / "images", work / "sparse")
    if not maps:
        return None
    best = max(maps.values(), key=lambda m: m.num_reg_images())
    if best.num_reg_images() < min_registered * len(frames):
        return None
    cam = next(iter(best.cameras.values()))
    f, cx, cy = cam.params[:3]
    prior = 1.2 * max(cam.width, cam.height)   # COLMAP's initial focal without EXIF data
    if abs(f / prior - 1) < 0.01:
        log.warning("COLMAP left the focal length at its prior (%.1f px): not constrained by these frames", f)
        return None
    K = np.eye(4)
    # The radial coefficient is not part of K: the skew slots stay 0.
    K[0, 0] = K[1, 1] = f
    K[0, 2], K[1, 2] = cx, cy
    return K


def estimate_intrinsics(seq_dir: Path, stems: list[str], cfg: BuildConfig) -> np.ndarray:
    out = seq_dir / "intrinsics.txt"
    if out.is_file():
        return np.loadtxt(out)
    n = min(cfg.colmap_frames, len(stems))
    starts = np.linspace(0, len(stems) - n, num=max(1, cfg.colmap_attempts)).astype(int)
    starts = list(dict.fromkeys([len(stems) // 2 - n // 2 if len(stems) > n else 0, *starts.tolist()]))[: cfg.colmap_attempts]
    for attempt, s in enumerate(starts, 1):
        frames = [seq_dir / f"{st}.png" for st in stems[s:s + n]]
        with tempfile.TemporaryDirectory(prefix=f"colmap_{seq_dir.name}_") as tmp:
            K = colmap_intrinsics(frames, Path(tmp) / "work", cfg.min_registered)
        if K is not None:
            atomic_write_text(out, "\n".join(" ".join(f"{v:.6f}" for v in row) for row in K) + "\n")
            log.info("%s: COLMAP focal %.2f px (attempt %d)", seq_dir.name, K[0, 0], attempt)
            return K
        log.warning("%s: COLMAP attempt %d (frames %s..) failed; trying another start", seq_dir.name, attempt, stems[s])
    raise BuildError(f"COLMAP could not estimate the intrinsics of '{seq_dir}' in {len(starts)} attempts")


# --- 4. splits ---------------------------------------------------------------------------------
def write_splits(out: Path, seqs: list[str], categories: list[str], cfg: BuildConfig) -> None:
    groups: dict[str, dict[str, list[str]]] = {}
    for seq, cat in zip(seqs, categories):
        stems = sorted(p.stem for p in (out / seq).glob("*.png"))
        n_val = max(1, int(round(cfg.val_fraction * len(stems))))
        val = stems[len(stems) - n_val:]
        train = stems[: max(0, len(stems) - n_val - cfg.val_gap)]
        for g in ("all", cat.lower(), seq):
            for mode, lst in (("train", train), ("val", val)):
                groups.setdefault(g, {}).setdefault(mode, []).extend(f"{seq} {s}" for s in lst)
    for g, modes in groups.items():
        d = out / "splits" / g
        d.mkdir(parents=True, exist_ok=True)
        for mode, lines in modes.items():
            atomic_write_text(d / f"{mode}_files.txt", "\n".join(lines) + ("\n" if lines else ""))
    atomic_write_text(out / "categories.txt", "\n".join(categories) + "\n")


def build(videos: str | Path, out: str | Path, cfg: BuildConfig | None = None,
          category_file: str | Path | None = None, progress: bool = True) -> dict[str, str]:
    """Run every step for every sequence; a failing sequence is logged and skipped, not fatal.
    Returns {seq: 'ok' | error message}."""
    cfg = cfg or BuildConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    entries = list_videos(videos, out)
    cats = ["Natural"] * len(entries)
    if category_file:
        lines = [ln.strip() for ln in Path(category_file).read_text().splitlines() if ln.strip()]
        if len(lines) < len(entries):
            raise ValueError(f"category file '{category_file}' has {len(lines)} lines for {len(entries)} videos")
        cats = lines[: len(entries)]
    status, built, built_cats = {}, [], []
    for (seq, path, url), cat in zip(entries, cats):
        try:
            if url is not None:
                download(url, path)
            stems = extract_frames(path, out / seq, cfg, progress)
            estimate_intrinsics(out / seq, stems, cfg)
            status[seq] = "ok"
            built.append(seq)
            built_cats.append(cat)
        except BuildError as e:
            log.error("sequence %s skipped: %s", seq, e)
            status[seq] = str(e)
    if built:
        write_splits(out, built, built_cats, cfg)
    return status
