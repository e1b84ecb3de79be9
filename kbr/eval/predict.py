"""Predictions of a trained depth network on an evaluation dataset, and loading it from a
``kbr-train`` checkpoint (framework-free: plain torch + the saved config)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from kbr.data.base import resize_image
from kbr.eval.datasets.base import EvalDataset


def run_dir_of(ckpt: Path) -> Path:
    """``<run>/checkpoints/<name>.ckpt`` -> ``<run>`` (``<root>/<experiment>/<variant>/<seed>``)."""
    ckpt = Path(ckpt)
    return ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent


def checkpoint_config(ckpt: Path, state: dict) -> dict:
    """The training config: stored in the checkpoint by KBRModule, else the run's .hydra/config.yaml."""
    if state.get("kbr_config"):
        return state["kbr_config"]
    from omegaconf import OmegaConf

    hydra_cfg = run_dir_of(ckpt) / ".hydra" / "config.yaml"
    if hydra_cfg.is_file():
        return OmegaConf.to_container(OmegaConf.load(hydra_cfg), resolve=False)
    raise KeyError(f"checkpoint '{ckpt}' holds no 'kbr_config' and '{hydra_cfg}' does not exist: "
                   "cannot tell which depth network to build")


def load_depth_net(ckpt: str | Path, device: str | torch.device = "cpu") -> torch.nn.Module:
    """The depth network of a checkpoint, in eval mode (no pretrained download: weights come from it)."""
    from hydra.utils import instantiate

    ckpt = Path(ckpt)
    if not ckpt.is_file():
        raise FileNotFoundError(f"checkpoint '{ckpt}' does not exist")
    # Lightning checkpoints hold more than tensors (hyper-parameters, loop state): our own files.
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    if "state_dict" not in state:
        raise KeyError(f"'{ckpt}' is not a Lightning checkpoint (no 'state_dict'; keys: {sorted(state)[:8]})")
    cfg = checkpoint_config(ckpt, state)
    try:
        net_cfg = dict(cfg["model"]["depth_net"])
    except (KeyError, TypeError):
        raise KeyError(f"the config of '{ckpt}' has no model.depth_net") from None
    net_cfg["pretrained"] = False
    net = instantiate(net_cfg)
    weights = {k[len("depth_net."):]: v for k, v in state["state_dict"].items() if k.startswith("depth_net.")}
    if not weights:
        raise KeyError(f"'{ckpt}' has no depth_net.* weights")
    net.load_state_dict(weights)
    return net.to(device).eval()


class _Images(Dataset):
    """Decoded network inputs, resized like the training frames (area when shrinking)."""

    def __init__(self, ds: EvalDataset, shape: tuple[int, int]):
        self.ds, self.shape = ds, tuple(shape)

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> torch.Tensor:
        img, _, _ = resize_image(self.ds.load_image(i), self.shape)
        return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)


@torch.no_grad()
def predict_dataset(depth_net: torch.nn.Module, ds: EvalDataset, shape: tuple[int, int], device="cpu",
                    batch_size: int = 8, num_workers: int = 0, progress: bool = True) -> np.ndarray:
    """(N, h, w) float32 scaleless disparities (the finest decoder scale) at the network ``shape``."""
    from tqdm import tqdm

    h, w = shape
    if h % 32 or w % 32:
        raise ValueError(f"network input shape must have sides divisible by 32, got {tuple(shape)}")
    loader = DataLoader(_Images(ds, shape), batch_size=batch_size, num_workers=num_workers, shuffle=False)
    depth_net.eval()
    out = np.zeros((len(ds), h, w), np.float32)
    i = 0
    for x in tqdm(loader, desc=f"predict {ds.name}", disable=not progress):
        x = x.to(device).float().div(255)
        disp = depth_net(x)[0][:, 0].float().cpu().numpy()
        out[i:i + len(disp)] = disp
        i += len(disp)
    return out
