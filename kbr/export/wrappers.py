"""The networks as they are exported: plain tensor-in, tensors-out modules around a :class:`KBRModel`.

The exported graph is traced, so a Python ``if`` on the input size (``DepthNet.forward``'s own check)
becomes a constant of the trace. The size check of the TorchScript files is therefore a scripted
function (:func:`check_image`): a traced module keeps a scripted call as a call, control flow and
error message included. The ONNX files leave it out (ONNX has no op that raises); their runners
(:mod:`kbr.export.runtime`) check the size before calling onnxruntime, with the same message.
"""
from __future__ import annotations

import warnings

import torch
from torch import Tensor, nn

from kbr.geometry import sigmoid_to_depth
from kbr.predict import KBRModel

__all__ = ["DepthExport", "PoseExport", "check_image"]


def _check_image(x: Tensor, name: str) -> Tensor:
    """:func:`kbr.export.runtime.size_error` in TorchScript; returns ``x`` (a traced module can call a
    scripted function only for a tensor result). At least 64 a side: the decoder reflection-pads
    its stride-32 features, which needs two of them."""
    if x.dim() != 4 or x.shape[1] != 3:
        raise ValueError(name + " must be B x 3 x H x W (RGB in [0, 1]), got " + str(x.dim()) + " dimensions")
    h, w = x.shape[2], x.shape[3]
    if h % 32 != 0 or w % 32 != 0 or h < 64 or w < 64:
        raise ValueError(name + " height and width must be multiples of 32 and at least 64, got "
                         + str(h) + "x" + str(w) + " (resize it, e.g. to 384x640)")
    return x


with warnings.catch_warnings():
    # torch.jit is deprecated in favour of torch.export, yet it is what TorchScript files are made of.
    warnings.simplefilter("ignore", FutureWarning)
    check_image = torch.jit.script(_check_image)


class DepthExport(nn.Module):
    """(B, 3, H, W) images in [0, 1] -> the finest sigmoid disparity (B, 1, H, W), or with
    ``depth=True`` depth in the checkpoint's range (``kbr.geometry.sigmoid_to_depth``)."""

    def __init__(self, model: KBRModel, depth: bool = False, check: bool = True):
        super().__init__()
        self.net = model.depth
        self.depth, self.check = bool(depth), bool(check)
        self.min_depth, self.max_depth = model.min_depth, model.max_depth

    @property
    def input_names(self) -> list[str]:
        return ["image"]

    @property
    def output_names(self) -> list[str]:
        return ["depth" if self.depth else "disparity"]

    def forward(self, image: Tensor) -> Tensor:
        if self.check:
            image = check_image(image, "image")
        disp = self.net(image)[0]
        return sigmoid_to_depth(disp, self.min_depth, self.max_depth) if self.depth else disp


class PoseExport(nn.Module):
    """(target, support) images (B, 3, H, W) in [0, 1] -> what ``PoseNet`` gives, unchanged: ``T``
    (B, 4, 4), the transform target -> support, and with learned intrinsics ``K`` (B, 4, 4) in
    pixels of the input's grid."""

    def __init__(self, model: KBRModel, check: bool = True):
        super().__init__()
        if model.pose is None:
            raise ValueError("no pose network")
        self.net = model.pose
        self.check, self.learn_K = bool(check), bool(model.learn_K)

    @property
    def input_names(self) -> list[str]:
        return ["target", "support"]

    @property
    def output_names(self) -> list[str]:
        return ["T", "K"] if self.learn_K else ["T"]

    def forward(self, target: Tensor, support: Tensor) -> Tensor | tuple[Tensor, Tensor]:
        if self.check:
            target, support = check_image(target, "target"), check_image(support, "support")
        T, K = self.net(target, support)
        return T if K is None else (T, K)
