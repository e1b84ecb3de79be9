"""Running exported files: ONNX through onnxruntime (no PyTorch needed), TorchScript through torch.jit.

An ONNX graph cannot raise, so :class:`OnnxDepth` and :class:`OnnxPose` check the input size before
calling onnxruntime: a wrong size is one ``ValueError`` line instead of onnxruntime's shape error
deep in the decoder (or, worse, a silently misaligned output). The TorchScript files check it
themselves (``kbr.export.wrappers.check_image``); :class:`TorchScriptModel` only shortens the
interpreter's traceback to that line.

This module imports numpy and onnxruntime only (PyTorch lazily, for TorchScript files), so that
an ONNX runner stays a small process.
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

__all__ = ["MULTIPLE", "MIN_SIDE", "METADATA_KEY", "size_error", "read_metadata", "ExportedModel", "OnnxModel",
           "OnnxDepth", "OnnxPose", "TorchScriptModel", "load_exported"]

#: Input sides must be multiples of the encoders' output stride ...
MULTIPLE = 32
#: ... and at least 64: the decoder reflection-pads its stride-32 features, which needs two rows.
MIN_SIDE = 64
#: ONNX metadata_props key / TorchScript extra file holding what the file is (JSON).
METADATA_KEY = "kbr"
TORCHSCRIPT_EXTRA = "kbr.json"


def size_error(name: str, shape) -> str | None:
    """The one-line message for an input of ``shape`` that the networks cannot take (None: fine);
    the same words as the TorchScript files' own check."""
    shape = tuple(int(s) for s in shape)
    if len(shape) != 4 or shape[1] != 3:
        return f"{name} must be B x 3 x H x W (RGB in [0, 1]), got shape {'x'.join(map(str, shape))}"
    h, w = shape[2], shape[3]
    if h % MULTIPLE or w % MULTIPLE or h < MIN_SIDE or w < MIN_SIDE:
        return (f"{name} height and width must be multiples of {MULTIPLE} and at least {MIN_SIDE}, got {h}x{w} "
                "(resize it, e.g. to 384x640)")
    return None


def read_metadata(path: str | Path) -> dict:
    """What kbr-export recorded in an exported file (network, outputs, depth range, source checkpoint),
    without building a runner (needs ``onnx`` for ONNX files, ``torch`` for TorchScript)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"exported model '{path}' does not exist")
    if _is_torchscript(path):
        import torch

        extra = {TORCHSCRIPT_EXTRA: ""}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)   # torch.jit's deprecation: it still reads them
            torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
        text = extra[TORCHSCRIPT_EXTRA]
    else:
        import onnx

        props = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
        text = props.get(METADATA_KEY, "")
    if not text:
        raise ValueError(f"'{path}' holds no kbr metadata: not written by kbr-export")
    return json.loads(text)


def _first_line(e: Exception) -> str:
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return lines[0] if lines else type(e).__name__


def _is_torchscript(path: Path) -> bool:
    """TorchScript files are zip archives; ONNX files are protobuf (never a zip's 'PK' magic)."""
    with open(path, "rb") as f:
        return f.read(2) == b"PK"


class ExportedModel:
    """An exported file as a callable: numpy arrays in, ``{output name: array}`` out."""

    path: Path
    metadata: dict
    input_names: list[str]
    output_names: list[str]
    backend: str

    def check(self, arrays: tuple[np.ndarray, ...]) -> list[np.ndarray]:
        if len(arrays) != len(self.input_names):
            raise ValueError(f"'{self.path.name}' takes {len(self.input_names)} input(s) "
                             f"({', '.join(self.input_names)}), got {len(arrays)}")
        out = []
        for name, a in zip(self.input_names, arrays):
            a = np.ascontiguousarray(a, dtype=np.float32)
            if msg := size_error(name, a.shape):
                raise ValueError(msg)
            out.append(a)
        if len({a.shape for a in out}) > 1:
            raise ValueError(f"{' and '.join(self.input_names)} must have the same shape, got "
                             + ", ".join("x".join(map(str, a.shape)) for a in out))
        return out

    def run(self, *arrays: np.ndarray) -> dict[str, np.ndarray]:
        raise NotImplementedError


class OnnxModel(ExportedModel):
    """An ONNX file of kbr-export on onnxruntime (CPU unless ``providers`` say otherwise)."""

    backend = "onnxruntime"

    def __init__(self, path: str | Path, threads: int | None = None,
                 providers: tuple[str, ...] = ("CPUExecutionProvider",)):
        try:
            import onnxruntime as ort
        except ImportError:
            raise ImportError("onnxruntime is not installed: pip install 'kbr[export]'") from None
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"exported model '{self.path}' does not exist")
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = int(threads)
            options.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=list(providers))
        except Exception as e:  # noqa: BLE001 - onnxruntime's own exception types (InvalidProtobuf, Fail, ...)
            raise ValueError(f"'{self.path}' is not an ONNX file onnxruntime can load ({_first_line(e)})") from None
        text = self.session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
        if not text:
            raise ValueError(f"'{self.path}' holds no kbr metadata: not written by kbr-export")
        self.metadata = json.loads(text)
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]

    def run(self, *arrays: np.ndarray) -> dict[str, np.ndarray]:
        feeds = dict(zip(self.input_names, self.check(arrays)))
        return dict(zip(self.output_names, self.session.run(None, feeds)))


class OnnxDepth(OnnxModel):
    """``OnnxDepth("depth.onnx")(images)``: (B, 3, H, W) float in [0, 1], H and W multiples of 32 ->
    (B, 1, H, W) sigmoid disparity, or depth for a file exported with ``--depth``
    (``.output`` says which)."""

    def __init__(self, path: str | Path, threads: int | None = None, **kwargs):
        super().__init__(path, threads, **kwargs)
        if self.metadata.get("network") != "depth":
            raise ValueError(f"'{self.path}' holds the {self.metadata.get('network')} network, not depth: use OnnxPose")
        self.output = self.output_names[0]

    def __call__(self, images: np.ndarray) -> np.ndarray:
        return self.run(images)[self.output]


class OnnxPose(OnnxModel):
    """``OnnxPose("pose.onnx")(target, support)`` -> ``{"T": (B, 4, 4)[, "K": (B, 4, 4)]}``."""

    def __init__(self, path: str | Path, threads: int | None = None, **kwargs):
        super().__init__(path, threads, **kwargs)
        if self.metadata.get("network") != "pose":
            raise ValueError(f"'{self.path}' holds the {self.metadata.get('network')} network, not pose: use OnnxDepth")

    def __call__(self, target: np.ndarray, support: np.ndarray) -> dict[str, np.ndarray]:
        return self.run(target, support)


class TorchScriptModel(ExportedModel):
    """A TorchScript file of kbr-export, with the same numpy interface as :class:`OnnxModel`. The
    size check is the file's own; its error comes back as the one line it raised."""

    backend = "torchscript"

    def __init__(self, path: str | Path, threads: int | None = None):
        import torch

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"exported model '{self.path}' does not exist")
        if threads:
            torch.set_num_threads(int(threads))
        extra = {TORCHSCRIPT_EXTRA: ""}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)   # torch.jit's deprecation: it still reads them
            try:
                self.module = torch.jit.load(str(self.path), map_location="cpu", _extra_files=extra).eval()
            except RuntimeError as e:   # e.g. a torch.save checkpoint: also a zip archive
                raise ValueError(f"'{self.path}' is not a TorchScript file ({_first_line(e)})") from None
        if not extra[TORCHSCRIPT_EXTRA]:
            raise ValueError(f"'{self.path}' holds no kbr metadata: not written by kbr-export")
        self.metadata = json.loads(extra[TORCHSCRIPT_EXTRA])
        self.input_names, self.output_names = list(self.metadata["inputs"]), list(self.metadata["outputs"])

    def run(self, *arrays: np.ndarray) -> dict[str, np.ndarray]:
        import torch

        if len(arrays) != len(self.input_names):
            self.check(arrays)   # the count message
        try:
            with torch.no_grad():
                out = self.module(*(torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)) for a in arrays))
        except torch.jit.Error as e:   # the interpreter's traceback, ending in the file's own message
            last = [ln for ln in str(e).splitlines() if ln.strip()][-1]
            raise ValueError(last.split("Error: ", 1)[-1].strip()) from None
        out = out if isinstance(out, tuple) else (out,)
        return {name: t.numpy() for name, t in zip(self.output_names, out)}


def load_exported(path: str | Path, threads: int | None = None) -> ExportedModel:
    """The runner for an exported file, by its content: TorchScript or ONNX."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"exported model '{path}' does not exist")
    return TorchScriptModel(path, threads) if _is_torchscript(path) else OnnxModel(path, threads)
