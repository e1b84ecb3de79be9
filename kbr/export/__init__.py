"""A checkpoint's networks as ONNX or TorchScript files (the library behind ``kbr-export``).

- :func:`export_checkpoint` / :func:`export_model` trace the depth network (finest sigmoid
  disparity, or depth with ``depth=True``) or the pose network (``pose=True``: T and, with learned
  intrinsics, K) with dynamic batch, height and width, check the file against PyTorch eager at
  :data:`CHECK_SIZES` and write it atomically (:mod:`.convert`, :mod:`.wrappers`);
- :class:`OnnxDepth`, :class:`OnnxPose` run the ONNX files on onnxruntime, checking the input size
  first; :func:`load_exported` opens either format (:mod:`.runtime`).

Names load lazily: ``from kbr.export import OnnxDepth`` imports numpy and onnxruntime, not PyTorch.
"""
from __future__ import annotations

_CONVERT = ("FORMATS", "OPSET", "CHECK_SIZES", "TOLERANCE", "ExportError", "SizeCheck", "ExportReport",
            "export_checkpoint", "export_model", "parse_sizes")
_RUNTIME = ("MULTIPLE", "MIN_SIDE", "size_error", "read_metadata", "ExportedModel", "OnnxModel", "OnnxDepth",
            "OnnxPose", "TorchScriptModel", "load_exported")

__all__ = [*_CONVERT, *_RUNTIME]


def __getattr__(name: str):
    if name in _CONVERT:
        from kbr.export import convert

        return getattr(convert, name)
    if name in _RUNTIME:
        from kbr.export import runtime

        return getattr(runtime, name)
    raise AttributeError(f"module 'kbr.export' has no attribute '{name}'")
