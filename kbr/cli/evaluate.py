"""`kbr-eval ckpt=PATH eval=NAME [key=value ...]`: a checkpoint evaluated on a configured dataset.

One grammar, Hydra's: overrides of ``conf/evaluate.yaml`` (``kbr-eval --help`` lists its keys,
``kbr-eval ... --cfg job`` prints the composed config). The work is :func:`kbr.eval.pipeline.evaluate_checkpoint`;
exported arrays are evaluated with ``kbr-eval-arrays``.
"""
from __future__ import annotations

import logging
import sys

import hydra
from omegaconf import DictConfig

from kbr.config import CONFIG_DIR, config_group_error, register_resolvers

USAGE = "kbr-eval ckpt=PATH eval=NAME [align=lsqr] [key=value ...]   (exported arrays: kbr-eval-arrays)"


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="evaluate")
def hydra_main(cfg: DictConfig) -> None:
    from omegaconf.errors import MissingMandatoryValue

    from kbr.eval.datasets import DatasetNotFound
    from kbr.eval.pipeline import evaluate_checkpoint

    logging.basicConfig(level=logging.INFO, format="[%(name)s] %(message)s")
    try:
        if cfg.get("ckpt", None) is None:
            raise MissingMandatoryValue("ckpt")
        evaluate_checkpoint(cfg)
    except MissingMandatoryValue:
        fail("ckpt=PATH is required (e.g. kbr-eval ckpt=outputs/.../checkpoints/last.ckpt eval=syns_val align=lsqr)")
    except (DatasetNotFound, FileNotFoundError, KeyError, ValueError, PermissionError) as e:
        fail(str(e.args[0] if e.args else e))


def fail(message: str) -> None:
    print(f"kbr-eval: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def command_line_error(argv: list[str]) -> str | None:
    """What is wrong with the command line before Hydra composes anything (its own messages for these
    are multi-line reports with exit code 1)."""
    options = [a for a in argv if a.startswith("-") and a not in ("--help", "-h", "--cfg", "-c", "--resolve",
                                                                   "--info", "-i", "--package", "-p", "--hydra-help")]
    if options:
        return (f"unknown option(s) {options}: kbr-eval takes key=value overrides ({USAGE}); "
                "exported .npz arrays are evaluated with kbr-eval-arrays --preds ... --targets ...")
    return config_group_error(argv, skip={"hydra", "smoke"})


def main(argv: list[str] | None = None) -> int:
    """Entry point; ``argv`` (tests, scripts) instead of ``sys.argv[1:]``. Returns the exit code."""
    saved = list(sys.argv)
    if argv is not None:
        sys.argv = [saved[0] if saved else "kbr-eval", *argv]
    try:
        if msg := command_line_error(sys.argv[1:]):
            print(f"kbr-eval: error: {msg}", file=sys.stderr)
            return 2
        register_resolvers()
        try:
            hydra_main()
        except SystemExit as e:
            return int(e.code or 0) if not isinstance(e.code, str) else 2
        return 0
    finally:
        sys.argv = saved


if __name__ == "__main__":
    sys.exit(main())
