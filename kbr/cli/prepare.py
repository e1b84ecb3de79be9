"""kbr-prepare slowtv: a one-off conversion of a SlowTV root's PNG frames to JPEG, about 5x faster to
decode in training (kbr/data/prepare.py says why and how). Train on the copy with data.dataset.ext=.jpg.

kbr-prepare shards {slowtv,mannequin,kitti}: a chunked LitData copy of a dataset root
(kbr/data/shard_writer.py), for clusters where millions of small files are slow or refused. Train on it
with data.format=shards (docs/data.md#files-or-shards)."""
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
    sh.add_argument("kind", metavar="DATASET", choices=["slowtv", "mannequin", "kitti"],
                    help="dataset layout: slowtv (a kbr-slowtv root, or the embedded synthetic dataset), "
                         "mannequin (Mannequin Challenge), kitti (KITTI raw, synced)")
    sh.add_argument("--root", required=True, type=Path,
                    help="dataset root: slowtv <root>/splits/ and <root>/<seq>/intrinsics.txt; mannequin "
                         "<root>/{train,val}/<seq>/<frame:05d>.jpg and calibration.txt; kitti "
                         "<root>/<date>/<drive>_sync/image_0{2,3}/data/<frame:010d>.png")
    sh.add_argument("--out", required=True,
                    help="the shards: a local folder (created or resumed), or an fsspec URL (s3://bucket/slowtv, "
                         "gs://..., file:///lustre/...), written in --staging first and copied there once verified")
    sh.add_argument("--staging", type=Path, default=None, metavar="DIR",
                    help="with a URL --out: the local folder written (and resumed) before the copy (default: "
                         "$TMPDIR/kbr-shard-staging/<hash of the URL>)")
    sh.add_argument("--split", default=None,
                    help="kitti: the shipped split whose train/val drives are written (default: eigen_benchmark, "
                         "data=kbr_mix's)")
    sh.add_argument("--splits", type=Path, default=None, metavar="DIR",
                    help="mannequin, kitti: a folder with train_files.txt (and val_files.txt) to use instead of "
                         "the package's split files; for kitti its name is the split's name in the shards")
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
    from kbr.data.shard_store import default_staging_dir, filesystem, is_url, publish
    from kbr.data.shard_writer import write_shards
    from kbr.data.shards import require_litdata

    url = args.out if is_url(args.out) else None
    local = (args.staging or default_staging_dir(url)) if url else Path(args.out)
    try:
        require_litdata()
        if url:
            filesystem(url)   # an unknown protocol, a missing s3fs: said before the writing, not after it
        s = write_shards(args.root, local, chunk_bytes=int(args.chunk_mb * 1e6), kind=args.kind,
                         split=args.split, splits_dir=args.splits)
    except (FileNotFoundError, NotADirectoryError, FileExistsError, ValueError, ModuleNotFoundError) as e:
        print(f"kbr-prepare: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:   # verification found the written shards wrong (FrameError included)
        print(f"kbr-prepare: error: the shards in '{local}' failed verification: {e}", file=sys.stderr)
        return 1
    copied = ""
    if url:
        try:
            n, seconds = publish(local, url)
        except (OSError, ValueError) as e:   # fsspec backends raise OSError subclasses
            print(f"kbr-prepare: error: copying the verified shards in '{local}' to '{url}' failed: {e} "
                  "(run the same command again: it resumes)", file=sys.stderr)
            return 1
        copied = f"; copied to {url} ({n / 1e6:.1f} MB in {seconds:.1f} s), staged in {local}"
    print(f"kbr-prepare shards: {s['frames']} frames, {s['bytes'] / 1e6:.1f} MB in {s['chunks']} chunks "
          f"({s['sequences']} sequences: {s['written']} written, {s['resumed']} resumed; file tree "
          f"{s['tree_bytes'] / 1e6:.1f} MB) in {s['seconds']:.1f} s, {s['mb_per_s']:.1f} MB/s, verified{copied} -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
