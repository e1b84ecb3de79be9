"""`kbr-export`: a kbr or official KBR checkpoint's depth or pose network as an ONNX or TorchScript file.

    kbr-export --ckpt CKPT --format onnx|torchscript --out FILE [--depth | --pose] [--sizes HxW,...]
    kbr-export --run FILE [--shape H W] [--batch B]

The depth network takes a batch of RGB images B x 3 x H x W (float32 in [0, 1]; B, H and W dynamic,
H and W multiples of 32, at least 64) and gives the finest sigmoid disparity B x 1 x H x W, as
kbr.load_model's model(images); --depth gives depth in the checkpoint's range instead (0.1..100 for
KBR). --pose exports the pose network instead (one network per file): a (target, support) pair of
images -> T (B x 4 x 4, target -> support) and, with learned intrinsics, K (B x 4 x 4, pixels).

Before the file is kept it is read back and compared with PyTorch eager (onnxruntime on CPU for
ONNX, the TorchScript module for TorchScript) at --sizes and at batch 2; the largest difference
must be <= 1e-4 (relative where the value exceeds 1). ONNX files also pass onnx.checker. The file
is written to a temporary name and renamed only then: a failed check or any error leaves --out as
it was. --run FILE runs an exported file on random input of --shape (a smoke test, no checkpoint).

Bad input (missing checkpoint, no depth network, unknown --format, a missing --out folder, a size
that is not a multiple of 32 for --run) is one line on stderr and exit code 2; so is a failed check.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

PROG = "kbr-export"


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line (argparse prints the usage block first), exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{PROG}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", type=Path, help="checkpoint: kbr-train's (depth_net.*) or the official KBR release "
                   "(nets.depth.*) (default: none; required unless --run)")
    p.add_argument("--format", help="onnx or torchscript (default: none; required unless --run)")
    p.add_argument("--out", type=Path, help="file to write; its folder must exist (default: none; required unless "
                   "--run)")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--depth", action="store_true", help="output depth in the checkpoint's range instead of the "
                      "sigmoid disparity (default: disparity)")
    what.add_argument("--pose", action="store_true", help="export the pose network instead of the depth network "
                      "(default: depth)")
    p.add_argument("--sizes", default="192x320,384x640,320x1024",
                   help="input sizes HxW checked against PyTorch eager, comma-separated (default: "
                        "192x320,384x640,320x1024)")
    p.add_argument("--run", type=Path, metavar="FILE", help="run an exported file on random input instead "
                   "(default: export)")
    p.add_argument("--shape", type=int, nargs=2, default=(384, 640), metavar=("H", "W"),
                   help="--run: input height and width (default: 384 640)")
    p.add_argument("--batch", type=int, default=1, help="--run: batch size (default: 1)")
    p.add_argument("--threads", type=int, default=None,
                   help="CPU threads for PyTorch and onnxruntime (default: their choice)")
    return p


def _export(args) -> int:
    from kbr.export import export_checkpoint, parse_sizes

    missing = [f"--{k}" for k in ("ckpt", "format", "out") if getattr(args, k) is None]
    if missing:
        raise ValueError(f"{', '.join(missing)} required (or --run FILE)")
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    try:
        report = export_checkpoint(args.ckpt, args.format, args.out, depth=args.depth, pose=args.pose,
                                   sizes=parse_sizes(args.sizes))
    except ValueError as e:
        if getattr(e, "report", None) is not None:   # a failed check: show what was measured
            print(e.report.summary(), file=sys.stderr)
        raise
    print(report.summary())
    return 0


def _run(args) -> int:
    import numpy as np

    from kbr.export import load_exported

    if args.batch < 1:
        raise ValueError(f"--batch must be >= 1, got {args.batch}")
    model = load_exported(args.run, args.threads)
    rng = np.random.default_rng(0)
    inputs = [rng.random((args.batch, 3, *args.shape), dtype=np.float32) for _ in model.input_names]
    t = time.perf_counter()
    out = model.run(*inputs)
    seconds = time.perf_counter() - t
    shape = "x".join(map(str, inputs[0].shape))
    parts = [f"{k} {'x'.join(map(str, v.shape))} in [{v.min():.4g}, {v.max():.4g}]" for k, v in out.items()]
    print(f"{PROG}: {args.run} ({model.backend}, {model.metadata.get('network')} network): "
          f"{', '.join(model.input_names)} {shape} -> {'; '.join(parts)} in {seconds:.2f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads is not None and args.threads < 1:
        print(f"{PROG}: error: --threads must be >= 1, got {args.threads}", file=sys.stderr)
        return 2
    try:
        return _run(args) if args.run is not None else _export(args)
    except (FileNotFoundError, KeyError, ValueError, ImportError) as e:
        message = str(e.args[0] if e.args else e)
        print(f"{PROG}: error: {' '.join(message.split())}", file=sys.stderr)   # one line, whatever it holds
        return 2
    except OSError as e:   # e.g. a full disk while writing
        where = f" '{e.filename}':" if e.filename else ""
        print(f"{PROG}: error:{where} {e.strerror or e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
