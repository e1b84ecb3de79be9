"""kbr-prepare slowtv: a one-off conversion of a SlowTV root's PNG frames to JPEG, about 5x faster to
decode in training (kbr/data/prepare.py says why and how). Train on the copy with data.dataset.ext=.jpg.

kbr-prepare shards slowtv: a chunked LitData copy of a SlowTV-layout root (kbr/data/shard_writer.py),
for clusters where millions of small files are slow or refused. Train on it with data.format=shards
data.shards_root=DIR (docs/data.md)."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from kbr.data.prepare import prepare_slowtv


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="kbr-prepare", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Each option, with its default: kbr-prepare slowtv --help")
    sub = p.add_subparsers(dest="command", required=True)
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
    sh = sub.add_parser("shards", help="a dataset root -> LitData shards (data.format=shards)",
                        description="Write the frames (their encoded bytes, unchanged), the intrinsics, the split "
                                    "files and the categories of a dataset root into chunked LitData shards, in "
                                    "sequence then frame order; verify them and print a summary. Sequences "
                                    "finished before are skipped (resume).")
    sh.add_argument("kind", metavar="DATASET", choices=["slowtv"],
                    help="dataset layout: slowtv (a kbr-slowtv root, or the embedded synthetic dataset)")
    sh.add_argument("--root", required=True, type=Path, help="dataset root with splits/ and <seq>/intrinsics.txt")
    sh.add_argument("--out", required=True, help="local folder of the shards (created or resumed)")
    sh.add_argument("--chunk-mb", type=float, default=64.0, help="chunk size in MB (10^6 bytes; default: 64)")
    args = p.parse_args(argv)
    if args.command == "shards":
        return shards(args)
    try:
        shape = tuple(args.shape) if args.shape else None
        done = prepare_slowtv(args.root, args.out, shape, args.quality, args.workers)
    except FileNotFoundError as e:
        print(f"kbr-prepare: error: {e}", file=sys.stderr)
        return 2
    print(f"converted {sum(done.values())} frames in {len(done)} sequences into {args.out}")
    return 0


def shards(args) -> int:
    from kbr.data.shard_writer import write_shards
    from kbr.data.shards import require_litdata

    if "://" in args.out or args.out.startswith("local:"):
        print(f"kbr-prepare: error: remote output '{args.out}' is not supported yet: give a local folder",
              file=sys.stderr)
        return 2
    try:
        require_litdata()
        s = write_shards(args.root, Path(args.out), chunk_bytes=int(args.chunk_mb * 1e6))
    except (FileNotFoundError, NotADirectoryError, FileExistsError, ValueError, ModuleNotFoundError) as e:
        print(f"kbr-prepare: error: {e}", file=sys.stderr)
        return 2
    print(f"kbr-prepare shards: {s['frames']} frames, {s['bytes'] / 1e6:.1f} MB in {s['chunks']} chunks "
          f"({s['sequences']} sequences: {s['written']} written, {s['resumed']} resumed; file tree "
          f"{s['tree_bytes'] / 1e6:.1f} MB) in {s['seconds']:.1f} s, {s['mb_per_s']:.1f} MB/s, verified -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
