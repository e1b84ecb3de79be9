"""Depth network: timm encoder + DispNet/Monodepth2-style decoder with multi-scale sigmoid disparity."""
from __future__ import annotations

import torch
from torch import Tensor, nn
import torch.nn.functional as F

from kbr.nets.registry import IMAGENET_MEAN, IMAGENET_STD, create_encoder


class ConvBlock(nn.Sequential):
    """Reflection-padded 3x3 convolution followed by ELU."""

    def __init__(self, in_ch: int, out_ch: int, act: bool = True):
        layers = [nn.ReflectionPad2d(1), nn.Conv2d(in_ch, out_ch, 3)]
        if act:
            layers.append(nn.ELU(inplace=True))
        super().__init__(*layers)


class DispDecoder(nn.Module):
    """Upsamples from the deepest encoder stride to full resolution, one stride-2 step at a time.

    At each step the features are concatenated with the encoder skip at the same stride, when the
    encoder has one (ConvNeXt has no stride-2 stage, ResNet does). Disparities are predicted at the
    ``num_scales`` finest strides (1, 2, 4, 8 for four scales).
    """

    def __init__(self, enc_channels: list[int], enc_strides: list[int], num_scales: int = 4,
                 channels: tuple[int, ...] = (16, 32, 64, 128, 256)):
        super().__init__()
        self.skips = dict(zip(enc_strides, enc_channels))
        top = max(enc_strides)
        n_steps = top.bit_length() - 1
        if len(channels) < n_steps:
            raise ValueError(f"decoder channels {channels} too short for an encoder of stride {top}")
        self.strides = [top // 2 ** (i + 1) for i in range(n_steps)]  # e.g. 16, 8, 4, 2, 1
        self.num_scales = num_scales
        self.convs0, self.convs1, self.heads = nn.ModuleList(), nn.ModuleList(), nn.ModuleDict()
        in_ch = self.skips[top]
        for s in self.strides:
            out_ch = channels[s.bit_length() - 1]
            self.convs0.append(ConvBlock(in_ch, out_ch))
            self.convs1.append(ConvBlock(out_ch + self.skips.get(s, 0), out_ch))
            if s < 2 ** num_scales:
                self.heads[str(s)] = ConvBlock(out_ch, 1, act=False)
            in_ch = out_ch

    def forward(self, feats: dict[int, Tensor]) -> dict[int, Tensor]:
        """``feats`` maps stride -> feature; returns scale index -> sigmoid disparity (B, 1, h, w)."""
        x = feats[max(feats)]
        out = {}
        for s, c0, c1 in zip(self.strides, self.convs0, self.convs1):
            x = F.interpolate(c0(x), scale_factor=2, mode="nearest")
            if s in feats:
                skip = feats[s]
                if skip.shape[-2:] != x.shape[-2:]:
                    x = F.interpolate(x, size=skip.shape[-2:], mode="nearest")
                x = torch.cat([x, skip], 1)
            x = c1(x)
            if str(s) in self.heads:
                out[s.bit_length() - 1] = torch.sigmoid(self.heads[str(s)](x))
        return out


class DepthNet(nn.Module):
    """Image (B, 3, H, W) in [0, 1] -> {scale: sigmoid disparity} with scale s at stride 2**s.

    H and W must be multiples of 32 (the encoder's output stride).
    """

    def __init__(self, encoder: str = "convnext_base", pretrained: bool | str = True, num_scales: int = 4,
                 decoder_channels: tuple[int, ...] = (16, 32, 64, 128, 256)):
        super().__init__()
        self.encoder = create_encoder(encoder, pretrained=pretrained)
        info = self.encoder.feature_info
        self.decoder = DispDecoder(info.channels(), info.reduction(), num_scales, tuple(decoder_channels))
        self.num_scales = num_scales
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.strides = info.reduction()

    def forward(self, image: Tensor) -> dict[int, Tensor]:
        h, w = image.shape[-2:]
        if h % 32 or w % 32:
            raise ValueError(f"DepthNet input must have sides divisible by 32, got {h}x{w}")
        feats = self.encoder((image - self.mean) / self.std)
        return self.decoder(dict(zip(self.strides, feats)))
