"""A checkpoint's depth (or pose) network to an ONNX or TorchScript file, checked before it is kept.

Both formats come from one trace of :mod:`kbr.export.wrappers`: ONNX through PyTorch's TorchScript-based
exporter (``dynamo=False``), TorchScript through ``torch.jit.trace``. The classic exporter turns the
networks (plain convolutions, resizes, LayerNorm, elementwise maths) into the same graph every time,
and needs neither ``onnxscript`` nor ``torch.export``'s shape constraints (which, here, reject the
dynamic H and W outright); PyTorch caps at 2.14.1 in this project, which still ships it.

Before the file replaces ``out`` it is read back and run at :data:`CHECK_SIZES` (and batch 2 at the
first), each output compared with PyTorch eager on the same seeded input; an ONNX file also passes
``onnx.checker.check_model``, a TorchScript file must reject a size that is not a multiple of 32.
It is written to a temporary sibling and renamed only when every check passes (``kbr.io.atomic_output``):
a failed check, or any error, leaves ``out`` as it was.
"""
from __future__ import annotations

import contextlib
import json
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from kbr.export.runtime import METADATA_KEY, MIN_SIDE, MULTIPLE, TORCHSCRIPT_EXTRA, OnnxModel, TorchScriptModel
from kbr.export.wrappers import DepthExport, PoseExport
from kbr.io import atomic_output
from kbr.predict import KBRModel, load_model

__all__ = ["FORMATS", "OPSET", "CHECK_SIZES", "TOLERANCE", "ExportError", "SizeCheck", "ExportReport",
           "export_checkpoint", "export_model", "parse_sizes"]

FORMATS = ("onnx", "torchscript")
#: ONNX opset 17: the first with a LayerNormalization op (ConvNeXt's norms export as one node, not
#: seven), run by every onnxruntime since 1.14 and by TensorRT 8.6+.
OPSET = 17
#: Export-time check sizes (H, W): the official quickstart's 384x640 among them.
CHECK_SIZES = ((192, 320), (384, 640), (320, 1024))
TOLERANCE = 1e-4


def _version() -> str:
    """kbr's installed version (importlib: ``kbr`` itself is the entry layer, above this one)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("kbr")
    except PackageNotFoundError:
        return "unknown"


class ExportError(ValueError):
    """Bad export options, or an exported file that does not reproduce PyTorch (one line; then
    ``report`` holds what was measured)."""

    def __init__(self, message: str, report: "ExportReport | None" = None):
        super().__init__(message)
        self.report = report


@dataclass
class SizeCheck:
    """One checked input shape: the largest |exported - eager| over every output element, and the
    same divided by max(1, |eager|), which is what is held to the tolerance: absolute for the
    disparity (in [0, 1]), relative for depth (up to 100) and K (in pixels)."""

    shape: tuple[int, int, int]   # (B, H, W)
    max_abs: float
    max_scaled: float


@dataclass
class ExportReport:
    out: Path
    format: str
    network: str                  # depth | pose
    outputs: list[str]
    checkpoint: Path
    checkpoint_format: str
    tolerance: float = TOLERANCE
    checks: list[SizeCheck] = field(default_factory=list)
    export_s: float = 0.0
    check_s: float = 0.0
    bytes: int = 0

    @property
    def max_scaled(self) -> float:
        return max((c.max_scaled for c in self.checks), default=float("nan"))

    @property
    def passed(self) -> bool:
        return bool(self.checks) and self.max_scaled <= self.tolerance

    def summary(self) -> str:
        fmt = f"ONNX opset {OPSET}" if self.format == "onnx" else "TorchScript"
        runner = "onnxruntime (CPU)" if self.format == "onnx" else "the TorchScript module read back"
        inputs = "image" if self.network == "depth" else "target, support"
        lines = [f"{self.network} network of '{self.checkpoint}' ({self.checkpoint_format} format) -> {self.out} "
                 f"({fmt}, {self.bytes / 2 ** 20:.1f} MiB, exported in {self.export_s:.1f} s)",
                 f"  inputs {inputs}: B x 3 x H x W, float32 in [0, 1], B, H, W dynamic (H, W multiples of "
                 f"{MULTIPLE}, >= {MIN_SIDE}); outputs: {', '.join(self.outputs)}",
                 f"  {runner} against PyTorch eager, same inputs ({self.check_s:.1f} s):",
                 f"    {'B x H x W':>14}  {'max |Δ|':>9}  {'max |Δ| / max(1, |eager|)':>25}"]
        lines += [f"    {'x'.join(map(str, c.shape)):>14}  {c.max_abs:9.2e}  {c.max_scaled:25.2e}" for c in self.checks]
        verdict = "ok" if self.passed else "FAILED"
        lines.append(f"  largest {self.max_scaled:.2e} (tolerance {self.tolerance:g}): {verdict}")
        return "\n".join(lines)


def parse_sizes(text: str) -> tuple[tuple[int, int], ...]:
    """``"192x320,384x640"`` -> ((192, 320), (384, 640)), each a valid network input."""
    sizes = []
    for item in filter(None, (s.strip() for s in text.split(","))):
        try:
            h, w = (int(v) for v in item.lower().split("x"))
        except ValueError:
            raise ExportError(f"--sizes: '{item}' is not HxW (e.g. 384x640)") from None
        if h % MULTIPLE or w % MULTIPLE or min(h, w) < MIN_SIDE:
            raise ExportError(f"--sizes: {h}x{w} is not a network input (multiples of {MULTIPLE}, >= {MIN_SIDE})")
        sizes.append((h, w))
    if not sizes:
        raise ExportError("--sizes: no size given")
    return tuple(sizes)


def _check_options(out: Path, fmt: str, depth: bool, pose: bool) -> None:
    if fmt not in FORMATS:
        raise ExportError(f"unknown format '{fmt}': choose {' or '.join(FORMATS)}")
    if fmt == "onnx":
        import importlib.util

        absent = [m for m in ("onnx", "onnxruntime") if importlib.util.find_spec(m) is None]
        if absent:
            raise ExportError(f"ONNX export needs {' and '.join(absent)}: pip install 'kbr[export]'")
    if out.is_dir():
        raise ExportError(f"--out '{out}' is a folder: give the file to write (e.g. {out / f'kbr.{fmt}'})")
    if not out.parent.is_dir():
        raise ExportError(f"--out '{out}': folder '{out.parent}' does not exist")
    if depth and pose:
        raise ExportError("--depth maps the depth network's output; --pose exports the pose network instead: "
                          "choose one (one network per file)")


@torch.no_grad()
def _inputs(wrapper: nn.Module, shape: tuple[int, int, int], seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    n = 1 if isinstance(wrapper, DepthExport) else 2
    return tuple(torch.rand(shape[0], 3, *shape[1:], generator=g) for _ in range(n))


@contextlib.contextmanager
def _quiet():
    """Silence the tracer's expected warnings: Python ints of traced shapes (the size checks and the
    decoder's skip-size test, constant for sides that are multiples of 32), the legacy exporter's
    notice and its constant-folding note on strided slices. Anything else still shows."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export", category=DeprecationWarning)
        warnings.filterwarnings("ignore", message="Constant folding", category=UserWarning)
        # torch.jit is deprecated in favour of torch.export, yet it is what TorchScript files are made of.
        warnings.filterwarnings("ignore", message=r"`torch\.jit\.", category=FutureWarning)
        yield


def _write(wrapper: nn.Module, fmt: str, path: Path, example: tuple[torch.Tensor, ...], metadata: dict) -> None:
    with _quiet():
        if fmt == "onnx":
            import onnx

            dims = {0: "batch", 2: "height", 3: "width"}
            axes = {name: dims for name in wrapper.input_names}
            axes |= {name: {0: "batch"} if name in ("T", "K") else dims for name in wrapper.output_names}
            torch.onnx.export(wrapper, example, str(path), dynamo=False, opset_version=OPSET,
                              input_names=wrapper.input_names, output_names=wrapper.output_names,
                              dynamic_axes=axes, do_constant_folding=True)
            model = onnx.load(str(path))
            model.metadata_props.add(key=METADATA_KEY, value=json.dumps(metadata))
            model.producer_name, model.producer_version = "kbr-export", _version()
            onnx.save(model, str(path))
            onnx.checker.check_model(str(path), full_check=True)
        else:
            traced = torch.jit.trace(wrapper, example, check_trace=False)
            torch.jit.save(traced, str(path), _extra_files={TORCHSCRIPT_EXTRA: json.dumps(metadata)})


@torch.no_grad()
def _verify(wrapper: nn.Module, fmt: str, path: Path, sizes, report: ExportReport) -> None:
    runner = OnnxModel(path) if fmt == "onnx" else TorchScriptModel(path)
    shapes = [(1, h, w) for h, w in sizes] + [(2, *sizes[0])]   # batch 2: the batch axis is dynamic too
    for i, shape in enumerate(shapes):
        inputs = _inputs(wrapper, shape, seed=i)
        ref = wrapper(*inputs)
        ref = [t.numpy() for t in (ref if isinstance(ref, tuple) else (ref,))]
        got = runner.run(*(t.numpy() for t in inputs))
        diffs = [np.abs(got[name] - r) for name, r in zip(report.outputs, ref)]
        scaled = [d / np.maximum(1.0, np.abs(r)) for d, r in zip(diffs, ref)]
        report.checks.append(SizeCheck(shape, max(float(d.max()) for d in diffs),
                                       max(float(s.max()) for s in scaled)))
    if fmt == "torchscript":   # the file's own size check must have survived the trace
        bad = tuple(np.zeros((1, 3, sizes[0][0] + MULTIPLE // 2, sizes[0][1]), np.float32)
                    for _ in wrapper.input_names)
        try:
            runner.run(*bad)
        except ValueError as e:
            if "multiples of" not in str(e):
                raise
        else:
            raise ExportError(f"the TorchScript file accepted a {bad[0].shape[2]}x{bad[0].shape[3]} input: its size "
                              "check did not survive the trace")


def export_model(model: KBRModel, fmt: str, out: str | Path, depth: bool = False, pose: bool = False,
                 sizes=CHECK_SIZES, tolerance: float = TOLERANCE) -> ExportReport:
    """Export ``model``'s depth network (``depth``: its depth output instead of the sigmoid disparity)
    or, with ``pose``, its pose network, to ``out``; check it (see the module's docstring) and
    return the report. :class:`ExportError` for bad options and for a failed check (the report is
    then ``error.report``); ``out`` is only replaced by a file that passed."""
    out = Path(out)
    _check_options(out, fmt, depth, pose)
    if pose and model.pose is None:
        raise ExportError(f"'{model.path}' has no pose network weights (pose_net.* / nets.pose.*): nothing to "
                          "export with --pose")
    sizes = tuple(tuple(s) for s in sizes)
    check = fmt == "torchscript"   # the TorchScript file checks sizes itself; ONNX cannot (runtime.py)
    wrapper = (PoseExport(model, check=check) if pose else DepthExport(model, depth=depth, check=check)).eval()
    report = ExportReport(out, fmt, "pose" if pose else "depth", wrapper.output_names, model.path or Path("<model>"),
                          model.format, tolerance)
    metadata = {"kbr_version": _version(), "network": report.network, "inputs": wrapper.input_names,
                "outputs": wrapper.output_names, "min_depth": model.min_depth, "max_depth": model.max_depth,
                "multiple": MULTIPLE, "min_side": MIN_SIDE, "checkpoint": model.path.name if model.path else None,
                "checkpoint_format": model.format, "format": fmt, "opset": OPSET if fmt == "onnx" else None,
                "convention": getattr(model.pose, "convention", None) if pose else None}
    with atomic_output(out, keep_suffix=True) as tmp:
        t = time.perf_counter()
        _write(wrapper, fmt, tmp, _inputs(wrapper, (1, *sizes[0]), seed=0), metadata)
        report.export_s, report.bytes = time.perf_counter() - t, tmp.stat().st_size
        t = time.perf_counter()
        with _quiet():
            _verify(wrapper, fmt, tmp, sizes, report)
        report.check_s = time.perf_counter() - t
        if not report.passed:
            raise ExportError(f"the exported {report.network} network differs from PyTorch eager by "
                              f"{report.max_scaled:.2e} > {tolerance:g}: nothing written to '{out}'", report)
    return report


def export_checkpoint(ckpt: str | Path, fmt: str, out: str | Path, depth: bool = False, pose: bool = False,
                      sizes=CHECK_SIZES, tolerance: float = TOLERANCE) -> ExportReport:
    """:func:`export_model` of ``kbr.load_model(ckpt)`` (a kbr or official KBR checkpoint). Options are
    checked before the checkpoint is read."""
    _check_options(Path(out), fmt, depth, pose)
    return export_model(load_model(ckpt, pose=pose), fmt, out, depth, pose, sizes, tolerance)
