"""`kbr-slowtv build`: download (or take local) videos and build the SlowTV dataset."""
from __future__ import annotations

import argparse
import logging
import sys

from kbr.slowtv.builder import BuildConfig, build


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="kbr-slowtv", description=__doc__,
                                epilog="Each option, with its default: kbr-slowtv build --help")
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser(
        "build", help="videos -> frames, intrinsics.txt, splits (restartable)",
        description="Build a SlowTV-layout dataset: <out>/<seq>/<frame>.png frames, one shared "
                    "intrinsics.txt per sequence estimated with COLMAP, splits/ and categories.txt. "
                    "Every step resumes where it stopped.")
    b.add_argument("--videos", required=True,
                   help="urls.txt (one URL per line, '#' comments; downloaded as 720p with yt-dlp) or a folder of "
                        "local video files, which become sequences 00000, 00001, ... in name order")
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
    b.add_argument("--colmap-attempts", type=int, default=3,
                   help="COLMAP tries from different start frames before a sequence is skipped (default: 3)")
    b.add_argument("--val-gap", type=int, default=100,
                   help="frames left out between each sequence's train and val (last 10%%) frames (default: 100)")
    b.add_argument("--category-file", default=None,
                   help="text file with one category per video, in --videos order, used for the per-category "
                        "splits (default: every video 'Natural')")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s")
    cfg = BuildConfig(fps=args.fps, trim_s=args.trim_s, keep=args.keep, every=args.every,
                      colmap_frames=args.colmap_frames, colmap_attempts=args.colmap_attempts, val_gap=args.val_gap)
    try:
        status = build(args.videos, args.out, cfg, args.category_file)
    except (FileNotFoundError, ValueError) as e:
        print(f"kbr-slowtv: error: {e}", file=sys.stderr)
        return 2
    failed = {k: v for k, v in status.items() if v != "ok"}
    print(f"built {len(status) - len(failed)} of {len(status)} sequences into {args.out}")
    for k, v in failed.items():
        print(f"  {k}: {v}", file=sys.stderr)
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())
