"""Hydra/OmegaConf helpers shared by the entry points."""
from __future__ import annotations

import os
from pathlib import Path

import yaml
from omegaconf import OmegaConf

# The configs are package data (kbr/conf, also reached as the repository's top-level conf/ link), so
# that a wheel carries them and every install composes the same files.
CONFIG_DIR = Path(__file__).resolve().parent / "conf"


def register_resolvers() -> None:
    """``${pad3:42}`` -> '042', the seed folder naming of the published results;
    ``${kbr.if:cond,a,b}`` -> a when cond else b (e.g. load shapes that depend on a method toggle)."""
    if not OmegaConf.has_resolver("pad3"):
        OmegaConf.register_new_resolver("pad3", lambda x: f"{int(x):03d}")
    if not OmegaConf.has_resolver("kbr.if"):
        OmegaConf.register_new_resolver("kbr.if", lambda cond, a, b: a if cond else b)
    if not OmegaConf.has_resolver("kbr.run_tag"):
        OmegaConf.register_new_resolver("kbr.run_tag", run_tag)
    if not OmegaConf.has_resolver("kbr.slurm_gpus"):
        OmegaConf.register_new_resolver("kbr.slurm_gpus", slurm_gpus)
    if not OmegaConf.has_resolver("kbr.slurm_mem"):
        OmegaConf.register_new_resolver("kbr.slurm_mem", lambda per_device, devices: int(per_device) * slurm_tasks(devices))
    if not OmegaConf.has_resolver("kbr.slurm_tasks"):
        OmegaConf.register_new_resolver("kbr.slurm_tasks", slurm_tasks)
    if not OmegaConf.has_resolver("kbr.smoke"):
        OmegaConf.register_new_resolver("kbr.smoke", lambda data: str(data) if smoke_enabled() else "off")
    if not OmegaConf.has_resolver("kbr.smoke_accelerator"):
        OmegaConf.register_new_resolver("kbr.smoke_accelerator", smoke_accelerator)
    if not OmegaConf.has_resolver("kbr.cwd"):
        OmegaConf.register_new_resolver("kbr.cwd", lambda: os.getcwd())
    if not OmegaConf.has_resolver("kbr.package_dir"):
        # The folder of the kbr package (kbr/allocator.sh for the launcher's setup lines).
        OmegaConf.register_new_resolver("kbr.package_dir", lambda: str(Path(__file__).resolve().parent))


class ConfigurationError(ValueError):
    """A run that cannot start as configured, found before its first step (e.g. fixed intrinsics on a
    dataset without any): ``kbr-train`` prints the message as one line and exits with code 2."""


SMOKE_ENV = "KBR_SMOKE"
SMOKE_EVAL_IMAGES = 4   # images per evaluation dataset under KBR_SMOKE=1 (kbr-eval limit=)


def smoke_enabled() -> bool:
    """``KBR_SMOKE=1``: every budget shrinks (conf/smoke/), to check the whole pipeline in a minute."""
    value = os.environ.get(SMOKE_ENV, "").strip().lower()
    if value in ("", "0", "false", "no", "off"):
        return False
    if value in ("1", "true", "yes", "on"):
        return True
    raise ValueError(f"{SMOKE_ENV}={os.environ[SMOKE_ENV]!r}: expected 1 (shrink every budget for a smoke run) or 0")


def eval_limit(limit) -> int | None:
    """``limit=N``: the first N images of the split; unset: all, or SMOKE_EVAL_IMAGES under KBR_SMOKE=1."""
    if limit is None:
        return SMOKE_EVAL_IMAGES if smoke_enabled() else None
    if int(limit) < 1:
        raise ValueError(f"limit={limit}: expected a positive number of images (or null for all)")
    return int(limit)


def smoke_accelerator() -> str:
    import torch

    return "gpu" if torch.cuda.is_available() else "cpu"


def slurm_tasks(devices) -> int:
    """One SLURM task per trainer device: Lightning runs each DDP rank as a task under srun."""
    if isinstance(devices, (list, tuple)):
        return len(devices)
    n = int(devices)
    if n < 1:
        raise ValueError(f"trainer.devices={devices}: with hydra/launcher=slurm give the number of GPUs per "
                         "node explicitly (e.g. trainer.devices=4), SLURM must know how many tasks to start")
    return n


def slurm_gpus(accelerator: str, devices):
    """GPUs per node to request: the trainer's devices on GPU, none otherwise."""
    return slurm_tasks(devices) if str(accelerator) in ("gpu", "cuda", "auto") else None


def compose_config(overrides: list[str] | tuple[str, ...] = (), output_dir: str | Path = "outputs/compose",
                   config_name: str = "train"):
    """Compose the training config outside ``@hydra.main`` (tests, benchmarks, tools), with the
    ``hydra:`` interpolations that the configs use resolved against ``output_dir`` and the cwd."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import open_dict

    register_resolvers()
    GlobalHydra.instance().clear()
    with initialize_config_dir(str(CONFIG_DIR), version_base="1.3"):
        cfg = compose(config_name, overrides=list(overrides), return_hydra_config=True)
    with open_dict(cfg):
        cfg.hydra.runtime.output_dir = str(Path(output_dir).resolve())
        cfg.hydra.runtime.cwd = str(Path.cwd())
    HydraConfig.instance().set_config(cfg)
    return cfg


# Config groups a kbr-train command line may select; hydra/ is checked by Hydra itself, eval/ is kbr-eval's.
_CHECKED_GROUPS_SKIP = {"hydra", "eval", "smoke"}
_SWEEP_FUNCTIONS = ("choice(", "range(", "interval(", "glob(", "sort(", "shuffle(", "tag(")


def config_group_error(argv: list[str], config_dir: Path = CONFIG_DIR,
                       skip: set[str] | frozenset[str] = frozenset(_CHECKED_GROUPS_SKIP)) -> str | None:
    """One line naming a config-group choice on the command line that has no file (``preset=papr``,
    ``+experiment=ablate_nope``) and the options there are, or None. Hydra's own message for this
    is a multi-line traceback report with exit code 1."""
    for arg in argv:
        key, sep, value = arg.partition("=")
        group = key.lstrip("+~")
        if not sep or arg.startswith("-") or group in skip or not (config_dir / group).is_dir():
            continue
        if value.startswith(_SWEEP_FUNCTIONS) or value in ("", "null"):
            continue
        options = sorted(p.stem for p in (config_dir / group).glob("*.yaml"))
        for choice in value.split(","):
            if choice.strip() not in options:
                return (f"{group}={choice.strip()}: no such {group} (no {group}/{choice.strip()}.yaml in {config_dir}); "
                        f"expected one of: {', '.join(options)}")
    return None


def path_env_error() -> str | None:
    """KBR_LOG_DIR / KBR_DATA_DIR that cannot be the folder they name (a file, or not writable)."""
    from kbr.io import is_writable_dir

    for name, what in (("KBR_LOG_DIR", "runs and sweeps"), ("KBR_DATA_DIR", "datasets")):
        value = os.environ.get(name)
        if not value:
            continue
        p = Path(value)
        if p.exists() and not p.is_dir():
            return f"{name}={value} is a file; expected a folder for {what} (it is created when missing)"
        if name == "KBR_LOG_DIR" and not is_writable_dir(p):
            return f"{name}={value} is not writable; expected a folder this user can write {what} to"
    return None


# --- one run folder per override set ------------------------------------------------------------
SWEPT_KEYS_FILE = ".swept_keys"
# Swept keys that already have their own folder level: the variant (from the experiment) and the seed.
OWN_LEVEL_KEYS = {"seed", "experiment"}
MAX_TAG_LEN = 80


def swept_keys(task_overrides: list[str]) -> list[str]:
    """Keys that a multirun's command line sweeps (``k=a,b``, ``k=range(...)``, ...)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(list(task_overrides))
    return [o.get_key_element().lstrip("+~") for o in parsed if o.is_sweep_override()]


def run_tag(sweep_dir: str, task_overrides) -> str:
    """``"k=v,k2=v2/"`` for this job's values of the swept keys other than seed and experiment (a
    folder level between the variant and the seed), ``""`` when only those are swept. Long tags
    become ``h<hash>`` (the full overrides are in the run's ``.hydra/overrides.yaml``)."""
    f = Path(sweep_dir) / SWEPT_KEYS_FILE
    if not f.is_file():
        return ""
    keys = {k for k in (yaml.safe_load(f.read_text()) or []) if k not in OWN_LEVEL_KEYS}
    if not keys:
        return ""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parts = []
    for o in OverridesParser.create().parse_overrides(list(task_overrides)):
        key = o.get_key_element().lstrip("+~")
        if key in keys:
            parts.append(f"{key}={o.get_value_element_as_str()}")
    tag = ",".join(sorted(parts)).replace("/", "_").replace(" ", "")
    if len(tag) > MAX_TAG_LEN:
        import hashlib

        tag = "h" + hashlib.sha1(tag.encode()).hexdigest()[:10]
    return f"{tag}/" if tag else ""
