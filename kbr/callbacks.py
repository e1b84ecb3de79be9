"""Training plumbing that is not the method: atomic checkpoints, W&B set-up."""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

log = logging.getLogger(__name__)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Write to ``<path>.tmp`` and rename: a crash mid-save never corrupts ``last.ckpt``."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options=None) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(checkpoint, tmp)
        os.replace(tmp, path)


def make_wandb_logger(**kwargs):
    """WandbLogger that goes offline, and says so, when no API key is configured."""
    from lightning.pytorch.loggers import WandbLogger

    mode = os.environ.get("WANDB_MODE", "")
    has_key = bool(os.environ.get("WANDB_API_KEY")) or (Path.home() / ".netrc").is_file() and \
        "api.wandb.ai" in (Path.home() / ".netrc").read_text()
    if not has_key and mode != "disabled":
        log.warning("No W&B API key found (WANDB_API_KEY or ~/.netrc): logging offline to %s. "
                    "Sync later with `wandb sync`.", kwargs.get("save_dir", "."))
        kwargs["offline"] = True
    Path(kwargs.get("save_dir", ".")).mkdir(parents=True, exist_ok=True)
    return WandbLogger(**kwargs)
