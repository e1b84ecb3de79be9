"""`kbr-slowtv build`: download (or take local) videos and build the SlowTV dataset."""
from __future__ import annotations

import argparse
import logging
import sys

from kbr.slowtv.builder import INTRINSICS_SOURCES, SPLIT_RULES, BuildConfig, build


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="kbr-slowtv", description=__doc__,
                                epilog="Each option, with its default: kbr-slowtv build --help")
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser(
        "build", help="videos -> frames, intrinsics.txt, splits (restartable)",
        description="Build a SlowTV-layout dataset: <out>/<seq>/<frame>.png frames, one shared "
                    "intrinsics.txt per sequence estimated with COLMAP (or, with --intrinsics learned, an "
                    "intrinsics_unknown marker), splits/ and categories.txt. Every step resumes where it stopped.")
    b.add_argument("--videos", required=True,
                   help="a folder of local video files (sequences 00000, 00001, ... in name order), one video file, "
                        "or a list file: one URL (downloaded as 720p with yt-dlp) or video path (relative to the "
                        "list file) per line, '#' comments")
    b.add_argument("--intrinsics", choices=INTRINSICS_SOURCES, default="colmap",
                   help="colmap: estimate each video's camera with COLMAP (intrinsics.txt); learned: skip COLMAP and "
                        "mark the intrinsics unknown, for training with method.learn_K=true (default: colmap)")
    b.add_argument("--out", required=True, help="dataset root to create or resume")
    b.add_argument("--fps", type=float, default=10.0, help="frame sampling rate in frames per second (default: 10)")
    b.add_argument("--trim-s", type=float, default=300.0,
                   help="seconds dropped at the start and at the end of each video (default: 300)")
    b.add_argument("--keep", type=int, default=100,
                   help="sampled frames kept at the start of every --every-frame window (default: 100)")
    b.add_argument("--every", type=int, default=250,
                   help="window length in sampled frames for --keep (default: 250)")
    b.add_argument("--colmap-frames", type=int, default=200,
                   help="consecutive kept frames given to COLMAP to estimate the camera (default: 200)")
    b.add_argument("--colmap-windows", type=int, default=3,
                   help="windows of --colmap-frames frames, spread over the video, whose COLMAP cameras must agree "
                        "(default: 3)")
    b.add_argument("--colmap-attempts", type=int, default=6,
                   help="COLMAP windows in all before a sequence whose estimates disagree is skipped (default: 6)")
    b.add_argument("--val-gap", type=int, default=100,
                   help="frames left out on each side of the train/val boundary (official rule) or before the "
                        "val frames (tail rule) (default: 100)")
    b.add_argument("--split-rule", choices=SPLIT_RULES, default="official",
                   help="official: n = 90%% of a sequence's frames, train = [:n - gap], val = [n + gap:], as the "
                        "official export; tail: val = the last 10%%, train up to gap frames before (default: official)")
    cats = b.add_mutually_exclusive_group(required=True)
    cats.add_argument("--category-file", default=None,
                      help="text file with one category per video, in --videos order: Natural, Driving or "
                           "Underwater, optionally with -subcategory (Natural-Snow). It sets each sequence's support "
                           "offsets in training (driving +-1, the others +-1..5) and the per-category splits "
                           "(default: none; this or --category is required)")
    cats.add_argument("--category", default=None,
                      help="one category for every video instead of --category-file, e.g. Natural (default: none)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s")
    cfg = BuildConfig(fps=args.fps, trim_s=args.trim_s, keep=args.keep, every=args.every,
                      colmap_frames=args.colmap_frames, colmap_windows=args.colmap_windows,
                      colmap_attempts=args.colmap_attempts, val_gap=args.val_gap,
                      split_rule=args.split_rule)
    try:
        status = build(args.videos, args.out, cfg, args.category_file, category=args.category,
                       intrinsics=args.intrinsics)
    except (FileNotFoundError, ValueError) as e:   # VideoInputError: one line per video
        for line in str(e).splitlines():
            print(f"kbr-slowtv: error: {line}", file=sys.stderr)
        return 2
    failed = {k: v for k, v in status.items() if v != "ok"}
    print(f"built {len(status) - len(failed)} of {len(status)} sequences into {args.out}")
    if args.intrinsics == "learned" and len(failed) < len(status):
        print(f"intrinsics unknown (--intrinsics learned): train with learned K, python train.py data=videos "
              f"data.root={args.out} (docs/own-video.md)")
    for k, v in failed.items():
        print(f"  {k}: {v}", file=sys.stderr)
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())
