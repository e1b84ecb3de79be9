"""`kbr-aggregate ROOT`: multi-task Rank/Δ tables over variants and seeds."""
from __future__ import annotations

import argparse
import logging
import sys

from kbr.aggregate import aggregate, to_csv, to_latex, to_markdown, to_text
from kbr.io import atomic_write_text

DEFAULT_METRICS = ["AbsRel", "F-Score (10)", r"$\delta_{.25}$"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kbr-aggregate", description=__doc__)
    p.add_argument("root", help="folder with <variant>/<seed>/results/<dataset>_<ckpt>_<align>.yaml")
    p.add_argument("--datasets", nargs="+", default=["kitti_eigen_zhou", "mc", "syns_val"])
    p.add_argument("--metrics", nargs="+", default=DEFAULT_METRICS)
    p.add_argument("--ckpt", default="last")
    p.add_argument("--align", default="lsqr")
    p.add_argument("--baseline", default="base", help="variant that Δ is relative to (default: base)")
    p.add_argument("--variants", nargs="+", help="only these variants, in this order")
    p.add_argument("--lower-better", nargs="+", default=[], metavar="METRIC",
                   help="direction of metrics the platform does not know")
    p.add_argument("--higher-better", nargs="+", default=[], metavar="METRIC")
    p.add_argument("--csv")
    p.add_argument("--markdown")
    p.add_argument("--latex")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s")
    directions = {m: True for m in args.lower_better} | {m: False for m in args.higher_better}
    try:
        table = aggregate(args.root, args.datasets, args.metrics, args.ckpt, args.align, args.baseline,
                          args.variants, directions)
    except (FileNotFoundError, KeyError, ValueError) as e:
        print(f"kbr-aggregate: error: {e.args[0] if e.args else e}", file=sys.stderr)
        return 2
    print(to_text(table))
    if table.missing:
        print(f"{len(table.missing)} missing results files (see warnings above)", file=sys.stderr)
    for path, fn in ((args.csv, to_csv), (args.markdown, to_markdown), (args.latex, to_latex)):
        if path:
            atomic_write_text(path, fn(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
