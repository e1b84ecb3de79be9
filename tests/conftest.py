import os
from pathlib import Path

import pytest
import torch

torch.set_num_threads(2)
os.environ.setdefault("WANDB_MODE", "disabled")

# The tiny embedded dataset used across tests (the same values as the overrides below).
TINY_DATA = dict(seed=3, n_train_seqs=2, n_test_seqs=2, frames_per_seq=10, test_frames_per_seq=3, keep=6, every=8)


def tiny_overrides(root: Path, out_dir: Path) -> list[str]:
    """Hydra overrides for a seconds-long CPU run on the tiny dataset."""
    return [f"data.root={root}", *(f"data.prepare.{k}={v}" for k, v in TINY_DATA.items()),
            "data.dataset.shape=[64,96]", "data.dataset.portrait_shape=[96,64]",
            "data.ref_shape=[64,96]", "data.eval.n_pixels=6144", "data.batch_size=2", "data.num_workers=0",
            "model.depth_net.encoder=test_resnet", "model.pose_net.encoder=test_resnet",
            "model.pose_net.hidden=16", "logger=csv", "callbacks.progress=null",
            f"hydra.run.dir={out_dir}"]


@pytest.fixture(scope="session")
def tiny_synthetic(tmp_path_factory) -> Path:
    """A small rendered dataset shared by the data and smoke tests."""
    from kbr.data.synthetic import ensure_synthetic_dataset

    root = tmp_path_factory.mktemp("data") / "synthetic_tiny"
    return ensure_synthetic_dataset(root, **TINY_DATA)
