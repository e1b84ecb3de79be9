"""Reading depth/pose weights from checkpoints: ours (``kbr-train``) and the official KBR release.

Two formats are understood, both Lightning checkpoints (a dict with ``state_dict``):

- ``kbr``: keys ``depth_net.*`` / ``pose_net.*``; the networks' settings are the resolved training
  config under ``kbr_config`` (or, for older runs, the run's ``.hydra/config.yaml``);
- ``official``: keys ``nets.depth.*`` / ``nets.pose.*``; the settings live in
  ``hyper_parameters['cfg']['net']`` (``enc_name``, ``dec_name``, ``out_scales``, ``learn_K``, ...)
  and the depth range in ``hyper_parameters['cfg']['trainer']``.

Our networks are the official ones layer for layer, so loading is strict in both cases. Encoder
keys are timm's and need no renaming (timm 0.6.12, which wrote the official checkpoints, and
timm >= 1.0 give ``features_only`` ConvNeXt/ResNet/RegNet encoders identical key sets, shapes and
outputs). The pose network's keys are identical too. Only the depth decoder is named differently;
:func:`decoder_key_table` is the one place that relates the two layouts.

Loading a checkpoint unpickles it (``weights_only=False``: Lightning files hold more than tensors):
only load files you trust.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from torch import nn

__all__ = [
    "CheckpointError", "LoadedCheckpoint", "OFFICIAL_DECODER_CHANNELS", "read_checkpoint", "checkpoint_format",
    "decoder_key_table", "official_to_ours_depth", "ours_to_official_depth", "build_official_depth",
    "build_official_pose", "load_strict", "load_checkpoint", "network_weights", "init_weights_from",
    "to_official_checkpoint", "training_config",
]

Format = Literal["kbr", "official"]

OURS = {"depth": "depth_net.", "pose": "pose_net."}
OFFICIAL = {"depth": "nets.depth.", "pose": "nets.pose."}
#: The official MonodepthDecoder's channels are hard-coded, whatever the encoder.
OFFICIAL_DECODER_CHANNELS = (16, 32, 64, 128, 256)
#: Official depth options that change the architecture or the output, and the value we support.
_OFFICIAL_DEPTH_FIXED = {"dec_name": "monodepth", "use_virtual_stereo": False, "mask_name": None,
                         "use_stereo_blend": False}
_SHOWN = 8  # keys listed in an error message


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: unknown format, unsupported options, mismatched weights."""


@dataclass
class LoadedCheckpoint:
    """Networks (eval mode) and what a predictor needs to know about them."""

    path: Path
    format: Format
    depth: nn.Module
    pose: nn.Module | None
    min_depth: float
    max_depth: float
    #: ours: the training config; official: ``{"model": {min_depth, max_depth}, "official_cfg": cfg}``
    config: dict = field(default_factory=dict)


# --- reading and format detection ---------------------------------------------------------------
def read_checkpoint(path: str | Path) -> dict:
    """The unpickled checkpoint dict; clear errors for missing files and non-checkpoints."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint '{path}' does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - pickle/zip errors come in many types
        raise CheckpointError(f"'{path}' is not a readable PyTorch checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"'{path}' holds a {type(state).__name__}, not a checkpoint dict")
    return state


def _describe_keys(keys, n: int = _SHOWN) -> str:
    keys = sorted(keys)
    return ", ".join(keys[:n]) + (f", ... ({len(keys)} in all)" if len(keys) > n else "")


def checkpoint_format(state: dict, path: str | Path = "<checkpoint>") -> Format:
    """``kbr`` or ``official`` from the key layout; :class:`CheckpointError` for anything else."""
    sd = state.get("state_dict")
    if not isinstance(sd, dict):
        raise CheckpointError(f"unknown checkpoint format in '{path}': no 'state_dict' (top-level keys: "
                              f"{_describe_keys(map(str, state))}); expected a kbr-train or official KBR "
                              "Lightning checkpoint")
    if any(k.startswith(OURS["depth"]) for k in sd):
        return "kbr"
    if any(k.startswith(OFFICIAL["depth"]) for k in sd):
        net_cfg = _official_net_cfg(state)
        if not isinstance(net_cfg, dict) or "depth" not in net_cfg:
            raise CheckpointError(f"'{path}' has official-style 'nets.depth.*' weights but no "
                                  "hyper_parameters['cfg']['net']['depth'] to build the network from")
        return "official"
    raise CheckpointError(f"unknown checkpoint format in '{path}': no 'depth_net.*' (kbr) or 'nets.depth.*' "
                          f"(official KBR) weights; state_dict keys: {_describe_keys(sd)}")


def _official_net_cfg(state: dict) -> Any:
    hp = state.get("hyper_parameters") or {}
    cfg = hp.get("cfg") if isinstance(hp, dict) else None
    return cfg.get("net") if isinstance(cfg, dict) else None


# --- the one key mapping ---------------------------------------------------------------------------
def decoder_key_table(out_scales: list[int] | tuple[int, ...], n_steps: int = 5) -> dict[str, str]:
    """Official depth-decoder module path -> ours (parameter names ``weight``/``bias`` follow).

    Official ``decoders.disp.decoder`` is a ModuleList in construction order: ``upconv_{i}_0``,
    ``upconv_{i}_1`` for i = 4 .. 0 (2 i-th entries each a ``conv_block``, whose conv is ``.conv``),
    then one plain 3x3 conv ``outconv_{s}`` per entry of ``out_scales``, in that list's order.
    Ours: ``decoder.convs0[k]`` / ``decoder.convs1[k]`` with k = 0 the stride-16 step (i = 4 - k),
    ``decoder.heads[str(2**s)]``; all are Sequential(ReflectionPad2d, Conv2d[, ELU]), conv at ``.1``.
    """
    table = {}
    for k in range(n_steps):
        for j in (0, 1):
            table[f"decoders.disp.decoder.{2 * k + j}.conv"] = f"decoder.convs{j}.{k}.1"
    for pos, s in enumerate(out_scales):
        table[f"decoders.disp.decoder.{2 * n_steps + pos}"] = f"decoder.heads.{2 ** int(s)}.1"
    return table


def _rename(sd: dict[str, torch.Tensor], table: dict[str, str]) -> dict[str, torch.Tensor]:
    """Rename keys whose module path (everything before the last dot) is in ``table``; others stay,
    so that a strict load reports them by name."""
    out = {}
    for k, v in sd.items():
        module, _, param = k.rpartition(".")
        out[f"{table[module]}.{param}" if module in table else k] = v
    return out


def official_to_ours_depth(sd: dict[str, torch.Tensor], out_scales) -> dict[str, torch.Tensor]:
    """Official depth-net weights (``nets.depth.`` already stripped) in our DepthNet's layout."""
    return _rename(sd, decoder_key_table(out_scales))


def ours_to_official_depth(sd: dict[str, torch.Tensor], out_scales) -> dict[str, torch.Tensor]:
    """The inverse of :func:`official_to_ours_depth`."""
    return _rename(sd, {v: k for k, v in decoder_key_table(out_scales).items()})


# --- building networks --------------------------------------------------------------------------
def _official_out_scales(cfg: dict) -> list[int]:
    scales = cfg.get("out_scales", (0, 1, 2, 3))
    scales = [scales] if isinstance(scales, int) else [int(s) for s in scales]
    if sorted(scales) != list(range(len(scales))):
        raise CheckpointError(f"official depth net out_scales={scales} is not supported: our decoder predicts "
                              "the finest n scales, i.e. a permutation of [0, ..., n-1]")
    return scales


def build_official_depth(cfg: dict) -> nn.Module:
    """Our DepthNet equivalent to the official ``DepthNet(**cfg)`` (no pretrained download)."""
    from kbr.nets import DepthNet

    for key, supported in _OFFICIAL_DEPTH_FIXED.items():
        if key in cfg and cfg[key] != supported and not (key == "mask_name" and not cfg[key]):
            raise CheckpointError(f"official depth net option {key}={cfg[key]!r} is not supported "
                                  f"(kbr supports {key}={supported!r})")
    if "enc_name" not in cfg:
        raise CheckpointError(f"official depth net config has no 'enc_name' (keys: {sorted(cfg)})")
    net = DepthNet(encoder=str(cfg["enc_name"]), pretrained=False, num_scales=len(_official_out_scales(cfg)),
                   decoder_channels=OFFICIAL_DECODER_CHANNELS)
    top = max(net.strides)
    if top != 32:   # the official decoder always runs 5 upsampling steps
        raise CheckpointError(f"official depth net encoder '{cfg['enc_name']}' has output stride {top}; "
                              "the official decoder assumes 32")
    return net


def build_official_pose(cfg: dict) -> nn.Module:
    """Our PoseNet equivalent to the official ``PoseNet(**cfg)`` (its hard-coded 256 channels and
    0.01 output scale; the official intrinsics convention)."""
    from kbr.nets import PoseNet

    if "enc_name" not in cfg:
        raise CheckpointError(f"official pose net config has no 'enc_name' (keys: {sorted(cfg)})")
    return PoseNet(encoder=str(cfg["enc_name"]), pretrained=False, learn_K=bool(cfg.get("learn_K", False)),
                   out_scale=0.01, hidden=256, convention="official")


def _instantiate_ours(node: dict, what: str, path: Path) -> nn.Module:
    from hydra.utils import instantiate

    net_cfg = dict(node)
    if "_target_" not in net_cfg:
        raise CheckpointError(f"the config of '{path}' has no _target_ for model.{what}")
    net_cfg["pretrained"] = False   # the weights come from the checkpoint
    try:
        return instantiate(net_cfg)
    except Exception as e:  # noqa: BLE001 - Hydra wraps the network's own error
        cause = e.__cause__ or e
        raise CheckpointError(f"cannot build model.{what} of '{path}' from its config "
                              f"({net_cfg.get('_target_')}): {cause}") from None


# --- strict loading -------------------------------------------------------------------------------
def load_strict(net: nn.Module, weights: dict[str, torch.Tensor], what: str, source: str | Path) -> None:
    """``net.load_state_dict(weights)`` with one error naming missing, unexpected and mis-shaped keys."""
    own = net.state_dict()
    missing = [k for k in own if k not in weights]
    unexpected = [k for k in weights if k not in own]
    shapes = [f"{k} {tuple(weights[k].shape)} vs {tuple(v.shape)}" for k, v in own.items()
              if k in weights and tuple(weights[k].shape) != tuple(v.shape)]
    if missing or unexpected or shapes:
        parts = [f"{name} keys: {_describe_keys(keys)}" for name, keys in
                 (("missing", missing), ("unexpected", unexpected)) if keys]
        if shapes:
            parts.append(f"shape mismatch (checkpoint vs network): {'; '.join(shapes[:_SHOWN])}"
                         + (f" ... ({len(shapes)} in all)" if len(shapes) > _SHOWN else ""))
        raise CheckpointError(f"{what} weights in '{source}' do not fit the network: " + "; ".join(parts))
    net.load_state_dict(weights, strict=True)


def _strip(sd: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}


# --- configs ----------------------------------------------------------------------------------------
def run_dir_of(ckpt: Path) -> Path:
    """``<run>/checkpoints/<name>.ckpt`` -> ``<run>`` (``<root>/<experiment>/<variant>/<seed>``)."""
    ckpt = Path(ckpt)
    return ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent


def training_config(path: str | Path, state: dict) -> dict:
    """The training config of a kbr checkpoint: ``kbr_config`` (resolved, written by KBRModule),
    else the run's ``.hydra/config.yaml``."""
    if state.get("kbr_config"):
        return state["kbr_config"]
    from omegaconf import OmegaConf

    hydra_cfg = run_dir_of(Path(path)) / ".hydra" / "config.yaml"
    if hydra_cfg.is_file():
        return OmegaConf.to_container(OmegaConf.load(hydra_cfg), resolve=False)
    raise KeyError(f"checkpoint '{path}' holds no 'kbr_config' and '{hydra_cfg}' does not exist: "
                   "cannot tell which depth network to build")


def _model_node(cfg: dict, what: str, path: Path) -> dict | None:
    """``cfg['model'][what]`` with interpolations resolved (the .hydra fallback is unresolved)."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from kbr.config import register_resolvers

    model = cfg.get("model") if isinstance(cfg, dict) else None
    if not isinstance(model, dict) or what not in model:
        return None
    register_resolvers()
    try:
        return OmegaConf.to_container(OmegaConf.create(cfg).model[what], resolve=True)
    except OmegaConfBaseException as e:
        raise CheckpointError(f"cannot resolve model.{what} in the config of '{path}': {e}") from None


# --- the loaders ------------------------------------------------------------------------------------
def network_weights(state: dict, fmt: Format, path: str | Path = "<checkpoint>"):
    """(depth weights, pose weights or None) in our networks' layouts."""
    sd = state["state_dict"]
    if fmt == "kbr":
        depth, pose = _strip(sd, OURS["depth"]), _strip(sd, OURS["pose"])
    else:
        scales = _official_out_scales(_official_net_cfg(state)["depth"])
        depth, pose = official_to_ours_depth(_strip(sd, OFFICIAL["depth"]), scales), _strip(sd, OFFICIAL["pose"])
    if not depth:
        raise CheckpointError(f"'{path}' has no depth network weights")
    return depth, (pose or None)


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu", pose: bool = True) -> LoadedCheckpoint:
    """Networks of a kbr or official checkpoint, strictly loaded, in eval mode on ``device``.

    ``pose=False`` skips the pose network (faster when only depth is needed); with ``pose=True``
    a checkpoint without pose weights gives ``pose=None``.
    """
    path = Path(path)
    state = read_checkpoint(path)
    fmt = checkpoint_format(state, path)
    depth_w, pose_w = network_weights(state, fmt, path)
    if fmt == "kbr":
        cfg = training_config(path, state)
        depth_node = _model_node(cfg, "depth_net", path)
        if depth_node is None:
            raise KeyError(f"the config of '{path}' has no model.depth_net")
        depth = _instantiate_ours(depth_node, "depth_net", path)
        pose_node = _model_node(cfg, "pose_net", path) if pose and pose_w else None
        if pose and pose_w and pose_node is None:
            raise CheckpointError(f"'{path}' holds pose-network weights but its config has no model.pose_net "
                                  "to build it")
        pose_net = _instantiate_ours(pose_node, "pose_net", path) if pose_node is not None else None
        model = cfg.get("model") or {}
        min_depth, max_depth = float(model.get("min_depth", 0.1)), float(model.get("max_depth", 100.0))
    else:
        official = state["hyper_parameters"]["cfg"]
        net_cfg = official["net"]
        depth = build_official_depth(dict(net_cfg["depth"]))
        if pose and pose_w and "pose" not in net_cfg:
            raise CheckpointError(f"'{path}' holds pose-network weights (nets.pose.*) but "
                                  "hyper_parameters['cfg']['net'] has no 'pose' entry to build it")
        pose_net = build_official_pose(dict(net_cfg["pose"])) if pose and pose_w else None
        trainer = official.get("trainer") or {}
        # The official trainer maps the sigmoid with its trainer.min/max_depth (0.1/100 for KBR).
        min_depth = float(trainer.get("min_depth") or 0.1)
        max_depth = float(trainer.get("max_depth") or 100.0)
        cfg = {"model": {"min_depth": min_depth, "max_depth": max_depth}, "official_cfg": official}
    load_strict(depth, depth_w, "depth", path)
    if pose_net is not None:
        load_strict(pose_net, pose_w, "pose", path)
        pose_net = pose_net.to(device).eval()
    return LoadedCheckpoint(path, fmt, depth.to(device).eval(), pose_net, min_depth, max_depth, cfg)


def init_weights_from(module: nn.Module, path: str | Path, parts: tuple[str, ...] = ("depth", "pose")) -> dict:
    """Copy depth and/or pose weights (kbr or official checkpoint) into ``module.depth_net`` /
    ``module.pose_net`` (a KBRModule), strictly: weights only, the optimiser starts fresh.

    Returns ``{"format": ..., "depth": n_tensors, "pose": n_tensors}`` for the log. Architectures
    that differ (another encoder, decoder channels, learn_K on one side only) fail naming the keys.
    """
    path = Path(path)
    state = read_checkpoint(path)
    fmt = checkpoint_format(state, path)
    depth_w, pose_w = network_weights(state, fmt, path)
    done: dict[str, Any] = {"format": fmt}
    for part, weights in (("depth", depth_w), ("pose", pose_w)):
        if part not in parts:
            continue
        net = getattr(module, f"{part}_net", None)
        if net is None:
            raise CheckpointError(f"init_from='{path}': the model has no {part}_net to initialise")
        if not weights:
            raise CheckpointError(f"init_from='{path}' has no {part} network weights")
        load_strict(net, weights, part, path)
        done[part] = len(weights)
    return done


def to_official_checkpoint(depth: nn.Module, pose: nn.Module | None, min_depth: float = 0.1,
                           max_depth: float = 100.0) -> dict:
    """Our networks as an official-format checkpoint dict (``torch.save`` it), e.g. for the
    official tools. The depth net must have the official decoder channels."""
    enc = getattr(depth, "encoder", None)
    channels = tuple(depth.decoder.convs0[k][1].out_channels for k in range(len(depth.decoder.convs0)))
    if channels[::-1] != OFFICIAL_DECODER_CHANNELS:
        raise CheckpointError(f"decoder channels {channels[::-1]} differ from the official "
                              f"{OFFICIAL_DECODER_CHANNELS}: the official DepthNet cannot hold these weights")
    scales = list(range(depth.num_scales))
    enc_name = enc.pretrained_cfg.get("architecture", "") if hasattr(enc, "pretrained_cfg") else ""
    sd = {OFFICIAL["depth"] + k: v for k, v in ours_to_official_depth(depth.state_dict(), scales).items()}
    net_cfg = {"depth": {"enc_name": enc_name, "pretrained": False, "dec_name": "monodepth", "out_scales": scales,
                         "use_virtual_stereo": False, "mask_name": None, "num_ch_mask": None,
                         "use_stereo_blend": False}}
    if pose is not None:
        sd |= {OFFICIAL["pose"] + k: v for k, v in pose.state_dict().items()}
        pose_enc = pose.encoder.pretrained_cfg.get("architecture", "") if hasattr(pose.encoder, "pretrained_cfg") else ""
        net_cfg["pose"] = {"enc_name": pose_enc, "pretrained": False, "learn_K": bool(pose.learn_K)}
    return {"state_dict": sd, "hyper_parameters": {"cfg": {"net": net_cfg, "trainer": {
        "min_depth": min_depth, "max_depth": max_depth}}}}
