"""kbr.checkpoints: format detection, the official key layout, strict loading, init_from.

With the official code at hand (``KBR_OFFICIAL_DIR``, default /work/official, and a Python that can
import it, ``KBR_OFFICIAL_PYTHON``, default /work/offenv/bin/python) the last test also runs the
official DepthNet/PoseNet and quickstart on the same weights.
"""
from __future__ import annotations

import os
import subprocess
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from kbr.checkpoints import (CheckpointError, checkpoint_format, decoder_key_table, init_weights_from,
                             load_checkpoint, ours_to_official_depth, to_official_checkpoint)
from kbr.nets import DepthNet, PoseNet

ENC = "test_resnet"   # timm's tiny test network: features at strides 2..32 with 32, 32, 48, 192, 96 channels


def perturb(*nets: torch.nn.Module, seed: int = 0) -> None:
    """Random weights everywhere (biases included), so that a wrong mapping cannot go unnoticed."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for net in nets:
            for p in net.parameters():
                p.add_(0.05 * torch.randn(p.shape, generator=g))


def official_nets(learn_K: bool = True, seed: int = 0) -> tuple[DepthNet, PoseNet]:
    """Our networks with the official fixed sizes (decoder channels, 256 pose channels)."""
    torch.manual_seed(seed)
    depth = DepthNet(ENC, pretrained=False, num_scales=4, decoder_channels=(16, 32, 64, 128, 256))
    pose = PoseNet(ENC, pretrained=False, learn_K=learn_K, hidden=256)
    perturb(depth, pose, seed=seed)
    return depth.eval(), pose.eval()


def save_kbr_checkpoint(path: Path, depth: DepthNet, pose: PoseNet | None, depth_cfg: dict, pose_cfg: dict | None,
                        min_depth: float = 0.1, max_depth: float = 100.0) -> Path:
    """A checkpoint in kbr-train's layout (state_dict + resolved kbr_config), without training."""
    sd = {f"depth_net.{k}": v for k, v in depth.state_dict().items()}
    model = {"depth_net": {"_target_": "kbr.nets.DepthNet", **depth_cfg}, "min_depth": min_depth,
             "max_depth": max_depth}
    if pose is not None:
        sd |= {f"pose_net.{k}": v for k, v in pose.state_dict().items()}
        model["pose_net"] = {"_target_": "kbr.nets.PoseNet", **pose_cfg}
    torch.save({"state_dict": sd, "kbr_config": {"model": model}}, path)
    return path


def small_kbr_checkpoint(path: Path, seed: int) -> Path:
    """A kbr-format checkpoint of small random (perturbed) networks, the pose network learning K."""
    torch.manual_seed(seed)
    dcfg = {"encoder": ENC, "pretrained": False, "num_scales": 4, "decoder_channels": [8, 16, 32, 64, 128]}
    pcfg = {"encoder": ENC, "pretrained": False, "learn_K": True, "hidden": 16}
    depth, pose = DepthNet(**dcfg).eval(), PoseNet(**pcfg).eval()
    perturb(depth, pose, seed=seed)
    return save_kbr_checkpoint(path, depth, pose, dcfg, pcfg)


@pytest.fixture(scope="module")
def nets():
    return official_nets()


@pytest.fixture(scope="module")
def official_ckpt(nets, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "official.ckpt"
    ck = to_official_checkpoint(*nets)
    ck["hyper_parameters"]["cfg"]["trainer"] = {"min_depth": 0.1, "max_depth": 100}
    torch.save(ck, path)
    return path


def test_official_layout_matches_the_official_decoder_definition(nets):
    """Key names and shapes written out from the official MonodepthDecoder's construction order."""
    depth, pose = nets
    sd = to_official_checkpoint(depth, pose)["state_dict"]
    dec = {k[len("nets.depth.decoders.disp.decoder."):]: tuple(v.shape) for k, v in sd.items()
           if k.startswith("nets.depth.decoders.disp.decoder.")}
    expected = {
        "0.conv.weight": (256, 96, 3, 3),          # upconv_4_0: deepest encoder features
        "1.conv.weight": (256, 256 + 192, 3, 3),   # upconv_4_1: + skip at stride 16
        "2.conv.weight": (128, 256, 3, 3),         # upconv_3_0
        "3.conv.weight": (128, 128 + 48, 3, 3),    # upconv_3_1: + skip at stride 8
        "7.conv.weight": (32, 32 + 32, 3, 3),      # upconv_1_1: + skip at stride 2
        "9.conv.weight": (16, 16, 3, 3),           # upconv_0_1: no stride-1 encoder features
        "10.weight": (1, 16, 3, 3),                # outconv_0 (a plain conv: no ".conv")
        "13.weight": (1, 128, 3, 3),               # outconv_3
    }
    assert {k: dec[k] for k in expected} == expected
    assert len(dec) == 2 * (10 + 4) and not any("convs" in k or "heads" in k for k in sd)
    assert sum(k.startswith("nets.depth.encoder.") for k in sd) == len(depth.encoder.state_dict())
    # The pose network's own keys are the official ones (SfM-Learner heads, shared squeeze).
    heads = {k for k in sd if k.startswith("nets.pose.") and not k.startswith("nets.pose.encoder.")}
    assert heads == {f"nets.pose.{m}.{p}" for p in ("weight", "bias") for m in
                     ["squeeze.0"] + [f"decoders.{d}.{i}" for d in ("pose", "focal", "offset")
                                      for i in ("0.0", "1.0", "2")]}
    assert tuple(sd["nets.pose.decoders.pose.2.weight"].shape) == (12, 256, 1, 1)


def test_official_round_trip_gives_identical_outputs(nets, official_ckpt):
    depth, pose = nets
    ck = load_checkpoint(official_ckpt)
    assert ck.format == "official" and (ck.min_depth, ck.max_depth) == (0.1, 100.0)
    x, y = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        a, b = depth(x), ck.depth(x)
        for s in range(4):
            assert torch.equal(a[s], b[s])
        (T0, K0), (T1, K1) = pose(x, y), ck.pose(x, y)
    assert torch.equal(T0, T1) and torch.equal(K0, K1)
    # kbr-eval's loader takes the same path (the depth range comes from the official trainer config).
    from kbr.eval.predict import load_depth_net_and_config, prediction_depth_range

    net, cfg = load_depth_net_and_config(official_ckpt)
    assert prediction_depth_range("corrected", cfg) == (0.1, 100.0) and "official_cfg" in cfg
    with torch.no_grad():
        assert torch.equal(net(x)[0], a[0])


def test_out_scales_order_follows_the_checkpoint(nets, tmp_path):
    """outconv_{s} entries follow the order of cfg out_scales: [3, 2, 1, 0] puts outconv_3 at 10."""
    depth, _ = nets
    scales = [3, 2, 1, 0]
    sd = {f"nets.depth.{k}": v for k, v in ours_to_official_depth(depth.state_dict(), scales).items()}
    assert tuple(sd["nets.depth.decoders.disp.decoder.10.weight"].shape) == (1, 128, 3, 3)
    cfg = {"net": {"depth": {"enc_name": ENC, "dec_name": "monodepth", "out_scales": scales}}}
    torch.save({"state_dict": sd, "hyper_parameters": {"cfg": cfg}}, tmp_path / "rev.ckpt")
    ck = load_checkpoint(tmp_path / "rev.ckpt")
    assert ck.pose is None and (ck.min_depth, ck.max_depth) == (0.1, 100.0)
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        assert all(torch.equal(depth(x)[s], ck.depth(x)[s]) for s in range(4))
    assert decoder_key_table(scales)["decoders.disp.decoder.10"] == "decoder.heads.8.1"


def test_strict_loading_names_missing_unexpected_and_mis_shaped_keys(official_ckpt, tmp_path):
    ck = torch.load(official_ckpt, weights_only=False)
    sd = ck["state_dict"]
    del sd["nets.depth.decoders.disp.decoder.3.conv.bias"]
    sd["nets.depth.decoders.disp.decoder.14.weight"] = torch.zeros(1, 16, 3, 3)
    torch.save(ck, tmp_path / "bad.ckpt")
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(tmp_path / "bad.ckpt")
    msg = str(e.value)
    assert "missing keys: decoder.convs1.1.1.bias" in msg
    assert "unexpected keys: decoders.disp.decoder.14.weight" in msg and "bad.ckpt" in msg

    ck = torch.load(official_ckpt, weights_only=False)
    ck["hyper_parameters"]["cfg"]["net"]["pose"]["learn_K"] = False   # heads present, network without them
    torch.save(ck, tmp_path / "no_K.ckpt")
    with pytest.raises(CheckpointError, match=r"pose weights .* unexpected keys: decoders\.focal\.0\.0\.bias"):
        load_checkpoint(tmp_path / "no_K.ckpt")


def test_pose_weights_without_a_pose_config_fail_clearly(official_ckpt, tmp_path):
    """Pose weights are never dropped silently: without the settings to build their network the load
    fails naming the file and the missing entry; pose=False (depth only) still loads."""
    ck = torch.load(official_ckpt, weights_only=False)
    del ck["hyper_parameters"]["cfg"]["net"]["pose"]
    torch.save(ck, tmp_path / "official.ckpt")
    with pytest.raises(CheckpointError, match=r"official\.ckpt.*nets\.pose.*no 'pose' entry"):
        load_checkpoint(tmp_path / "official.ckpt")
    assert load_checkpoint(tmp_path / "official.ckpt", pose=False).pose is None

    depth, pose = official_nets(seed=1)
    cfg = {"encoder": ENC, "pretrained": False}
    path = save_kbr_checkpoint(tmp_path / "ours.ckpt", depth, pose, cfg, cfg)
    ours = torch.load(path, weights_only=False)
    del ours["kbr_config"]["model"]["pose_net"]
    torch.save(ours, path)
    with pytest.raises(CheckpointError, match=r"ours\.ckpt.*no model\.pose_net"):
        load_checkpoint(path)


@pytest.mark.parametrize("option,value", [("dec_name", "hrdepth"), ("use_virtual_stereo", True),
                                          ("mask_name", "explainability"), ("use_stereo_blend", True),
                                          ("out_scales", [1, 2, 3])])
def test_unsupported_official_options_fail_clearly(official_ckpt, tmp_path, option, value):
    ck = torch.load(official_ckpt, weights_only=False)
    ck["hyper_parameters"]["cfg"]["net"]["depth"][option] = value
    torch.save(ck, tmp_path / "opt.ckpt")
    with pytest.raises(CheckpointError, match=option):
        load_checkpoint(tmp_path / "opt.ckpt")


def test_unknown_formats_fail_clearly(tmp_path):
    (tmp_path / "notes.ckpt").write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable PyTorch checkpoint"):
        load_checkpoint(tmp_path / "notes.ckpt")
    torch.save({"model": {"w": torch.zeros(1)}}, tmp_path / "raw.ckpt")
    with pytest.raises(CheckpointError, match=r"unknown checkpoint format .*no 'state_dict'.*model"):
        load_checkpoint(tmp_path / "raw.ckpt")
    torch.save({"state_dict": {"net.conv.weight": torch.zeros(1)}}, tmp_path / "other.ckpt")
    with pytest.raises(CheckpointError, match=r"unknown checkpoint format .*net\.conv\.weight"):
        load_checkpoint(tmp_path / "other.ckpt")
    torch.save({"state_dict": {"nets.depth.encoder.x": torch.zeros(1)}}, tmp_path / "nocfg.ckpt")
    with pytest.raises(CheckpointError, match=r"hyper_parameters\['cfg'\]\['net'\]"):
        load_checkpoint(tmp_path / "nocfg.ckpt")
    with pytest.raises(FileNotFoundError, match="missing.ckpt' does not exist"):
        load_checkpoint(tmp_path / "missing.ckpt")
    assert checkpoint_format({"state_dict": {"depth_net.a": 0}}) == "kbr"


def test_kbr_checkpoint_and_eval_loader(tmp_path):
    """Our format: the nets come from kbr_config; kbr.eval.predict.load_depth_net uses the same path."""
    from kbr.eval.predict import load_depth_net, load_depth_net_and_config

    torch.manual_seed(1)
    dcfg = {"encoder": ENC, "pretrained": False, "num_scales": 4, "decoder_channels": [8, 16, 32, 64, 128]}
    pcfg = {"encoder": ENC, "pretrained": False, "learn_K": True, "hidden": 16, "convention": "corrected"}
    depth, pose = DepthNet(**dcfg).eval(), PoseNet(**pcfg).eval()
    perturb(depth, pose)
    path = save_kbr_checkpoint(tmp_path / "last.ckpt", depth, pose, dcfg, pcfg, 0.5, 80.0)
    ck = load_checkpoint(path)
    assert ck.format == "kbr" and (ck.min_depth, ck.max_depth) == (0.5, 80.0)
    assert ck.pose.convention == "corrected" and ck.pose.learn_K
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        assert torch.equal(depth(x)[0], ck.depth(x)[0])
        assert torch.equal(depth(x)[0], load_depth_net(path)(x)[0])
        assert torch.equal(pose(x, x)[1], ck.pose(x, x)[1])
    assert load_depth_net_and_config(path)[1]["model"]["min_depth"] == 0.5
    assert load_checkpoint(path, pose=False).pose is None
    with pytest.raises(CheckpointError, match="the official DepthNet cannot hold"):
        to_official_checkpoint(depth, pose)


def test_unresolved_hydra_config_fallback(tmp_path):
    """Runs without kbr_config: .hydra/config.yaml, whose interpolations are resolved here."""
    dcfg = {"encoder": ENC, "pretrained": False, "num_scales": 4, "decoder_channels": [8, 16, 32, 64, 128]}
    pcfg = {"encoder": ENC, "pretrained": False, "learn_K": True, "hidden": 16}
    depth, pose = DepthNet(**dcfg), PoseNet(**pcfg)
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / ".hydra").mkdir()
    (run / ".hydra" / "config.yaml").write_text(textwrap.dedent(f"""\
        method: {{learn_K: true}}
        model:
          depth_net: {{_target_: kbr.nets.DepthNet, encoder: {ENC}, pretrained: true, num_scales: 4,
                      decoder_channels: [8, 16, 32, 64, 128]}}
          pose_net: {{_target_: kbr.nets.PoseNet, encoder: {ENC}, pretrained: true, learn_K: '${{method.learn_K}}',
                     hidden: 16}}
        """))
    sd = {f"depth_net.{k}": v for k, v in depth.state_dict().items()}
    sd |= {f"pose_net.{k}": v for k, v in pose.state_dict().items()}
    torch.save({"state_dict": sd}, run / "checkpoints" / "last.ckpt")
    ck = load_checkpoint(run / "checkpoints" / "last.ckpt")
    assert ck.pose.learn_K and (ck.min_depth, ck.max_depth) == (0.1, 100.0)


def test_init_from_copies_weights_strictly(nets, official_ckpt, tmp_path):
    from kbr.module import KBRModule

    depth, pose = nets
    fresh = official_nets(seed=5)
    module = KBRModule(*fresh)
    assert not torch.equal(module.depth_net.decoder.heads["1"][1].weight, depth.decoder.heads["1"][1].weight)
    assert init_weights_from(module, official_ckpt) == {"format": "official", "depth": len(depth.state_dict()),
                                                        "pose": len(pose.state_dict())}
    for mine, theirs in ((module.depth_net, depth), (module.pose_net, pose)):
        for (k, a), b in zip(mine.state_dict().items(), theirs.state_dict().values()):
            assert torch.equal(a, b), k

    # Our own format too, and only the parts asked for.
    dcfg = {"encoder": ENC, "pretrained": False, "num_scales": 4, "decoder_channels": [16, 32, 64, 128, 256]}
    pcfg = {"encoder": ENC, "pretrained": False, "learn_K": True, "hidden": 256}
    other = official_nets(seed=7)
    path = save_kbr_checkpoint(tmp_path / "ours.ckpt", *other, dcfg, pcfg)
    assert init_weights_from(module, path, parts=("depth",)) == {"format": "kbr", "depth": len(depth.state_dict())}
    assert torch.equal(module.depth_net.decoder.heads["1"][1].weight, other[0].decoder.heads["1"][1].weight)
    assert torch.equal(module.pose_net.squeeze[0].weight, pose.squeeze[0].weight)

    # A different architecture (the small model's decoder channels) names the mismatching keys.
    small = KBRModule(DepthNet(ENC, pretrained=False, decoder_channels=(8, 16, 32, 64, 128)),
                      PoseNet(ENC, pretrained=False, learn_K=True, hidden=256))
    with pytest.raises(CheckpointError, match=r"shape mismatch \(checkpoint vs network\): "
                                              r"decoder\.convs0\.0\.1\.weight \(256, 96, 3, 3\) vs \(128, 96, 3, 3\)"):
        init_weights_from(small, official_ckpt)
    no_K = KBRModule(official_nets()[0], PoseNet(ENC, pretrained=False, learn_K=False, hidden=256))
    with pytest.raises(CheckpointError, match=r"pose weights .*unexpected keys: decoders\.focal"):
        init_weights_from(no_K, official_ckpt)


OFFICIAL_DIR = Path(os.environ.get("KBR_OFFICIAL_DIR", "/work/official"))
OFFICIAL_PY = Path(os.environ.get("KBR_OFFICIAL_PYTHON", "/work/offenv/bin/python"))

# Runs inside the official code's environment: its DepthNet/PoseNet on the checkpoint's weights
# (inputs normalised as its data loaders do) and its quickstart on a folder of images.
_OFFICIAL_SCRIPT = r"""
import argparse, sys, torch
from pathlib import Path
sys.path.insert(0, str(Path(sys.argv[1]) / "api" / "quickstart"))
import src.networks.decoders  # registers the decoders
from src.networks import DepthNet, PoseNet
import run as quickstart
work = Path(sys.argv[2])
ck = torch.load(work / "official.ckpt")
cfg = ck["hyper_parameters"]["cfg"]["net"]
depth, pose = DepthNet(**cfg["depth"]).eval(), PoseNet(**cfg["pose"]).eval()
sub = lambda p: {k[len(p):]: v for k, v in ck["state_dict"].items() if k.startswith(p)}
depth.load_state_dict(sub("nets.depth."), strict=True)
pose.load_state_dict(sub("nets.pose."), strict=True)
inp = torch.load(work / "inputs.pt")
mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
x, y = (inp["x"] - mean) / std, (inp["y"] - mean) / std
with torch.no_grad():
    disp = depth(x)["disp"]
    p = pose(torch.cat([x, y], 1))
torch.save({"disp": disp, "pose": torch.cat([p["R"][:, 0], p["t"][:, 0]], 1), "fs": p["fs"], "cs": p["cs"]},
           work / "official_out.pt")
quickstart.main(argparse.Namespace(ckpt_file=work / "official.ckpt", img_dir=work / "imgs", img_ext=".png",
                                   out_dir=work / "quickstart", out_ext=[".npy"], width=128, height=128, device="cpu"))
"""


@pytest.mark.skipif(not (OFFICIAL_DIR / "src" / "networks").is_dir() or not OFFICIAL_PY.is_file(),
                    reason="official KBR code or its Python environment not available")
def test_against_the_official_code(nets, official_ckpt, tmp_path):
    from PIL import Image

    from kbr.cli.predict import main as predict_main

    depth, pose = nets
    work = tmp_path
    (work / "official.ckpt").write_bytes(official_ckpt.read_bytes())
    (work / "imgs").mkdir()
    rng = np.random.default_rng(0)
    for name, (h, w) in {"land": (100, 150), "port": (150, 100), "odd": (77, 131), "exact": (96, 128)}.items():
        Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(work / "imgs" / f"{name}.png")
    x, y = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    torch.save({"x": x, "y": y}, work / "inputs.pt")
    env = dict(os.environ, PYTHONPATH=str(OFFICIAL_DIR))
    res = subprocess.run([str(OFFICIAL_PY), "-c", _OFFICIAL_SCRIPT, str(OFFICIAL_DIR), str(work)], cwd=work, env=env,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    ref = torch.load(work / "official_out.pt")
    with torch.no_grad():
        ours = depth(x)
        out = pose.forward_normalised(x, y)
    for s in range(4):
        assert (ours[s] - ref["disp"][s]).abs().max() < 1e-6
    for k in ("pose", "fs", "cs"):
        assert (out[k] - ref[k]).abs().max() < 1e-6
    # The quickstart's .npy (its --out-ext .npy) against kbr-predict's on the same images.
    assert predict_main(["--ckpt", str(official_ckpt), str(work / "imgs"), "--out", str(work / "ours"),
                         "--width", "128", "--height", "128", "--no-progress", "--batch-size", "1"]) == 0
    for f in sorted((work / "quickstart").glob("*.npy")):
        a, b = np.load(f), np.load(work / "ours" / f.name)
        assert a.shape == b.shape and np.abs(a - b).max() < 1e-6, f.name
    assert len(list((work / "quickstart").glob("*.npy"))) == 4
