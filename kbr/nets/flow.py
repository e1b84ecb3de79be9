"""A fixed (parameter-free) optical-flow stem for small pose networks trained from scratch.

A pose network that sees the two frames stacked as channels has to discover correspondence before
it can read motion off it; at the CPU demo's budget (a few hundred steps from scratch) the embedded
dataset's pose network never did: forward and backward pairs got the same translation. This stem
hands the network the correspondence: a local correlation of contrast-normalised texture between
target and support, soft-argmaxed into a displacement at three pyramid levels (1/2, 1/4 and 1/8:
reach of +-R pixels at each, so +-8R at full resolution), then averaged onto a fixed grid of cells
over the image. What is learned (the head in ``kbr.nets.pose``) maps that flow field to the motion
and the camera; the stem itself has no weights and no gradient.

Pure functions over batched tensors; always computed in fp32 (autocast off), whatever the networks
run in.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def box_filter(x: Tensor, radius: int) -> Tensor:
    """Mean over a (2r+1)^2 window, borders replicated. Pooled channels-last: on the CPU the
    channels-first kernel took 60 % of the stem's time (5x faster on 49 channels at 48x80)."""
    if radius == 0:
        return x
    k = 2 * radius + 1
    x = F.pad(x, (radius,) * 4, mode="replicate").contiguous(memory_format=torch.channels_last)
    return F.avg_pool2d(x, k, stride=1).contiguous()


def normalised_texture(gray: Tensor, radius: int = 2, eps: float = 1e-3) -> Tensor:
    """High-passed intensity divided by its local RMS: invariant to local brightness and contrast, so
    photometric jitter and shading do not move the correlation peak."""
    hp = gray - box_filter(gray, radius)
    return hp / torch.sqrt(box_filter(hp * hp, radius) + eps)


def soft_flow(a: Tensor, b: Tensor, radius: int = 3, window: int = 2, temperature: float = 0.03) -> Tensor:
    """Displacement of ``a``'s pixels in ``b`` (B, 3, H, W) for single-channel ``a``, ``b``: the
    soft-argmax ``(u, v)`` in pixels over the (2r+1)^2 candidate shifts of a window-averaged
    correlation, and the softmax's peak probability (how sure the match is: low on flat texture)."""
    n, c, h, w = a.shape
    if c != 1:
        raise ValueError(f"soft_flow compares single-channel images, got {c} channels")
    k = 2 * radius + 1
    # All shifts at once: channel i of the unfolded support is the support shifted by shift i
    # (row-major over dy, then dx), the same order as the displacement table below.
    shifted = F.unfold(F.pad(b, (radius,) * 4, mode="replicate"), k).view(n, k * k, h, w)
    prob = torch.softmax(box_filter(a * shifted, window) / temperature, 1)
    r = torch.arange(-radius, radius + 1, dtype=a.dtype, device=a.device)
    u = (prob * r.repeat(k).view(1, -1, 1, 1)).sum(1, keepdim=True)
    v = (prob * r.repeat_interleave(k).view(1, -1, 1, 1)).sum(1, keepdim=True)
    return torch.cat([u, v, prob.amax(1, keepdim=True)], 1)


def _cell_weights(n: Tensor | int, cells: int, like: Tensor) -> Tensor:
    """(cells, n) averaging weights of adaptive pooling's cells over n positions: cell i spans
    [floor(i n / cells), ceil((i + 1) n / cells))."""
    pos = torch.arange(n, device=like.device).view(1, -1)
    i = torch.arange(cells, device=like.device).view(-1, 1)
    start = torch.div(i * n, cells, rounding_mode="floor")
    end = torch.div((i + 1) * n + cells - 1, cells, rounding_mode="floor")
    w = ((pos >= start) & (pos < end)).to(like.dtype)
    return w / w.sum(1, keepdim=True)


def grid_mean(x: Tensor, grid: tuple[int, int]) -> Tensor:
    """``adaptive_avg_pool2d(x, grid)`` as two matrix products, so that it exports to ONNX with the
    input size dynamic (the exporter cannot size an adaptive pool)."""
    rows = _cell_weights(x.shape[-2], grid[0], x)
    cols = _cell_weights(x.shape[-1], grid[1], x)
    return torch.matmul(torch.matmul(rows, x), cols.transpose(0, 1))


class GridMean(nn.Module):
    def __init__(self, grid: tuple[int, int]):
        super().__init__()
        self.grid = tuple(grid)

    def forward(self, x: Tensor) -> Tensor:
        return grid_mean(x, self.grid)


class FeatureInfo:
    """The part of timm's ``feature_info`` that the pose network reads."""

    def __init__(self, channels: int, reduction: int):
        self._channels, self._reduction = channels, reduction

    def channels(self) -> list[int]:
        return [self._channels]

    def reduction(self) -> list[int]:
        return [self._reduction]


class FlowPyramidEncoder(nn.Module):
    """(B, 6, H, W) stacked target and support (any per-channel normalisation) -> one feature map
    (B, 3 x levels, *grid): per level the flow ``(u / W, v / H)`` x ``flow_gain`` and the match
    confidence, averaged over ``grid`` cells (a fixed grid in normalised image coordinates, so any
    input size gives the same layout)."""

    def __init__(self, levels: tuple[int, ...] = (1, 2, 3), radius: int = 3, grid: tuple[int, int] = (8, 8),
                 flow_gain: float = 10.0, in_chans: int = 6):
        super().__init__()
        if in_chans != 6:
            raise ValueError(f"the flow stem compares two RGB frames: in_chans must be 6, got {in_chans}")
        self.levels, self.radius, self.grid, self.flow_gain = tuple(levels), int(radius), tuple(grid), float(flow_gain)
        self.feature_info = FeatureInfo(3 * len(self.levels), 2 ** max(self.levels))

    def forward(self, x: Tensor) -> list[Tensor]:
        with torch.no_grad(), torch.autocast(x.device.type, enabled=False):
            x = x.float().contiguous()
            h, w = x.shape[-2:]
            target, support = x[:, :3].mean(1, keepdim=True), x[:, 3:].mean(1, keepdim=True)
            out = []
            for level in self.levels:
                s = 2 ** level
                if h < s or w < s:
                    raise ValueError(f"input {h}x{w} is too small for the flow stem's 1/{s} level")
                a, b = F.avg_pool2d(target, s), F.avg_pool2d(support, s)
                flow = soft_flow(normalised_texture(a), normalised_texture(b), self.radius)
                # Tensor ops on the traced sizes (not a Python float of them): an exported network
                # scales by the size it is run at.
                u = flow[:, :1] * (s * self.flow_gain) / x.shape[-1]
                v = flow[:, 1:2] * (s * self.flow_gain) / x.shape[-2]
                flow = torch.cat([u, v, flow[:, 2:]], 1)
                out.append(grid_mean(flow, self.grid))
            return [torch.cat(out, 1)]
