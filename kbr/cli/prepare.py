"""kbr-prepare slowtv: a one-off conversion of a SlowTV root's PNG frames to JPEG, about 5x faster to
decode in training (kbr/data/prepare.py says why and how). Train on the copy with data.dataset.ext=.jpg."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from kbr.data.prepare import prepare_slowtv


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="kbr-prepare", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Each option, with its default: kbr-prepare slowtv --help")
    sub = p.add_subparsers(dest="dataset", required=True)
    s = sub.add_parser("slowtv", help="SlowTV root (kbr-slowtv build) -> JPEG frames",
                       description="Convert <root>/<seq>/*.png to <out>/<seq>/*.jpg, copying splits/, "
                                   "categories.txt and each sequence's intrinsics.txt (rescaled with --shape). "
                                   "Frames converted before are skipped.")
    s.add_argument("--root", required=True, type=Path, help="SlowTV root with splits/ and <seq>/intrinsics.txt")
    s.add_argument("--out", required=True, type=Path, help="root of the converted copy (created or resumed)")
    s.add_argument("--shape", nargs=2, type=int, default=None, metavar=("H", "W"),
                   help="resize frames to H W (area interpolation) and rescale the intrinsics; training loads "
                        "full-resolution frames, so resize only for a fixed-size setup (default: native size)")
    s.add_argument("--quality", type=int, default=95, help="JPEG quality, 1-100 (default: 95)")
    s.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="sequences converted in parallel processes (default: the number of CPUs)")
    args = p.parse_args(argv)
    try:
        shape = tuple(args.shape) if args.shape else None
        done = prepare_slowtv(args.root, args.out, shape, args.quality, args.workers)
    except FileNotFoundError as e:
        print(f"kbr-prepare: error: {e}", file=sys.stderr)
        return 2
    print(f"converted {sum(done.values())} frames in {len(done)} sequences into {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
