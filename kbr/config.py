"""Hydra/OmegaConf helpers shared by the entry points."""
from __future__ import annotations

from pathlib import Path

from omegaconf import OmegaConf

# conf/ lives at the repository root; an installed (non-editable) package ships a copy in kbr/conf.
_REPO_CONF = Path(__file__).resolve().parent.parent / "conf"
CONFIG_DIR = _REPO_CONF if _REPO_CONF.is_dir() else Path(__file__).resolve().parent / "conf"


def register_resolvers() -> None:
    """``${pad3:42}`` -> '042', the seed folder naming of the published results."""
    if not OmegaConf.has_resolver("pad3"):
        OmegaConf.register_new_resolver("pad3", lambda x: f"{int(x):03d}")
