"""SlowTV dataset builder. Every step skips what is already done and writes atomically.

    <out>/videos/<seq>.mp4            downloaded videos (URL lists only)
    <out>/<seq>/<frame:010d>.png      kept frames, numbered at the extraction rate (gaps between chunks)
    <out>/<seq>/intrinsics.txt        4x4 K from COLMAP (one shared camera); with --intrinsics learned
                                      an ``intrinsics_unknown`` marker instead (kbr.data.intrinsics)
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

from kbr.data.intrinsics import UNKNOWN_MARKER, mark_unknown
from kbr.io import atomic_output, atomic_write_text
from kbr.slowtv.videos import VIDEO_EXTS, VideoInputError, check_videos, list_videos, open_video  # noqa: F401 - re-exported

log = logging.getLogger(__name__)


class BuildError(RuntimeError):
    """A step that cannot succeed for a sequence (undecodable video, COLMAP failing everywhere)."""


@dataclass
class BuildConfig:
    fps: float = 10.0
    trim_s: float = 300.0
    keep: int = 100
    every: int = 250
    colmap_frames: int = 200
    colmap_windows: int = 3       # windows of colmap_frames frames, spread over the video, compared
    colmap_attempts: int = 6      # windows in all before a video whose estimates disagree is skipped
    colmap_agreement: float = 0.10   # accepted focal lengths lie within this fraction of their median
    min_registered: float = 0.5   # fraction of the COLMAP frames a reconstruction must register
    val_fraction: float = 0.1
    val_gap: int = 100
    split_rule: str = "official"   # "official": train [:n-gap], val [n+gap:] with n = 90 %; "tail": see write_splits


# Top-level SlowTV categories; a sub-category follows a hyphen (Natural-Snow). Driving clips train with
# supports +-1 (conf/data/kbr_mix.yaml max_offset), the others +-1..5.
CATEGORIES = ("natural", "driving", "underwater")
SPLIT_RULES = ("official", "tail")
# colmap: one shared camera per video (intrinsics.txt); learned: no COLMAP, the K marked unknown, for
# training with learned intrinsics only (method.learn_K=true).
INTRINSICS_SOURCES = ("colmap", "learned")


def read_categories(category_file: str | Path, n_videos: int) -> list[str]:
    """One category per video from ``category_file``, checked: a known top-level category (with an
    optional ``-subcategory``) on each of the first ``n_videos`` non-empty lines."""
    path = Path(category_file)
    if not path.is_file():
        raise FileNotFoundError(f"category file '{path}' does not exist")
    lines = [(n, ln.strip()) for n, ln in enumerate(path.read_text().splitlines(), 1) if ln.strip()]
    if len(lines) < n_videos:
        raise ValueError(f"category file '{path}' has {len(lines)} categories for {n_videos} videos (one per video, "
                         f"in --videos order)")
    for n, cat in lines[:n_videos]:
        if top_category(cat) not in CATEGORIES:
            raise ValueError(f"{path}:{n}: unknown category '{cat}': expected one of "
                             f"{', '.join(c.capitalize() for c in CATEGORIES)} (optionally with -subcategory)")
    return [cat for _, cat in lines[:n_videos]]


def top_category(cat: str) -> str:
    """'Natural-Snow' -> 'natural': the split folder the official code files a sequence under."""
    return cat.split("-")[0].strip().lower()


# --- 1. videos (listed and checked by kbr.slowtv.videos) ----------------------------------------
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
    cap = open_video(video)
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
        log.warning("COLMAP reconstructed nothing from %d frames", len(frames))
        return None
    best = max(maps.values(), key=lambda m: m.num_reg_images())
    if best.num_reg_images() < min_registered * len(frames):
        log.warning("COLMAP registered %d of %d frames (at least %.0f%% needed)", best.num_reg_images(), len(frames),
                    100 * min_registered)
        return None
    cam = next(iter(best.cameras.values()))
    f, cx, cy = cam.params[:3]
    if reason := degenerate_camera(f, cx, cy, cam.width, cam.height):
        log.warning("COLMAP reconstruction rejected: %s", reason)
        return None
    K = np.eye(4)
    # The radial coefficient is not part of K: the skew slots stay 0.
    K[0, 0] = K[1, 1] = f
    K[0, 2], K[1, 2] = cx, cy
    return K


def degenerate_camera(f: float, cx: float, cy: float, width: int, height: int) -> str | None:
    """Why a reconstructed camera cannot be the video's, or None: the focal length left at COLMAP's
    prior (not constrained by the frames), outside 0.25-4x the image width (fields of view of 152 to
    14 degrees), or a principal point more than 10 % of the image away from its centre."""
    prior = 1.2 * max(width, height)   # COLMAP's initial focal without EXIF data
    if abs(f / prior - 1) < 0.01:
        return f"the focal length stayed at COLMAP's prior ({f:.1f} px): not constrained by these frames"
    if not 0.25 * width <= f <= 4 * width:
        return f"focal length {f:.1f} px for a {width} px wide image (expected 0.25-4x the width)"
    if abs(cx - width / 2) > 0.1 * width or abs(cy - height / 2) > 0.1 * height:
        return f"principal point ({cx:.1f}, {cy:.1f}) far from the centre of a {width}x{height} image"
    return None


def window_starts(n_stems: int, n: int, windows: int, attempts: int) -> list[int]:
    """First frames of the COLMAP windows: ``windows`` spread evenly over the video, then the others
    of an even spread of ``attempts`` (the same window again when the video is one window long)."""
    last = max(0, n_stems - n)
    first = np.linspace(0, last, num=max(1, windows)).round().astype(int).tolist()
    extra = np.linspace(0, last, num=max(1, attempts)).round().astype(int).tolist()
    starts = list(dict.fromkeys(first)) + [s for s in dict.fromkeys(extra) if s not in first]
    while len(starts) < attempts:   # a short video: rerun the windows it has (COLMAP is not deterministic)
        starts.append(starts[len(starts) % max(1, len(set(first)))])
    return starts[:max(attempts, 1)]


def agreeing(estimates: list[np.ndarray], tolerance: float) -> list[np.ndarray]:
    """The largest set of estimates whose focal lengths lie within ``tolerance`` of their median."""
    best: list[np.ndarray] = []
    for centre in estimates:
        group = [K for K in estimates if abs(K[0, 0] / centre[0, 0] - 1) <= tolerance]
        med = float(np.median([K[0, 0] for K in group]))
        group = [K for K in group if abs(K[0, 0] / med - 1) <= tolerance]
        if len(group) > len(best):
            best = group
    return best


def estimate_intrinsics(seq_dir: Path, stems: list[str], cfg: BuildConfig) -> np.ndarray:
    """One shared camera from COLMAP on several windows of the video, accepted only when a majority of
    at least two successful reconstructions agree (``cfg.colmap_agreement``); the median of those."""
    out = seq_dir / "intrinsics.txt"
    if out.is_file():
        return np.loadtxt(out)
    n = min(cfg.colmap_frames, len(stems))
    estimates: list[np.ndarray] = []
    tried = []
    for attempt, s in enumerate(window_starts(len(stems), n, cfg.colmap_windows, cfg.colmap_attempts), 1):
        frames = [seq_dir / f"{st}.png" for st in stems[s:s + n]]
        with tempfile.TemporaryDirectory(prefix=f"colmap_{seq_dir.name}_") as tmp:
            K = colmap_intrinsics(frames, Path(tmp) / "work", cfg.min_registered)
        tried.append(f"frames {stems[s]}..: " + ("failed" if K is None else f"focal {K[0, 0]:.1f} px"))
        log.info("%s: COLMAP window %d (%s)", seq_dir.name, attempt, tried[-1])
        if K is not None:
            estimates.append(K)
        if attempt < min(cfg.colmap_windows, cfg.colmap_attempts):
            continue
        group = agreeing(estimates, cfg.colmap_agreement)
        if len(group) >= 2 and 2 * len(group) > len(estimates):
            K = np.median(np.stack(group), axis=0)
            atomic_write_text(out, "\n".join(" ".join(f"{v:.6f}" for v in row) for row in K) + "\n")
            (seq_dir / UNKNOWN_MARKER).unlink(missing_ok=True)   # an earlier --intrinsics learned build's
            log.info("%s: focal %.2f px, the median of %d agreeing COLMAP windows of %d", seq_dir.name, K[0, 0],
                     len(group), attempt)
            return K
    raise BuildError(f"COLMAP gave no agreeing intrinsics for '{seq_dir}' in {len(tried)} windows "
                     f"(need 2 or more within {cfg.colmap_agreement:.0%} and a majority): {'; '.join(tried)}. "
                     f"More frames per window (--colmap-frames) or more windows (--colmap-attempts) may help; "
                     f"no intrinsics.txt was written")


# --- 4. splits ---------------------------------------------------------------------------------
def split_stems(stems: list[str], cfg: BuildConfig) -> tuple[list[str], list[str]]:
    """(train, val) stems of one sequence, in order.

    ``official`` (the official export): n = int(90 % of the frames), train = frames[:n - gap], val =
    frames[n + gap:], so 2 x gap frames around the boundary are in neither. ``tail``: val = the last
    10 % (at least one frame), train = everything up to ``gap`` frames before it.
    """
    if cfg.split_rule == "official":
        n = int(len(stems) * (1 - cfg.val_fraction))
        return stems[:max(0, n - cfg.val_gap)], stems[n + cfg.val_gap:]
    if cfg.split_rule == "tail":
        n_val = max(1, int(round(cfg.val_fraction * len(stems))))
        return stems[: max(0, len(stems) - n_val - cfg.val_gap)], stems[len(stems) - n_val:]
    raise ValueError(f"split_rule must be one of {', '.join(SPLIT_RULES)}, got '{cfg.split_rule}'")


def write_splits(out: Path, seqs: list[str], categories: list[str], cfg: BuildConfig) -> None:
    groups: dict[str, dict[str, list[str]]] = {}
    for seq, cat in zip(seqs, categories):
        stems = sorted(p.stem for p in (out / seq).glob("*.png"))
        train, val = split_stems(stems, cfg)
        if not train or not val:
            log.warning("%s: %d frames give %d train and %d val frames with the %s split rule (gap %d)", seq,
                        len(stems), len(train), len(val), cfg.split_rule, cfg.val_gap)
        for g in ("all", top_category(cat), seq):
            for mode, lst in (("train", train), ("val", val)):
                groups.setdefault(g, {}).setdefault(mode, []).extend(f"{seq} {s}" for s in lst)
    for g, modes in groups.items():
        d = out / "splits" / g
        d.mkdir(parents=True, exist_ok=True)
        for mode, lines in modes.items():
            atomic_write_text(d / f"{mode}_files.txt", "\n".join(lines) + ("\n" if lines else ""))
    atomic_write_text(out / "categories.txt", "\n".join(categories) + "\n")


def build(videos: str | Path, out: str | Path, cfg: BuildConfig | None = None,
          category_file: str | Path | None = None, progress: bool = True, category: str | None = None,
          intrinsics: str = "colmap") -> dict[str, str]:
    """Run every step for every sequence; a failing sequence is logged and skipped, not fatal.
    Returns {seq: 'ok' | error message}.

    Each video needs its category (``category_file``, one per video, or one ``category`` for all):
    it sets the support offsets a sequence trains with, so it is never guessed. ``intrinsics``:
    ``colmap`` estimates each video's camera; ``learned`` skips COLMAP and marks the K unknown.
    Local videos that cannot be built stop everything before anything is written (VideoInputError)."""
    cfg = cfg or BuildConfig()
    if cfg.split_rule not in SPLIT_RULES:
        raise ValueError(f"split_rule must be one of {', '.join(SPLIT_RULES)}, got '{cfg.split_rule}'")
    if intrinsics not in INTRINSICS_SOURCES:
        raise ValueError(f"intrinsics must be one of {', '.join(INTRINSICS_SOURCES)}, got '{intrinsics}'")
    out = Path(out)
    entries = list_videos(videos, out)
    if (category_file is None) == (category is None):
        raise ValueError("give each video its category: --category-file FILE (one per video, in --videos order: "
                         "Natural, Driving or Underwater, optionally -subcategory) or --category NAME for all; "
                         "driving clips train with supports +-1, the others +-1..5, so none is assumed")
    if category_file is not None:
        cats = read_categories(category_file, len(entries))
    else:
        if top_category(category) not in CATEGORIES:
            raise ValueError(f"unknown category '{category}': expected one of "
                             f"{', '.join(c.capitalize() for c in CATEGORIES)} (optionally with -subcategory)")
        cats = [category] * len(entries)
    check_videos(entries, cfg.trim_s)
    out.mkdir(parents=True, exist_ok=True)
    status, built, built_cats = {}, [], []
    for (seq, path, url), cat in zip(entries, cats):
        try:
            if url is not None:
                download(url, path)
            stems = extract_frames(path, out / seq, cfg, progress)
            if intrinsics == "colmap":
                estimate_intrinsics(out / seq, stems, cfg)
            elif mark_unknown(out / seq).name != UNKNOWN_MARKER:
                log.info("%s: keeps the intrinsics.txt of an earlier COLMAP build", seq)
            status[seq] = "ok"
            built.append(seq)
            built_cats.append(cat)
        except BuildError as e:
            log.error("sequence %s skipped: %s", seq, e)
            status[seq] = str(e)
    if built:
        write_splits(out, built, built_cats, cfg)
    return status
