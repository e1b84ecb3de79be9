"""`kbr-train` / `python train.py`: Hydra-composed training, then evaluation on the test split."""
from __future__ import annotations

import sys

import hydra
from omegaconf import DictConfig

from kbr.config import CONFIG_DIR, register_resolvers
from kbr.train import ddp_children_run_this_job, run

register_resolvers()


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="train")
def hydra_main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    from kbr.config import ConfigurationError
    from kbr.tracking import is_multirun

    with ddp_children_run_this_job():
        try:
            run(cfg)
        except ConfigurationError as e:
            # One job of a multirun fails as a job (the sweep goes on); a single run says why in one line.
            if is_multirun(HydraConfig.get().mode):
                raise
            print(f"kbr-train: error: {e}", file=sys.stderr)
            raise SystemExit(2) from None


def missing_launcher_plugin(argv: list[str]) -> str | None:
    """The error for ``hydra/launcher=slurm`` without the submitit plugin (Hydra's own message only
    says that a config group option is missing)."""
    if not any(a.split("=", 1) == ["hydra/launcher", "slurm"] for a in argv):
        return None
    try:
        import hydra_plugins.hydra_submitit_launcher  # noqa: F401
    except ImportError:
        return ('kbr-train: error: hydra/launcher=slurm needs the submitit launcher plugin: '
                'pip install -e ".[slurm]" (hydra-submitit-launcher)')
    return None


def command_line_error(argv: list[str]) -> str | None:
    """What is wrong with the command line or the environment before anything runs or is written."""
    from kbr.config import config_group_error, path_env_error, smoke_enabled

    try:
        smoke_enabled()
    except ValueError as e:
        return str(e)
    return missing_launcher_plugin(argv) or config_group_error(argv) or path_env_error()


def flags_first(argv: list[str]) -> list[str]:
    """``-m``/``--multirun`` anywhere on the line, as users type it (``... seed=1,2 -m hydra/launcher=slurm``):
    Hydra's argparse takes overrides only on one side of a flag, so flags without a value go first."""
    flags = [a for a in argv if a in ("-m", "--multirun")]
    return flags + [a for a in argv if a not in flags]


def main() -> None:
    sys.argv[1:] = flags_first(sys.argv[1:])
    if msg := command_line_error(sys.argv[1:]):
        print(msg if msg.startswith("kbr-train:") else f"kbr-train: error: {msg}", file=sys.stderr)
        raise SystemExit(2)
    hydra_main()


if __name__ == "__main__":
    main()
