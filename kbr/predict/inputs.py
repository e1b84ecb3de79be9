"""What ``kbr-predict`` reads: images (PIL, EXIF orientation not applied, as the quickstart does),
folders of images and videos (OpenCV), with the output names each input claims, decoded ahead of
inference in a background thread."""
from __future__ import annotations

import math
import os
import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from torch import Tensor

from kbr.predict.model import to_network_input

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm", ".pnm")
VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv", ".ts", ".mts")


class InputError(Exception):
    """One input cannot be used; the message is a single line naming it. Others still run."""


def read_rgb(path: Path) -> tuple[np.ndarray, Any]:
    """RGB uint8 (H, W, 3) and the EXIF block of an image (PIL, orientation not applied)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            exif = im.getexif()
            rgb = np.asarray(im.convert("RGB"))
    except FileNotFoundError:
        raise InputError(f"'{path}' does not exist") from None
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise InputError(f"unreadable image '{path}' ({type(e).__name__}: {e})") from None
    return rgb, exif


@dataclass(frozen=True)
class Source:
    path: Path
    kind: Literal["image", "video"]
    name: str            # output stem (image) or output folder (video)


@dataclass
class Frame:
    source: Source
    name: str            # output stem relative to --out
    rgb: np.ndarray      # (H, W, 3) uint8
    index: int | None = None
    exif: Any = None
    net_input: Tensor | None = None


@dataclass
class Failure:
    message: str


def output_names(name: str, depth: bool = False, ply: bool = False) -> dict[str, str]:
    """The files (relative to --out) that the image or video frame ``name`` writes, by role; the one
    place that names them (the writer and the overwrite checks)."""
    names = {"disp": f"{name}.npy", "disp_png": f"{name}.png"}
    if depth:
        names |= {"depth": f"{name}_depth.npy", "depth_png": f"{name}_depth.png"}
    if ply:
        names["ply"] = f"{name}.ply"
    return names


def collect_sources(inputs: Iterable[str | Path], out: Path | None = None, depth: bool = False,
                    ply: bool = False) -> tuple[list[Source], list[str]]:
    """Images, images inside folders (sorted, not recursive) and videos; one message per bad input.

    ``depth``/``ply``: the run writes those outputs too. An input fails when it would write a file
    another input writes (the later one fails: ``a.png`` and ``a_depth.png`` with --depth) or, given
    ``out``, when one of its outputs is an input file (--out set to the folder of the images).
    """
    candidates, failures = [], []
    for raw in inputs:
        p = Path(raw)
        ext = p.suffix.lower()
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_EXTS)
            if not files:
                failures.append(f"folder '{p}' holds no images ({', '.join(IMAGE_EXTS)})")
            candidates += [(f, "image") for f in files]
        elif not p.exists():
            failures.append(f"'{p}' does not exist")
        elif ext in IMAGE_EXTS:
            candidates.append((p, "image"))
        elif ext in VIDEO_EXTS:
            candidates.append((p, "video"))
        else:
            failures.append(f"'{p}' is not an image or video file (extension '{ext or 'none'}'; images: "
                            f"{' '.join(IMAGE_EXTS)}; videos: {' '.join(VIDEO_EXTS)})")
    protected = {p.resolve(): p for p, _ in candidates}
    sources, taken = [], {}
    for p, kind in candidates:
        outputs = [f"{p.stem}/"] if kind == "video" else list(output_names(p.stem, depth, ply).values())
        clash = next((o for o in outputs if o in taken), None)
        if clash is not None:
            failures.append(f"'{p}' would overwrite the outputs of '{taken[clash]}' (both write '{clash}'): "
                            "predict it in a separate run with another --out")
            continue
        if out is not None:
            if kind == "video":
                folder = (out / p.stem).resolve()
                hit = next((q for r, q in protected.items() if r.parent == folder), None)
            else:
                hit = next((protected[r] for r in ((out / o).resolve() for o in outputs) if r in protected), None)
            if hit is not None:
                failures.append(f"'{p}': its outputs would overwrite the input '{hit}': choose an --out "
                                "outside the input folders")
                continue
        taken.update((o, p) for o in outputs)
        sources.append(Source(p, kind, p.stem))
    return sources, failures


def frame_selector(native_fps: float, fps: float | None, every: int | None) -> Callable[[int], bool]:
    """Which frame indices to keep: every ``every``-th, or the first frame of each 1/fps interval."""
    if every is not None:
        return lambda i: i % every == 0
    if fps is None or fps >= native_fps:
        return lambda i: True
    ratio = fps / native_fps
    return lambda i: i == 0 or math.floor(i * ratio) != math.floor((i - 1) * ratio)


def _video_capture(path: Path):
    import cv2

    # FFmpeg's own log lines ("moov atom not found") would come on top of our one line per bad video;
    # read when OpenCV first starts FFmpeg in this process
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    return cv2.VideoCapture(str(path))


def _open_video(path: Path):
    cap = _video_capture(path)
    if not cap.isOpened():
        raise InputError(f"unreadable video '{path}' (OpenCV cannot open it)")
    return cap


def iter_video(path: Path, fps: float | None, every: int | None) -> Iterator[tuple[int, np.ndarray]]:
    """(frame index, RGB uint8) of the selected frames."""
    import cv2

    cap = _open_video(path)
    try:
        native = cap.get(cv2.CAP_PROP_FPS) or 0.0
        if fps is not None and native <= 0:
            raise InputError(f"video '{path}' does not report its frame rate: use --every instead of --fps")
        keep = frame_selector(native, fps, every)
        i, n = 0, 0
        while cap.grab():
            if keep(i):
                ok, bgr = cap.retrieve()
                if not ok:
                    break
                n += 1
                yield i, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            i += 1
        if n == 0:
            raise InputError(f"no frames could be decoded from video '{path}'")
    finally:
        cap.release()


def estimated_frames(src: Source, fps: float | None, every: int | None) -> int:
    """For the progress bar: 1 per image, the selected frame count of a video (from its header)."""
    if src.kind == "image":
        return 1
    import cv2

    cap = _video_capture(src.path)
    n, native = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0), cap.get(cv2.CAP_PROP_FPS) or 0.0
    cap.release()
    if every is not None:
        return max(1, math.ceil(n / every))
    if fps is not None and native > fps:
        return max(1, math.ceil(n * fps / native))
    return max(1, n)


def iter_frames(sources: list[Source], fps: float | None, every: int | None,
                shape_of: Callable[[int, int], tuple[int, int]]) -> Iterator[Frame | Failure]:
    """Decoded, preprocessed frames of all sources in order; a Failure in place of a bad input."""
    for src in sources:
        try:
            if src.kind == "image":
                rgb, exif = read_rgb(src.path)
                frames = [(None, rgb, exif)]
            else:
                frames = ((i, rgb, None) for i, rgb in iter_video(src.path, fps, every))
            for i, rgb, exif in frames:
                name = src.name if i is None else f"{src.name}/{i:06d}"
                try:
                    shape = shape_of(*rgb.shape[:2])
                except InputError as e:
                    raise InputError(f"'{src.path}': {e}") from None
                yield Frame(src, name, rgb, i, exif, to_network_input(rgb, shape))
        except InputError as e:
            yield Failure(str(e))


def prefetch(it: Iterator, size: int) -> Iterator:
    """Run ``it`` in a background thread, ``size`` items ahead (decoding overlaps inference)."""
    q: queue.Queue = queue.Queue(maxsize=max(1, size))
    stop, end = threading.Event(), object()

    def put(x) -> bool:
        while not stop.is_set():
            try:
                q.put(x, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for x in it:
                if not put(x):
                    return
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            put(_Raised(e))
        put(end)

    t = threading.Thread(target=work, daemon=True, name="kbr-predict-decode")
    t.start()
    try:
        while (x := q.get()) is not end:
            if isinstance(x, _Raised):
                raise x.exc
            yield x
    finally:
        stop.set()
        t.join(timeout=5)


@dataclass
class _Raised:
    exc: BaseException
