"""What ``kbr-slowtv build --videos`` names, and whether the local videos can be built at all.

``--videos`` is a folder of video files, one video file, or a list file: one URL (downloaded with
yt-dlp) or one local video path (absolute, or relative to the list file) per line. Local videos are
checked before anything is written (:func:`check_videos`): a video OpenCV cannot open or decode, or
one too short for ``--trim-s``, stops the build with one line each.
"""
from __future__ import annotations

import os
from pathlib import Path

import cv2

VIDEO_EXTS = (".mp4", ".mkv", ".webm", ".mov", ".avi")


class VideoInputError(ValueError):
    """Local videos that cannot be built; one line per video in the message."""


def is_video_file(path: Path) -> bool:
    return path.suffix.lower() in VIDEO_EXTS


def list_videos(videos: str | Path, out: Path) -> list[tuple[str, Path, str | None]]:
    """(seq, local path, url or None) per sequence, in sequence order: 00000, 00001, ..."""
    videos = Path(videos)
    if videos.is_dir():
        files = sorted(p for p in videos.iterdir() if is_video_file(p) and p.is_file())
        if not files:
            raise FileNotFoundError(f"no video files ({', '.join(VIDEO_EXTS)}) in '{videos}'")
        return [(f"{i:05d}", f, None) for i, f in enumerate(files)]
    if videos.is_file() and is_video_file(videos):
        return [("00000", videos, None)]
    if not videos.is_file():
        raise FileNotFoundError(f"--videos '{videos}' is neither a folder of videos, a video file nor a list file "
                                "(one URL or video path per line)")
    entries: list[tuple[str, Path, str | None]] = []
    for n, line in enumerate(videos.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        seq = f"{len(entries):05d}"
        # A line naming a video file is a local video; anything else goes to yt-dlp (URLs, video ids).
        if "://" not in line and is_video_file(Path(line)):
            path = Path(line) if Path(line).is_absolute() else videos.parent / line
            if not path.is_file():
                raise FileNotFoundError(f"{videos}:{n}: video '{path}' does not exist")
            entries.append((seq, path, None))
        else:
            entries.append((seq, out / "videos" / f"{seq}.mp4", line))
    if not entries:
        raise FileNotFoundError(f"list file '{videos}' names no videos (one URL or video path per line, '#' comments)")
    return entries


def open_video(path: Path) -> cv2.VideoCapture:
    # FFmpeg's own complaints about a broken file would come before our one line: silenced (read once
    # per process, before the first capture).
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    return cv2.VideoCapture(str(path))


def video_problem(path: Path, trim_s: float) -> str | None:
    """Why ``path`` cannot be built, or None: OpenCV cannot open it or decode a frame, it reports no
    frame rate or frame count, or nothing is left of it after trimming ``trim_s`` at both ends."""
    cap = open_video(path)
    try:
        if not cap.isOpened():
            return f"cannot open video '{path}' (OpenCV cannot read it: not a video, or a codec it lacks)"
        ok, _ = cap.read()
        if not ok:
            return f"cannot decode a frame of video '{path}' (truncated, or a codec OpenCV lacks)"
        fps, n = cap.get(cv2.CAP_PROP_FPS) or 0.0, int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        if fps <= 0 or n <= 0:
            return f"video '{path}' reports no frame rate or frame count"
        if n / fps <= 2 * trim_s:
            return (f"video '{path}' lasts {n / fps:.1f} s: nothing is left after trimming --trim-s {trim_s:g} s at "
                    f"each end (--trim-s 0 keeps a short clip whole)")
        return None
    finally:
        cap.release()


def check_videos(entries: list[tuple[str, Path, str | None]], trim_s: float) -> None:
    """VideoInputError naming every local video that cannot be built (URLs are checked once downloaded)."""
    problems = [p for _, path, url in entries if url is None and (p := video_problem(path, trim_s))]
    if problems:
        raise VideoInputError("\n".join(problems))
