"""Pose network (target ⊕ support -> relative pose) with optional learned-intrinsics branches."""
from __future__ import annotations

import torch
from torch import Tensor, nn
import torch.nn.functional as F

from kbr.geometry import make_intrinsics, pose_vector_to_matrix
from kbr.nets.registry import IMAGENET_MEAN, IMAGENET_STD, create_encoder


class PoseHead(nn.Module):
    """Monodepth2-style regression head: squeeze, two 3x3 convs, 1x1 to ``out``, spatial mean."""

    def __init__(self, in_ch: int, out: int, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_ch, hidden, 1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, out, 1),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x).mean(dim=(2, 3))


class PoseNet(nn.Module):
    """(target, support) images in [0, 1] -> transform target->support (B, 4, 4) and, when
    ``learn_K``, intrinsics (B, 4, 4) for the input's pixel grid.

    Focal lengths use a softplus and the principal point a sigmoid, both normalised by the image
    width/height and scaled back to pixels, so the same prediction is valid at any input size.
    """

    def __init__(self, encoder: str = "convnext_tiny", pretrained: bool = True, learn_K: bool = False,
                 out_scale: float = 0.01, hidden: int = 256):
        super().__init__()
        self.encoder = create_encoder(encoder, pretrained=pretrained, in_chans=6)
        ch = self.encoder.feature_info.channels()[-1]
        self.pose = PoseHead(ch, 6, hidden)
        self.learn_K = learn_K
        if learn_K:
            self.focal = PoseHead(ch, 2, hidden)
            self.centre = PoseHead(ch, 2, hidden)
        self.out_scale = out_scale
        mean, std = torch.tensor(IMAGENET_MEAN * 2), torch.tensor(IMAGENET_STD * 2)
        self.register_buffer("mean", mean.view(1, 6, 1, 1), persistent=False)
        self.register_buffer("std", std.view(1, 6, 1, 1), persistent=False)

    def forward(self, target: Tensor, support: Tensor) -> tuple[Tensor, Tensor | None]:
        x = (torch.cat([target, support], 1) - self.mean) / self.std
        feat = self.encoder(x)[-1]
        pose = self.out_scale * self.pose(feat)
        T = pose_vector_to_matrix(pose[:, :3], pose[:, 3:])
        if not self.learn_K:
            return T, None
        h, w = target.shape[-2:]
        f = F.softplus(self.focal(feat))
        c = torch.sigmoid(self.centre(feat))
        # Pixel centres sit at integers, so the image centre is at (w - 1) / 2.
        K = make_intrinsics(f[:, 0] * w, f[:, 1] * h, c[:, 0] * w - 0.5, c[:, 1] * h - 0.5)
        return T, K.to(feat.device)
