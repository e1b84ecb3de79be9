"""``kbr.predict.run``: every input through the model in batches of equal network shape, each
frame's outputs written as it comes, per-input problems collected rather than raised."""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from kbr.predict.align import AlignSpec, median_scale, parse_align, sparse_depth_for
from kbr.predict.inputs import (Failure, Frame, InputError, collect_sources, estimated_frames, iter_frames,
                                iter_video, output_names, prefetch)
from kbr.predict.intrinsics import exif_intrinsics, parse_K
from kbr.predict.model import KBRModel, load_model, network_shape, to_network_input
from kbr.predict.writers import (DEPTH_PNG_SCALE, backproject_image, depth_png16, save_image, save_npy,
                                 write_ply, write_text)

MIN_SIDE = 64             # smallest network input side the depth decoder can run on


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


class Predictor:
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
    pred = Predictor(model, opts, device, report, K, align)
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

    write_text(opts.out / "kbr_predict.json", json.dumps(summary, indent=1))
