"""`kbr-predict`: depth from a kbr or official KBR checkpoint on images, folders and videos.

    kbr-predict --ckpt CKPT INPUT... --out DIR [--depth] [--align SCALE|FILE|DIR] [--ply] [--K fx,fy,cx,cy]

For each image (video frames: <video stem>/<frame:06d>, frame = index in the video) it writes
  <name>.npy        float32 (H, W) sigmoid disparity of the finest scale at the image's own size
                    (the official quickstart's array)
  <name>.png        that disparity in turbo colours, clipped at its 95th percentile
  --depth           <name>_depth.npy (float32) and <name>_depth.png (uint16, depth x --png-scale)
                    in the network's units (the checkpoint's min/max depth, 0.1..100 for KBR)
  --align           scales that depth to metres (implies --depth): a number multiplies it; a sparse
                    depth file (.npy, or 16-bit .png holding depth x --png-scale; for a single image)
                    or a folder of them named <name>.npy/.png gives median(sparse) / median(pred)
                    over the pixels with a finite, positive measurement
  --ply             <name>.ply, the coloured point cloud (one point per pixel), with K from --K,
                    else from EXIF (FocalLengthIn35mmFilm, or FocalLength with the focal-plane
                    resolution), else, for videos, the pose network's learned intrinsics (median
                    over consecutive frame pairs)
and kbr_predict.json (shapes, scales, intrinsics used, failures).

Images are resized as the official quickstart does: landscape to --width, portrait to --height,
aspect ratio kept, sides rounded to multiples of 32, bilinear without antialiasing.
A missing, unreadable or unsupported input is reported on one line and the others still run; the
exit code is then 2 (also for option and checkpoint errors, before anything runs).
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from kbr.predict import DEPTH_PNG_SCALE, PredictOptions, run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kbr-predict", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="image files, folders of images and video files")
    p.add_argument("--ckpt", required=True, type=Path,
                   help="checkpoint: kbr-train's (depth_net.*) or the official KBR release (nets.depth.*)")
    p.add_argument("--out", required=True, type=Path, help="output folder (created)")
    p.add_argument("--width", type=int, default=640, help="network input width of landscape images (default: 640)")
    p.add_argument("--height", type=int, default=384, help="network input height of portrait images (default: 384)")
    p.add_argument("--batch-size", type=int, default=None,
                   help="images per forward pass; consecutive images of one network shape are batched "
                        "(default: 8 on CUDA, 1 on CPU, where batching does not pay)")
    p.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto = cuda when available (default: auto)")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                   help="bf16 autocast, CUDA only: faster but less exact (CPU bf16 check with random weights: "
                        "sigmoid disparity off by 1e-3..5e-3 on average, up to 7e-2); compare with fp32 on your "
                        "data first (default: fp32)")
    p.add_argument("--depth", action="store_true", help="also write <name>_depth.npy and <name>_depth.png "
                   "(default: off)")
    p.add_argument("--align", metavar="SCALE|FILE|DIR", default=None,
                   help="metric scale for the depth outputs: a number, or sparse depth to fit a median scale "
                        "to (a .npy/.png file for a single image, or a folder with <name>.npy/.png); "
                        "implies --depth (default: none)")
    p.add_argument("--png-scale", type=float, default=DEPTH_PNG_SCALE,
                   help="16-bit depth PNGs (written and --align inputs) hold depth x this (default: 256)")
    p.add_argument("--ply", action="store_true", help="also write <name>.ply point clouds (default: off)")
    p.add_argument("--ply-ascii", action="store_true", help="ASCII instead of binary PLY (default: binary)")
    p.add_argument("--K", default=None, metavar="fx,fy,cx,cy",
                   help="intrinsics in pixels of the original image for --ply, for every input "
                        "(default: EXIF, else learned from video frames)")
    p.add_argument("--fps", type=float, default=None,
                   help="videos: keep about this many frames per second (default: every frame)")
    p.add_argument("--every", type=int, default=None, help="videos: keep every N-th frame (default: every frame)")
    p.add_argument("--threads", type=int, default=None,
                   help="CPU threads for the networks (torch.set_num_threads; fewer than the cores can be "
                        "faster on a busy machine) (default: PyTorch's choice)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (default: shown)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="kbr-predict: %(message)s")
    opts = PredictOptions(ckpt=args.ckpt, inputs=args.inputs, out=args.out, width=args.width, height=args.height,
                          batch_size=args.batch_size, device=args.device, precision=args.precision,
                          depth=args.depth, align=args.align, ply=args.ply, ply_ascii=args.ply_ascii, K=args.K,
                          fps=args.fps, every=args.every, png_scale=args.png_scale, progress=not args.no_progress)
    if args.threads is not None:
        if args.threads < 1:
            print(f"kbr-predict: error: --threads must be >= 1, got {args.threads}", file=sys.stderr)
            return 2
        import torch

        torch.set_num_threads(args.threads)
    try:
        report = run(opts)
    except (FileNotFoundError, KeyError, ValueError) as e:
        print(f"kbr-predict: error: {e.args[0] if e.args else e}", file=sys.stderr)
        return 2
    except OSError as e:   # e.g. a full disk or a folder that became unwritable mid-run
        where = f" '{e.filename}':" if e.filename else ""
        print(f"kbr-predict: error:{where} {e.strerror or e}", file=sys.stderr)
        return 2
    rate = f" ({report.images_per_s:.2f} images/s)" if report.written else ""
    print(f"kbr-predict: {len(report.written)} predictions in {report.seconds:.1f} s{rate} -> {args.out}")
    for msg in report.failures:
        print(f"kbr-predict: error: {msg}", file=sys.stderr)
    if report.failures:
        print(f"kbr-predict: {len(report.failures)} input(s) failed", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
