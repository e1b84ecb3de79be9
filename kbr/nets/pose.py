"""Pose network (target ⊕ support -> relative pose) with optional learned-intrinsics heads.

Layer for layer the official KBR pose network, so its checkpoints load strictly (``kbr.checkpoints``):
a timm encoder on the channel-stacked pair, one shared 1x1 "squeeze" convolution, and one small
head per output (pose, focal lengths, principal point).
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from kbr.geometry import intrinsics_from_normalised, pose_vector_to_matrix
from kbr.nets.flow import GridMean
from kbr.nets.registry import IMAGENET_MEAN, IMAGENET_STD, create_encoder


def conv_relu(in_ch: int, out_ch: int, kernel_size: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, kernel_size, padding=kernel_size // 2), nn.ReLU(inplace=True))


def regression_head(ch: int, out: int, act: nn.Module | None = None) -> nn.Sequential:
    """Two 3x3 conv+ReLU, a 1x1 projection to ``out`` channels, global average, optional activation."""
    layers = [conv_relu(ch, ch, 3), conv_relu(ch, ch, 3), nn.Conv2d(ch, out, 1), nn.AdaptiveAvgPool2d(1), nn.Flatten()]
    if act is not None:
        layers.append(act)
    return nn.Sequential(*layers)


def grid_head(ch: int, out: int, grid: tuple[int, int], width: int, act: nn.Module | None = None) -> nn.Sequential:
    """The features averaged onto a fixed grid, flattened, and an MLP: where in the image a motion
    appears is kept (a global average cannot tell expansion from contraction)."""
    layers = [GridMean(tuple(grid)), nn.Flatten(), nn.Linear(ch * grid[0] * grid[1], width),
              nn.ReLU(inplace=True), nn.Linear(width, out)]
    if act is not None:
        layers.append(act)
    return nn.Sequential(*layers)


class PoseNet(nn.Module):
    """(target, support) images in [0, 1] -> transform target->support (B, 4, 4) and, when
    ``learn_K``, intrinsics (B, 4, 4) for the input's pixel grid.

    ``head="pool"`` is the official network (3x3 convolutions, global average); ``head="grid"``
    averages the squeezed features onto ``grid`` cells and regresses with an MLP of ``head_width``
    (the CPU demo, with the ``flow_pyramid`` stem of ``kbr.nets.flow``).

    Focal lengths use a softplus and the principal point a sigmoid, both as fractions of the image
    width/height and scaled to pixels (``convention``, see ``kbr.geometry``), so the same prediction
    is valid at any input size.
    """

    def __init__(self, encoder: str = "convnext_tiny", pretrained: bool | str = True, learn_K: bool = False,
                 out_scale: float = 0.01, hidden: int = 256, convention: str = "official",
                 head: str = "pool", grid: tuple[int, int] = (8, 8), head_width: int = 256,
                 zero_init_pose: bool = False):
        super().__init__()
        if head not in ("pool", "grid"):
            raise ValueError(f"model.pose_net.head must be 'pool' (official) or 'grid', got '{head}'")
        self.encoder = create_encoder(encoder, pretrained=pretrained, in_chans=6)
        ch = self.encoder.feature_info.channels()[-1]
        self.squeeze = conv_relu(ch, hidden, 1)
        if head == "pool":
            def make(out: int, act: nn.Module | None = None) -> nn.Sequential:
                return regression_head(hidden, out, act)
        else:
            def make(out: int, act: nn.Module | None = None) -> nn.Sequential:
                return grid_head(hidden, out, tuple(grid), head_width, act)
        # 12 outputs, of which the first 6 are used: the official network predicts a pose "per input
        # image" (an SfM-Learner legacy) and keeps the first; kept so its checkpoints load strictly.
        self.decoders = nn.ModuleDict({"pose": make(12)})
        if zero_init_pose:
            # The motion starts at the identity and grows only as it is learned: random initial rotations
            # move every pixel by f x angle, and the learned focal shrank to make that flow small.
            last = [m for m in self.decoders["pose"].modules() if isinstance(m, (nn.Linear, nn.Conv2d))][-1]
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
        self.learn_K = learn_K
        if learn_K:
            self.decoders["focal"] = make(2, nn.Softplus())
            self.decoders["offset"] = make(2, nn.Sigmoid())
        self.out_scale, self.convention = out_scale, convention
        mean, std = torch.tensor(IMAGENET_MEAN * 2), torch.tensor(IMAGENET_STD * 2)
        self.register_buffer("mean", mean.view(1, 6, 1, 1), persistent=False)
        self.register_buffer("std", std.view(1, 6, 1, 1), persistent=False)

    def forward_normalised(self, target: Tensor, support: Tensor) -> dict[str, Tensor]:
        """Raw outputs: ``pose`` (B, 6) axis-angle + translation, and with ``learn_K`` the normalised
        focal lengths ``fs`` and principal point ``cs`` (B, 2)."""
        x = (torch.cat([target, support], 1) - self.mean) / self.std
        feat = self.squeeze(self.encoder(x)[-1])
        out = {"pose": self.out_scale * self.decoders["pose"](feat)[:, :6]}
        if self.learn_K:
            out["fs"], out["cs"] = self.decoders["focal"](feat), self.decoders["offset"](feat)
        return out

    def forward(self, target: Tensor, support: Tensor) -> tuple[Tensor, Tensor | None]:
        out = self.forward_normalised(target, support)
        pose = out["pose"]
        T = pose_vector_to_matrix(pose[:, :3], pose[:, 3:])
        if not self.learn_K:
            return T, None
        h, w = target.shape[-2:]
        return T, intrinsics_from_normalised(out["fs"], out["cs"], h, w, self.convention).to(pose.device)
