"""Depth from a checkpoint on one's own images and videos (the library behind ``kbr-predict``).

- :func:`load_model` reads a kbr or official KBR checkpoint (:mod:`kbr.checkpoints`) into a
  :class:`KBRModel`, a plain ``nn.Module`` usable without Lightning;
- preprocessing is the official quickstart's: the float image in [0, 1] resized with
  ``F.interpolate(bilinear, align_corners=False)`` (no antialiasing) to :func:`network_shape`, and
  the finest sigmoid disparity resized back the same way to the image's own size;
- :func:`run` predicts a list of inputs (images, folders of images, videos) and writes, per image,
  ``<name>.npy`` (the sigmoid disparity), ``<name>.png`` (turbo), optionally depth (``.npy`` and a
  16-bit PNG), metric alignment and a coloured point cloud (``.ply``).

Images are decoded with PIL without applying the EXIF orientation, as the quickstart does; video
frames with OpenCV.
"""
from __future__ import annotations

import json
import math
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from kbr.checkpoints import load_checkpoint
from kbr.geometry import backproject, make_intrinsics, scale_intrinsics, sigmoid_to_depth

__all__ = [
    "KBRModel", "load_model", "network_shape", "to_network_input", "read_rgb", "exif_intrinsics", "parse_K",
    "AlignSpec", "parse_align", "median_scale", "write_ply", "PredictOptions", "RunReport", "run", "InputError",
    "IMAGE_EXTS", "VIDEO_EXTS",
]

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm", ".pnm")
VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv", ".ts", ".mts")
MIN_SIDE = 64             # smallest network input side the depth decoder can run on
DEPTH_PNG_SCALE = 256.0   # 16-bit depth PNGs hold depth * 256 (the KITTI convention), 0 = invalid


class InputError(Exception):
    """One input cannot be used; the message is a single line naming it. Others still run."""


# --- the model ----------------------------------------------------------------------------------
class KBRModel(nn.Module):
    """Depth (and optionally pose) network of a checkpoint, with the depth range it was trained for.

    ``model(images)`` maps (B, 3, h, w) images in [0, 1] (sides multiples of 32) to the finest
    sigmoid disparity (B, 1, h, w); :meth:`predict` also resizes it, :meth:`to_depth` maps it to
    depth in the network's units and :meth:`intrinsics` predicts K with the pose network's
    learned-intrinsics heads.
    """

    def __init__(self, depth: nn.Module, pose: nn.Module | None = None, min_depth: float = 0.1,
                 max_depth: float = 100.0, format: str = "kbr", path: str | Path | None = None,
                 config: dict | None = None):
        super().__init__()
        self.depth, self.pose = depth, pose
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.format, self.path, self.config = format, Path(path) if path else None, config or {}

    @property
    def learn_K(self) -> bool:
        return self.pose is not None and bool(getattr(self.pose, "learn_K", False))

    def forward(self, images: Tensor) -> Tensor:
        return self.depth(images)[0]

    @torch.no_grad()
    def predict(self, images: Tensor, size: tuple[int, int] | None = None) -> Tensor:
        """Finest sigmoid disparity, bilinearly resized (align_corners=False) to ``size`` if given."""
        disp = self(images).float()
        if size is not None and tuple(disp.shape[-2:]) != tuple(size):
            disp = F.interpolate(disp, size=tuple(size), mode="bilinear", align_corners=False)
        return disp

    def to_depth(self, sigmoid: Tensor | np.ndarray):
        """Sigmoid disparity -> depth in [min_depth, max_depth] (tensor or array)."""
        if isinstance(sigmoid, np.ndarray):
            return sigmoid_to_depth(torch.from_numpy(sigmoid), self.min_depth, self.max_depth).numpy()
        return sigmoid_to_depth(sigmoid, self.min_depth, self.max_depth)

    @torch.no_grad()
    def intrinsics(self, target: Tensor, support: Tensor, size: tuple[int, int] | None = None) -> Tensor:
        """K (B, 4, 4) predicted from consecutive frames (B, 3, h, w); for the input's pixel grid,
        or rescaled to an image of ``size`` (H, W) whose resized copies the inputs are."""
        if not self.learn_K:
            raise ValueError("this checkpoint's pose network does not predict intrinsics (learn_K=false)")
        _, K = self.pose(target, support)
        if size is not None:
            h, w = target.shape[-2:]
            K = scale_intrinsics(K, size[1] / w, size[0] / h, getattr(self.pose, "convention", "official"))
        return K


def load_model(path: str | Path, device: str | torch.device = "cpu", pose: bool = True) -> KBRModel:
    """A :class:`KBRModel` (eval mode, on ``device``) from a kbr or official KBR checkpoint.

    ``pose=False`` skips building the pose network; ``model.pose`` is None then, or when the
    checkpoint holds no pose weights.
    """
    ck = load_checkpoint(path, device, pose=pose)
    return KBRModel(ck.depth, ck.pose, ck.min_depth, ck.max_depth, ck.format, ck.path, ck.config).eval()


# --- preprocessing --------------------------------------------------------------------------------
def network_shape(h: int, w: int, width: int = 640, height: int = 384) -> tuple[int, int]:
    """Network input (h, w) of an image: landscape (w >= h) to ``width``, portrait to ``height``,
    aspect ratio kept, each side rounded to the nearest multiple of 32 (the official quickstart's
    rule, Python's round-half-to-even included); at least 32."""
    new_h, new_w = (int(width * h / w), width) if w >= h else (height, int(height * w / h))
    return max(32, round(new_h / 32) * 32), max(32, round(new_w / 32) * 32)


def to_network_input(rgb: np.ndarray, shape: tuple[int, int]) -> Tensor:
    """RGB uint8 (H, W, 3) -> float (3, h, w) in [0, 1]: divided by 255 in float32, then bilinear
    ``F.interpolate`` with align_corners=False and no antialiasing, skipped at the same size."""
    x = torch.from_numpy(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0).permute(2, 0, 1)
    if tuple(x.shape[-2:]) != tuple(shape):
        x = F.interpolate(x[None], size=tuple(shape), mode="bilinear", align_corners=False)[0]
    return x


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


# --- intrinsics -------------------------------------------------------------------------------------
EXIF_IFD = 0x8769
TAG_FOCAL_LENGTH, TAG_FOCAL_35MM = 0x920A, 0xA405
TAG_FP_XRES, TAG_FP_YRES, TAG_FP_UNIT = 0xA20E, 0xA20F, 0xA210
TAG_EXIF_WIDTH, TAG_EXIF_HEIGHT = 0xA002, 0xA003
_FP_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}   # FocalPlaneResolutionUnit: inch, cm, (mm, um)


def _exif_value(exif, tag: int) -> float | None:
    """A positive numeric EXIF tag from IFD0 or the Exif sub-IFD (where cameras put focal tags)."""
    if exif is None:
        return None
    for ifd in (exif, exif.get_ifd(EXIF_IFD) if hasattr(exif, "get_ifd") else {}):
        v = ifd.get(tag) if ifd else None
        if v is None:
            continue
        try:
            v = float(v[0] / v[1]) if isinstance(v, tuple) and len(v) == 2 else float(v)
        except (TypeError, ValueError, ZeroDivisionError):
            continue
        if math.isfinite(v) and v > 0:
            return v
    return None


def exif_intrinsics(exif, h: int, w: int) -> np.ndarray | None:
    """fx, fy, cx, cy (pixels of the (h, w) image) from EXIF, principal point at the centre.

    FocalLengthIn35mmFilm f35: fx = fy = f35 / 36 * (long side), 36 mm being the long side of a
    35 mm frame (for landscape images the usual f35 / 36 * W). Otherwise FocalLength (mm) with
    FocalPlaneX/YResolution (pixels per unit of the sensor image, rescaled by width / ExifImageWidth
    when the file was resized). None when neither is present.
    """
    f35 = _exif_value(exif, TAG_FOCAL_35MM)
    if f35 is not None:
        f = f35 / 36.0 * max(h, w)
        return np.array([f, f, w / 2, h / 2])
    f_mm, xres = _exif_value(exif, TAG_FOCAL_LENGTH), _exif_value(exif, TAG_FP_XRES)
    if f_mm is None or xres is None:
        return None
    unit = _FP_UNIT_MM.get(int(_exif_value(exif, TAG_FP_UNIT) or 2))
    if unit is None:
        return None
    yres = _exif_value(exif, TAG_FP_YRES) or xres
    sx = w / (_exif_value(exif, TAG_EXIF_WIDTH) or w)
    sy = h / (_exif_value(exif, TAG_EXIF_HEIGHT) or h)
    return np.array([f_mm * xres / unit * sx, f_mm * yres / unit * sy, w / 2, h / 2])


def parse_K(text: str) -> np.ndarray:
    """'fx,fy,cx,cy' (pixels of the original image) -> array of 4 floats; ValueError otherwise."""
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals) or vals[0] <= 0 or vals[1] <= 0:
        raise ValueError(f"--K '{text}': expected fx,fy,cx,cy in pixels of the original image, fx and fy > 0")
    return np.array(vals)


# --- metric alignment ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class AlignSpec:
    """``--align``: a fixed scale, one sparse-depth file, or a folder of per-image files."""

    scale: float | None = None
    file: Path | None = None
    folder: Path | None = None


def parse_align(text: str) -> AlignSpec:
    try:
        s = float(text)
    except ValueError:
        p = Path(text)
        if p.is_dir():
            return AlignSpec(folder=p)
        if p.is_file():
            if p.suffix.lower() not in (".npy", ".png"):
                raise ValueError(f"--align file '{p}': expected sparse depth as .npy or 16-bit .png") from None
            return AlignSpec(file=p)
        raise ValueError(f"--align '{text}': neither a positive number nor an existing .npy/.png file "
                         "or folder of sparse depth") from None
    if not math.isfinite(s) or s <= 0:
        raise ValueError(f"--align {text}: a scale must be a positive number")
    return AlignSpec(scale=s)


def read_sparse_depth(path: Path, png_scale: float = DEPTH_PNG_SCALE) -> np.ndarray:
    """(H, W) float depth, 0 / non-finite = no measurement: ``.npy`` as is, PNG divided by png_scale."""
    if path.suffix.lower() == ".npy":
        try:
            d = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise InputError(f"unreadable sparse depth '{path}' ({e})") from None
    else:
        import cv2

        d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise InputError(f"unreadable sparse depth '{path}'")
        if d.dtype != np.uint16 or d.ndim != 2:
            raise InputError(f"sparse depth '{path}' is {d.dtype} with shape {d.shape}: expected a 16-bit "
                             f"single-channel PNG holding depth * {png_scale:g}")
        d = d.astype(np.float64) / png_scale
    d = np.squeeze(np.asarray(d, dtype=np.float64))
    if d.ndim != 2:
        raise InputError(f"sparse depth '{path}' has shape {d.shape}: expected (H, W)")
    return d


def sparse_depth_for(spec: AlignSpec, name: str, png_scale: float = DEPTH_PNG_SCALE) -> np.ndarray:
    """The sparse depth of output ``name`` (``<folder>/<name>.npy`` or ``.png``)."""
    if spec.file is not None:
        return read_sparse_depth(spec.file, png_scale)
    for ext in (".npy", ".png"):
        p = spec.folder / f"{name}{ext}"
        if p.is_file():
            return read_sparse_depth(p, png_scale)
    raise InputError(f"no sparse depth for '{name}' in '{spec.folder}' (looked for {name}.npy and {name}.png)")


def median_scale(depth: np.ndarray, sparse: np.ndarray, name: str = "") -> float:
    """median(sparse) / median(prediction) over pixels with a finite, positive measurement."""
    if sparse.shape != depth.shape:
        raise InputError(f"sparse depth for '{name}' is {sparse.shape[1]}x{sparse.shape[0]} but the image is "
                         f"{depth.shape[1]}x{depth.shape[0]}")
    valid = np.isfinite(sparse) & (sparse > 0)
    if not valid.any():
        raise InputError(f"sparse depth for '{name}' has no valid (finite, > 0) pixels")
    return float(np.median(sparse[valid]) / np.median(depth[valid]))


# --- writers (atomic: a temporary file renamed into place) ---------------------------------------------
def _atomic(path: Path, write: Callable[[Path], None]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def save_npy(path: Path, arr: np.ndarray) -> None:
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.save(f, arr)
    _atomic(path, write)


def save_image(path: Path, img: np.ndarray) -> None:
    """RGB uint8 (H, W, 3) or uint16 (H, W) as PNG."""
    import cv2

    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), img[..., ::-1] if img.ndim == 3 else img):
            raise OSError(f"could not write '{path}'")
    _atomic(path, write)


def depth_png16(depth: np.ndarray, scale: float = DEPTH_PNG_SCALE) -> np.ndarray:
    """Depth -> uint16 ``round(depth * scale)``, clipped to [1, 65535] (0 is kept for invalid)."""
    return np.clip(np.rint(depth * scale), 1, 65535).astype(np.uint16)


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray, binary: bool = True,
              comments: Iterable[str] = ()) -> None:
    """A coloured point cloud: float32 x, y, z and uchar red, green, blue per vertex."""
    xyz = np.asarray(xyz, dtype="<f4").reshape(-1, 3)
    rgb = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
    if len(xyz) != len(rgb):
        raise ValueError(f"{len(xyz)} points but {len(rgb)} colours")
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
              *(f"comment {c}" for c in comments), f"element vertex {len(xyz)}",
              "property float x", "property float y", "property float z",
              "property uchar red", "property uchar green", "property uchar blue", "end_header"]

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            if binary:
                rec = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                                ("r", "u1"), ("g", "u1"), ("b", "u1")])
                rec["x"], rec["y"], rec["z"] = xyz.T
                rec["r"], rec["g"], rec["b"] = rgb.T
                f.write(rec.tobytes())
            else:
                for (x, y, z), (r, g, b) in zip(xyz.tolist(), rgb.tolist()):
                    f.write(f"{x:.6g} {y:.6g} {z:.6g} {r} {g} {b}\n".encode("ascii"))
    _atomic(path, write)


def backproject_image(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) depth and fx, fy, cx, cy -> (H*W, 3) camera points, row-major (``kbr.geometry``)."""
    K4 = make_intrinsics(*[float(v) for v in K]).double()
    pts = backproject(torch.from_numpy(np.asarray(depth, np.float64))[None, None], torch.linalg.inv(K4))
    return pts[0, :3].T.numpy()


# --- inputs ------------------------------------------------------------------------------------------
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


# --- the run ----------------------------------------------------------------------------------------
@dataclass
class PredictOptions:
    ckpt: Path
    inputs: list[str]
    out: Path
    width: int = 640
    height: int = 384
    batch_size: int | None = None     # None: 8 on CUDA, 1 on CPU
    device: str = "auto"
    precision: Literal["fp32", "bf16"] = "fp32"
    depth: bool = False
    align: str | None = None
    ply: bool = False
    ply_ascii: bool = False
    K: str | None = None
    fps: float | None = None
    every: int | None = None
    png_scale: float = DEPTH_PNG_SCALE
    progress: bool = True
    max_K_pairs: int = 32


@dataclass
class RunReport:
    written: list[str] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    seconds: float = 0.0
    items: dict[str, dict] = field(default_factory=dict)

    @property
    def images_per_s(self) -> float:
        return len(self.written) / self.seconds if self.seconds > 0 else 0.0


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: CUDA is not available on this machine")
    return dev


def check_options(opts: PredictOptions) -> None:
    """Option errors (exit code 2 before anything runs)."""
    if opts.width < 32 or opts.height < 32:
        raise ValueError(f"--width/--height must be at least 32, got {opts.width}/{opts.height}")
    if opts.batch_size is not None and opts.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {opts.batch_size}")
    if opts.fps is not None and opts.every is not None:
        raise ValueError("give --fps or --every, not both")
    if opts.fps is not None and not opts.fps > 0:
        raise ValueError(f"--fps must be > 0, got {opts.fps}")
    if opts.every is not None and opts.every < 1:
        raise ValueError(f"--every must be >= 1, got {opts.every}")
    if opts.precision not in ("fp32", "bf16"):
        raise ValueError(f"--precision {opts.precision}: expected fp32 or bf16")
    if not opts.png_scale > 0:
        raise ValueError(f"--png-scale must be > 0, got {opts.png_scale}")


class _Predictor:
    """Batches frames of equal network shape, runs the depth net, writes each frame's outputs."""

    def __init__(self, model: KBRModel, opts: PredictOptions, device: torch.device, report: RunReport,
                 K: np.ndarray | None, align: AlignSpec | None):
        self.model, self.opts, self.device, self.report = model, opts, device, report
        self.K, self.align = K, align
        self.video_K: dict[Path, np.ndarray | InputError] = {}
        self.batch: list[Frame] = []

    def shape_of(self, h: int, w: int) -> tuple[int, int]:
        shape = network_shape(h, w, self.opts.width, self.opts.height)
        if min(shape) < MIN_SIDE:   # the decoder's reflection padding needs 2 pixels at stride 32
            raise InputError(f"a {w}x{h} image gives a {shape[1]}x{shape[0]} network input; both sides must be "
                             f">= {MIN_SIDE}: raise --width/--height")
        return shape

    def add(self, frame: Frame) -> None:
        if self.batch and self.batch[0].net_input.shape != frame.net_input.shape:
            self.flush()
        self.batch.append(frame)
        if len(self.batch) >= self.opts.batch_size:
            self.flush()

    @torch.no_grad()
    def disparities(self, x: Tensor) -> Tensor:
        x = x.to(self.device)
        if self.opts.precision == "bf16":
            with torch.autocast(self.device.type, dtype=torch.bfloat16):
                return self.model(x).float()
        return self.model(x).float()

    def flush(self) -> None:
        if not self.batch:
            return
        frames, self.batch = self.batch, []
        disp = self.disparities(torch.stack([f.net_input for f in frames]))
        for f, d in zip(frames, disp):
            h, w = f.rgb.shape[:2]
            up = F.interpolate(d[None], size=(h, w), mode="bilinear", align_corners=False)[0, 0]
            try:
                self.write(f, up.cpu().numpy())
            except InputError as e:
                if str(e) not in self.report.failures:   # once per input, not once per video frame
                    self.report.failures.append(str(e))
            self.report.written.append(f.name)

    def write(self, f: Frame, disp: np.ndarray) -> None:
        """The frame's outputs; the disparity ones first, so that a depth/PLY problem keeps them."""
        from kbr.viz import colourise_disparity_turbo

        out, info = self.opts.out, {"input": str(f.source.path), "shape": list(f.rgb.shape[:2]),
                                    "network_shape": list(f.net_input.shape[-2:])}
        if f.index is not None:
            info["frame"] = f.index
        self.report.items[f.name] = info
        names = output_names(f.name, depth=True, ply=True)
        save_npy(out / names["disp"], disp)
        save_image(out / names["disp_png"], colourise_disparity_turbo(disp))
        if not (self.opts.depth or self.opts.ply or self.align):
            return
        depth = self.model.to_depth(disp).astype(np.float64)
        if self.align is not None:
            scale = self.align.scale or median_scale(
                depth, sparse_depth_for(self.align, f.name, self.opts.png_scale), f.name)
            depth, info["scale"] = depth * scale, scale
        if self.opts.depth or self.align:
            save_npy(out / names["depth"], depth.astype(np.float32))
            save_image(out / names["depth_png"], depth_png16(depth, self.opts.png_scale))
        if self.opts.ply:
            K, source = self.intrinsics(f)
            info["K"], info["K_source"] = [float(v) for v in K], source
            write_ply(out / names["ply"], backproject_image(depth, K), f.rgb, binary=not self.opts.ply_ascii,
                      comments=[f"kbr-predict {f.source.path.name}", f"K fx={K[0]:.6g} fy={K[1]:.6g} "
                                f"cx={K[2]:.6g} cy={K[3]:.6g} ({source})"])

    def intrinsics(self, f: Frame) -> tuple[np.ndarray, str]:
        """--K, else EXIF (images), else the pose network's learned K (videos)."""
        if self.K is not None:
            return self.K, "given"
        h, w = f.rgb.shape[:2]
        if f.source.kind == "image":
            K = exif_intrinsics(f.exif, h, w)
            if K is not None:
                return K, "exif"
            raise InputError(f"no intrinsics for '{f.source.path}' (no EXIF focal length): give --K fx,fy,cx,cy "
                             "for the point cloud")
        if not self.model.learn_K:
            raise InputError(f"no intrinsics for video '{f.source.path}': the checkpoint's pose network does not "
                             "learn K; give --K fx,fy,cx,cy for the point cloud")
        if f.source.path not in self.video_K:
            try:
                self.video_K[f.source.path] = self.learned_video_K(f.source.path, (h, w))
            except InputError as e:
                self.video_K[f.source.path] = e
        K = self.video_K[f.source.path]
        if isinstance(K, InputError):
            raise K
        return K, "learned"

    @torch.no_grad()
    def learned_video_K(self, path: Path, size: tuple[int, int]) -> np.ndarray:
        """Median over consecutive selected frame pairs (up to max_K_pairs) of the pose network's K,
        rescaled from the network input to the frame size."""
        prev, pairs, Ks = None, [], []
        frames = iter_video(path, self.opts.fps, self.opts.every)
        for _, rgb in frames:
            x = to_network_input(rgb, self.shape_of(*rgb.shape[:2]))
            if prev is not None:
                pairs.append((prev, x))
            prev = x
            if len(pairs) >= self.opts.max_K_pairs:
                break
        frames.close()
        if not pairs:
            raise InputError(f"video '{path}' has fewer than two selected frames: learned intrinsics need a pair; "
                             "give --K fx,fy,cx,cy")
        for i in range(0, len(pairs), self.opts.batch_size):
            chunk = pairs[i:i + self.opts.batch_size]
            t = torch.stack([a for a, _ in chunk]).to(self.device)
            s = torch.stack([b for _, b in chunk]).to(self.device)
            K = self.model.intrinsics(t, s, size)
            Ks.append(torch.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], 1).double().cpu().numpy())
        return np.median(np.concatenate(Ks), axis=0)


def check_out_dir(out: Path) -> None:
    """--out must be a folder, or creatable: its nearest existing ancestor a writable folder (checked
    before anything runs, without creating it)."""
    existing = out
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"--out '{out}': '{existing}' is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"--out '{out}': '{existing}' is not writable")


def run(opts: PredictOptions, model: KBRModel | None = None) -> RunReport:
    """Predict every input; per-input problems are collected in the report, option and checkpoint
    problems raise (ValueError/KeyError/FileNotFoundError, CheckpointError)."""
    from tqdm import tqdm

    check_options(opts)
    device = resolve_device(opts.device)
    if opts.batch_size is None:
        opts = replace(opts, batch_size=8 if device.type == "cuda" else 1)
    if opts.precision == "bf16" and device.type != "cuda":
        raise ValueError("--precision bf16 is for CUDA devices; on CPU run fp32")
    K = parse_K(opts.K) if opts.K else None
    align = parse_align(opts.align) if opts.align else None
    report = RunReport()
    check_out_dir(opts.out)
    sources, report.failures = collect_sources(opts.inputs, opts.out, depth=opts.depth or align is not None,
                                               ply=opts.ply)
    if align is not None and align.file is not None and (len(sources) != 1 or sources[0].kind != "image"):
        raise ValueError(f"--align {align.file} is one image's sparse depth but the inputs hold "
                         f"{len(sources)} images/videos: give a folder of <name>.npy/.png files instead")
    needs_pose = opts.ply and K is None and any(s.kind == "video" for s in sources)
    if model is None:
        model = load_model(opts.ckpt, device, pose=needs_pose)
    model = model.to(device).eval()
    pred = _Predictor(model, opts, device, report, K, align)
    t0 = time.perf_counter()
    total = sum(estimated_frames(s, opts.fps, opts.every) for s in sources)
    frames = prefetch(iter_frames(sources, opts.fps, opts.every, pred.shape_of), 2 * opts.batch_size)
    with tqdm(total=total, unit="img", desc="kbr-predict", disable=not opts.progress) as bar:
        for item in frames:
            if isinstance(item, Failure):
                pred.flush()
                report.failures.append(item.message)
                continue
            n = len(report.written)
            pred.add(item)
            bar.update(len(report.written) - n)
        n = len(report.written)
        pred.flush()
        bar.update(len(report.written) - n)
    report.seconds = time.perf_counter() - t0
    write_summary(opts, model, report)
    return report


def write_summary(opts: PredictOptions, model: KBRModel, report: RunReport) -> None:
    """``<out>/kbr_predict.json``: checkpoint, depth range, per-output shapes, scale and K."""
    summary = {"checkpoint": str(opts.ckpt), "format": model.format, "min_depth": model.min_depth,
               "max_depth": model.max_depth, "items": report.items, "failures": report.failures}

    def write(tmp: Path) -> None:
        tmp.write_text(json.dumps(summary, indent=1))
    _atomic(opts.out / "kbr_predict.json", write)
