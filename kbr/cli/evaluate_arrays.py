"""`kbr-eval-arrays`: metrics of exported predictions against exported targets (no checkpoint, no config).

    kbr-eval-arrays --preds PRED.npz --targets TARGETS.npz --align {lsqr,median,<float>} [options]
    kbr-eval-arrays --preds PRED.npz --export-challenge SUBMISSION.zip [--dataset syns_test]

PRED.npz holds ``pred`` (N, h, w) scaleless disparities; TARGETS.npz holds ``depth`` (N, H, W,
0 = invalid) and ``K`` (N, 4, 4), optionally ``shape`` (N, 2), ``edge`` (N, H, W, for ``ibims``) and
``names``. ``--disparity sigmoid`` scales the raw sigmoid of an older kbr run's file first
(``kbr.eval.pipeline`` says why). A checkpoint is evaluated with ``kbr-eval ckpt=PATH eval=NAME``.
"""
from __future__ import annotations

import argparse
import sys

from kbr.eval.evaluate import ALL_GROUPS as GROUPS
from kbr.eval.evaluate import write_results
from kbr.eval.pipeline import evaluate_arrays, load_npz, parse_align, prediction_disparity
from kbr.eval.pool import MIN_IMAGES_FOR_POOL
from kbr.eval.protocol import PROTOCOLS
from kbr.io import available_cpus


def align_arg(s: str) -> str | float:
    try:
        return parse_align(s)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--{e}") from None


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Keeps the docstring's layout and appends each option's default."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kbr-eval-arrays", description=__doc__, formatter_class=_HelpFormatter)
    p.add_argument("--preds", required=True, help="predictions .npz with 'pred' (N, h, w) disparities")
    p.add_argument("--targets", default=None, help="targets .npz with 'depth' (N, H, W) and 'K' (required "
                   "unless --export-challenge)")
    p.add_argument("--align", type=align_arg, default="lsqr", help="lsqr, median or a fixed float scale")
    p.add_argument("--min-depth", type=float, default=1e-3, help="ground truth below this is invalid (m)")
    p.add_argument("--max-depth", type=float, default=100.0, help="ground truth above this is invalid (m)")
    p.add_argument("--metrics", default="eigen,benchmark", help=f"comma-separated groups of {GROUPS}, merged "
                   "in this order (a later group's key wins)")
    p.add_argument("--crop", choices=["garg", "nyud"], default=None, help="evaluation crop (see --protocol)")
    p.add_argument("--protocol", choices=list(PROTOCOLS), default="official",
                   help="official: as the published numbers; corrected: the official code's errors fixed")
    p.add_argument("--disparity", choices=["auto", "scaled", "sigmoid"], default="auto",
                   help="what 'pred' holds: auto = the file's 'disparity' key, else taken as it is; "
                   "sigmoid = raw network output of an older kbr run (scaled first)")
    p.add_argument("--out", default=None, help="results YAML to write (atomically)")
    p.add_argument("--workers", type=int, default=None,
                   help=f"metric processes; None: the CPUs this job may use (here {available_cpus()}), or 1 "
                        f"below {MIN_IMAGES_FOR_POOL} images")
    p.add_argument("--export-challenge", default=None, metavar="ZIP",
                   help="write an MDEC submission zip of --preds instead of computing metrics")
    p.add_argument("--dataset", default="syns_test", help="the split --export-challenge is for (syns_test, syns_val)")
    return p


def print_metrics(res: dict[str, float]) -> None:
    width = max(map(len, res))
    for k, v in res.items():
        print(f"{k:<{width}}  {v:.4f}")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.export_challenge:
            from kbr.eval.challenge import write_challenge_submission

            preds = load_npz(args.preds, ["pred"], optional=("disparity",))
            out = write_challenge_submission(prediction_disparity(preds, args.disparity, args.preds),
                                             args.export_challenge, args.dataset)
            print(f"wrote {out}")
            return 0
        if not args.targets:
            parser.error("--targets is required (unless --export-challenge)")
        preds = load_npz(args.preds, ["pred"], optional=("disparity",))
        targets = load_npz(args.targets, ["depth"], optional=("K", "edge", "shape"))
        metrics = [m.strip() for m in args.metrics.split(",") if m.strip()]
        res = evaluate_arrays(prediction_disparity(preds, args.disparity, args.preds), targets["depth"],
                              targets.get("K"), args.align, args.min_depth, args.max_depth, metrics, args.crop,
                              args.workers, names=(args.preds, args.targets), edge=targets.get("edge"),
                              shapes=targets.get("shape"), protocol=args.protocol)
    except (FileNotFoundError, KeyError, ValueError) as e:
        print(f"kbr-eval-arrays: error: {e.args[0] if e.args else e}", file=sys.stderr)
        return 2
    print_metrics(res)
    if args.out:
        write_results(res, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
