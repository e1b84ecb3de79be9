"""`kbr-report SWEEP --out DIR`: one self-contained HTML page of a sweep (or of any folder in the
`<variant>/<seed>/results/` layout): status, the Rank/Δ table, every seed with its interval, what is
significant, training curves, reproduction.

  kbr-report SWEEP --out SWEEP/report                     # rebuild any time, also while jobs run
  kbr-report SWEEP --out DIR --with-published             # + the paper's per-seed rows
  kbr-report SWEEP --out DIR --wandb                      # + a W&B report of the sweep's group

Settings not given are the sweep's own (SWEEP/multirun.yaml), as for kbr-aggregate.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    from kbr.report.stats import N_BOOTSTRAP

    p = argparse.ArgumentParser(prog="kbr-report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", help="sweep folder, or any folder with <variant>/<seed>/results/<dataset>_<ckpt>_<align>.yaml")
    p.add_argument("--out", required=True, help="folder for index.html, figures/ and data/ (created)")
    p.add_argument("--datasets", nargs="+", help="datasets of the table; 'all': every dataset found "
                                                 "(default: the sweep's, else KEZ, MC, SYNS val)")
    p.add_argument("--metrics", nargs="+", help="metrics (default: the sweep's, else AbsRel, F-Score (10), δ.25)")
    p.add_argument("--ckpt", help="which checkpoint's results (default: the sweep's, else last)")
    p.add_argument("--align", help="which alignment's results (default: the sweep's, else lsqr)")
    p.add_argument("--baseline", help="the reference variant (default: the sweep's, else base)")
    p.add_argument("--with-published", nargs="?", const=True, default=None, metavar="DIR",
                   help="add the published KBR rows and mark our cells outside their seed spread (default: off)")
    p.add_argument("--n-boot", type=int, default=N_BOOTSTRAP, help=f"bootstrap resamples (default: {N_BOOTSTRAP})")
    p.add_argument("--title", help="page title (default: 'kbr sweep report: <folder name>')")
    p.add_argument("--wandb", action="store_true",
                   help="also create a W&B report of the sweep's group (needs network access and a login; "
                        "offline, only DIR/wandb_report.json is written) (default: off)")
    p.add_argument("--wandb-project", help="with --wandb: the W&B project (default: the sweep's, else kbr)")
    p.add_argument("--wandb-entity", help="with --wandb: the W&B entity (default: the sweep's, else your default)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    from kbr.report.build import ReportError, build_report
    from kbr.report.wandb_report import publish_report, write_report_spec

    if args.n_boot < 100:
        print(f"kbr-report: error: --n-boot {args.n_boot}: expected at least 100 resamples", file=sys.stderr)
        return 2
    try:
        rep = build_report(args.root, args.out, datasets=args.datasets, metrics=args.metrics, ckpt=args.ckpt,
                           align=args.align, baseline=args.baseline, with_published=args.with_published,
                           n_boot=args.n_boot, title=args.title)
    except ReportError as e:
        print(f"kbr-report: error: {e}", file=sys.stderr)
        return 2
    spec_path = write_report_spec(rep, project=args.wandb_project, entity=args.wandb_entity)
    out = Path(args.out)
    print(f"wrote {out / 'index.html'} ({len(rep.figures)} figures in {out / 'figures'}, numbers in {out / 'data'}, "
          f"W&B report spec {spec_path.name})")
    for v, i in rep.improvements.items():
        print(f"  {v}: P(better than {rep.table.baseline}) = {i.point:.3f}, 95 % interval over seeds "
              f"[{i.low:.3f}, {i.high:.3f}], over seeds and tasks [{i.low_tasks:.3f}, {i.high_tasks:.3f}] ({i.verdict})")
    if rep.rank_test is not None:
        rt = rep.rank_test
        print(f"  rank test over {rt.n_tasks} tasks: p = {rt.p_value:.3g}, critical difference {rt.cd:.2f}")
    if args.wandb:
        try:
            url = publish_report(rep, spec_path)
        except Exception as e:  # noqa: BLE001 - the page and the spec are written; W&B is a copy
            print(f"kbr-report: W&B report not created ({type(e).__name__}: {e}); the spec is in {spec_path}",
                  file=sys.stderr)
            return 1
        print(f"W&B report: {url}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
