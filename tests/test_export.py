"""kbr-export and kbr.export: ONNX and TorchScript files of tiny checkpoints (kbr and official format),
checked against PyTorch eager; bad input is one line, exit 2, nothing written."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

import kbr
from kbr.checkpoints import to_official_checkpoint
from kbr.cli.export import main
from kbr.export import (CHECK_SIZES, OPSET, ExportError, OnnxDepth, OnnxPose, TorchScriptModel, export_checkpoint,
                        export_model, load_exported, read_metadata)
from kbr.geometry import sigmoid_to_depth
from test_checkpoints import official_nets, small_kbr_checkpoint

SMALL = ((64, 96), (96, 128))   # export-time check sizes of the fast tests (the default ones: one test below)
SIZES = "64x96,96x128"


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    """A kbr-format checkpoint: small decoder, learned-K pose network, random weights everywhere."""
    return small_kbr_checkpoint(tmp_path_factory.mktemp("ckpt") / "last.ckpt", seed=5)


@pytest.fixture(scope="module")
def model(ckpt):
    return kbr.load_model(ckpt)


@pytest.fixture(scope="module")
def exported(ckpt, tmp_path_factory) -> dict:
    """The depth network of ``ckpt`` in both formats, checked at the small sizes: {format: report}."""
    d = tmp_path_factory.mktemp("exported")
    return {fmt: export_checkpoint(ckpt, fmt, d / f"depth.{fmt}", sizes=SMALL) for fmt in ("onnx", "torchscript")}


def images(b: int, h: int, w: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(b, 3, h, w, generator=torch.Generator().manual_seed(seed))


def cli(*args) -> int:
    """kbr-export's exit code (argparse's own errors exit through SystemExit)."""
    try:
        return main([str(a) for a in args])
    except SystemExit as e:
        return e.code


def only(folder: Path, *names: str) -> None:
    """``folder`` holds exactly ``names``: no output, no temporary file left behind."""
    assert sorted(p.name for p in folder.iterdir()) == sorted(names)


def test_onnx_dynamic_batch_and_sizes(exported, model):
    report = exported["onnx"]
    out = report.out
    assert report.passed and [c.shape for c in report.checks] == [(1, 64, 96), (1, 96, 128), (2, 64, 96)]
    proto = onnx.load(str(out))
    onnx.checker.check_model(proto)
    assert [o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")] == [OPSET]
    dims = [d.dim_param for d in proto.graph.input[0].type.tensor_type.shape.dim]
    assert dims == ["batch", "", "height", "width"]
    runner = OnnxDepth(out, threads=1)
    assert runner.output == "disparity" and runner.metadata["checkpoint_format"] == "kbr"
    for x in (images(2, 64, 96), images(1, 128, 160, seed=1), images(2, 96, 64, seed=2)):   # portrait too
        with torch.no_grad():
            ref = model(x).numpy()
        got = runner(x.numpy())
        assert got.shape == ref.shape and np.abs(got - ref).max() <= 1e-4
    only(out.parent, "depth.onnx", "depth.torchscript")


def test_torchscript_dynamic_sizes_and_its_own_size_check(exported, model):
    out = exported["torchscript"].out
    assert exported["torchscript"].passed
    module = torch.jit.load(str(out))
    for x in (images(2, 64, 96), images(1, 160, 128, seed=1)):
        with torch.no_grad():
            assert torch.allclose(module(x), model(x), atol=1e-6, rtol=0)
    with pytest.raises(torch.jit.Error, match="multiples of 32 and at least 64, got 100x96"):
        module(torch.zeros(1, 3, 100, 96))
    with pytest.raises(ValueError, match=r"^image height and width must be multiples of 32 .* got 64x80"):
        TorchScriptModel(out).run(np.zeros((1, 3, 64, 80), np.float32))
    assert read_metadata(out)["network"] == "depth"


def test_depth_output_is_the_geometry_mapping(ckpt, model, tmp_path):
    for fmt in ("onnx", "torchscript"):
        out = tmp_path / f"depth.{fmt}"
        report = export_checkpoint(ckpt, fmt, out, depth=True, sizes=SMALL[:1])
        assert report.outputs == ["depth"] and report.passed
        x = images(2, 64, 96, seed=3)
        with torch.no_grad():
            ref = sigmoid_to_depth(model(x), 0.1, 100.0).numpy()
        got = load_exported(out).run(x.numpy())["depth"]
        assert np.all(np.abs(got - ref) <= 1e-4 * np.maximum(1, ref))
        assert read_metadata(out)["min_depth"] == 0.1 and read_metadata(out)["max_depth"] == 100.0


def test_pose_export_on_a_pair(ckpt, model, exported, tmp_path):
    target, support = images(2, 64, 96, seed=4), images(2, 64, 96, seed=5)
    with torch.no_grad():
        T_ref, K_ref = model.pose(target, support)
    assert torch.equal(K_ref, model.intrinsics(target, support))
    for fmt in ("onnx", "torchscript"):
        out = tmp_path / f"pose.{fmt}"
        assert cli("--ckpt", ckpt, "--format", fmt, "--out", out, "--pose", "--sizes", "64x96") == 0
        runner = OnnxPose(out) if fmt == "onnx" else load_exported(out)
        got = runner(target.numpy(), support.numpy()) if fmt == "onnx" else runner.run(target.numpy(), support.numpy())
        assert set(got) == {"T", "K"} and got["T"].shape == (2, 4, 4)
        assert np.abs(got["T"] - T_ref.numpy()).max() <= 1e-4
        assert np.all(np.abs(got["K"] - K_ref.numpy()) <= 1e-4 * np.maximum(1, np.abs(K_ref.numpy())))
    with pytest.raises(ValueError, match="not pose: use OnnxDepth"):
        OnnxPose(exported["onnx"].out)
    with pytest.raises(ValueError, match="support height and width must be multiples of 32"):
        OnnxPose(tmp_path / "pose.onnx")(target.numpy(), support[..., :80].numpy())


def test_the_demos_flow_pose_network_exports_at_any_size(tmp_path):
    """The CPU demo's pose network (the fixed flow stem under a grid head) in both formats, checked at two
    sizes and a batch of 2: the stem's per-level scale and the grid pooling follow the run-time size."""
    from kbr.nets import DepthNet, PoseNet
    from test_checkpoints import ENC, perturb, save_kbr_checkpoint

    torch.manual_seed(0)
    dcfg = {"encoder": ENC, "pretrained": False, "num_scales": 4, "decoder_channels": [8, 16, 32, 64, 128]}
    pcfg = {"encoder": "flow_pyramid", "pretrained": False, "learn_K": True, "hidden": 8, "head": "grid",
            "grid": [8, 8], "head_width": 32, "convention": "corrected"}
    depth, pose = DepthNet(**dcfg).eval(), PoseNet(**pcfg).eval()
    perturb(depth, pose, seed=1)
    ckpt = save_kbr_checkpoint(tmp_path / "flow.ckpt", depth, pose, dcfg, pcfg)
    for fmt in ("onnx", "torchscript"):
        report = export_checkpoint(ckpt, fmt, tmp_path / f"pose.{fmt}", sizes=SMALL, pose=True)
        assert report.passed and len(report.checks) == 3, report


def test_official_checkpoint_at_the_real_sizes(tmp_path, capsys):
    """An official-format checkpoint exports as ours does; the default check runs the three real sizes."""
    depth, pose = official_nets(seed=7)
    torch.save(to_official_checkpoint(depth, pose), tmp_path / "official.ckpt")
    out = tmp_path / "official.onnx"
    assert cli("--ckpt", tmp_path / "official.ckpt", "--format", "onnx", "--out", out) == 0
    text = capsys.readouterr().out
    assert "(official format)" in text and f"ONNX opset {OPSET}" in text and ": ok" in text
    for h, w in CHECK_SIZES:
        assert f"1x{h}x{w}" in text
    assert (384, 640) in CHECK_SIZES and "2x192x320" in text
    x = images(1, 64, 96, seed=8)
    with torch.no_grad():
        ref = depth(x)[0].numpy()
    assert np.abs(OnnxDepth(out)(x.numpy()) - ref).max() <= 1e-4
    assert read_metadata(out)["checkpoint_format"] == "official"


@pytest.fixture(scope="module")
def bad_files(ckpt, tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bad")
    torch.save({"weights": torch.zeros(3)}, d / "random.pt")
    state = torch.load(ckpt, weights_only=False)
    pose_only = {k: v for k, v in state["state_dict"].items() if k.startswith("pose_net.")}
    torch.save({**state, "state_dict": pose_only}, d / "pose_only.ckpt")
    depth_only = {k: v for k, v in state["state_dict"].items() if k.startswith("depth_net.")}
    torch.save({**state, "state_dict": depth_only}, d / "depth_only.ckpt")
    return {"random": d / "random.pt", "pose_only": d / "pose_only.ckpt", "depth_only": d / "depth_only.ckpt"}


@pytest.mark.parametrize("case, args, says", [
    ("missing ckpt", ["--ckpt", "{tmp}/nope.ckpt", "--format", "onnx"], "does not exist"),
    ("random .pt dict", ["--ckpt", "{random}", "--format", "onnx"], "no 'state_dict'"),
    ("pose weights only", ["--ckpt", "{pose_only}", "--format", "torchscript"], "no 'depth_net.*'"),
    ("--pose without pose weights", ["--ckpt", "{depth_only}", "--format", "onnx", "--pose"], "no pose network"),
    ("unknown format", ["--ckpt", "{ckpt}", "--format", "tflite"], "unknown format 'tflite'"),
    ("no --format", ["--ckpt", "{ckpt}"], "--format required"),
    ("--depth and --pose", ["--ckpt", "{ckpt}", "--format", "onnx", "--depth", "--pose"], "not allowed with"),
    ("bad --sizes", ["--ckpt", "{ckpt}", "--format", "onnx", "--sizes", "100x96"], "not a network input"),
])
def test_bad_input_is_one_line_exit_2_nothing_written(case, args, says, ckpt, bad_files, tmp_path, capsys):
    names = {"tmp": tmp_path, "ckpt": ckpt, **bad_files}
    out = tmp_path / "out" / "model.onnx"
    out.parent.mkdir()
    args = [a.format(**names) for a in args] + ([] if "--sizes" in args else ["--sizes", SIZES])
    rc = cli(*args, "--out", out)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("kbr-export: error: ") and says in err[0], (case, err)
    only(out.parent)


def test_missing_out_folder_or_a_folder_as_out(ckpt, tmp_path, capsys):
    out = tmp_path / "missing" / "model.onnx"
    assert cli("--ckpt", ckpt, "--format", "onnx", "--out", out) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "folder" in err[0] and "does not exist" in err[0]
    assert not out.parent.exists()
    assert cli("--ckpt", ckpt, "--format", "onnx", "--out", tmp_path) == 2   # a folder, not a file
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a folder" in err[0] and "kbr.onnx" in err[0]
    only(tmp_path)


def test_wrong_size_at_inference_is_one_line(exported, capsys):
    for fmt in ("onnx", "torchscript"):
        out = exported[fmt].out
        assert cli("--run", out, "--shape", "100", "96") == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == ["kbr-export: error: image height and width must be multiples of 32 and at least 64, got "
                       "100x96 (resize it, e.g. to 384x640)"], (fmt, err)
        assert cli("--run", out, "--shape", "64", "96", "--batch", "2") == 0
        assert "disparity 2x1x64x96" in capsys.readouterr().out
    with pytest.raises(ValueError, match="got 32x96"):
        OnnxDepth(exported["onnx"].out)(np.zeros((1, 3, 32, 96), np.float32))


def test_a_failed_check_keeps_nothing(ckpt, model, tmp_path, monkeypatch, capsys):
    """A file that differs from eager is not kept (an older file at --out stays as it was), exit 2."""
    out = tmp_path / "depth.onnx"
    out.write_bytes(b"older export")
    with pytest.raises(ExportError, match="differs from PyTorch eager") as e:
        export_model(model, "onnx", out, sizes=SMALL[:1], tolerance=-1.0)
    assert not e.value.report.passed and len(e.value.report.checks) == 2
    assert out.read_bytes() == b"older export"
    only(tmp_path, "depth.onnx")

    from kbr.export import runtime

    run = runtime.OnnxModel.run
    monkeypatch.setattr(runtime.OnnxModel, "run", lambda self, *a: {k: v + 1e-3 for k, v in run(self, *a).items()})
    out.unlink()
    assert cli("--ckpt", ckpt, "--format", "onnx", "--out", out, "--sizes", SIZES) == 2
    err = capsys.readouterr().err
    assert "FAILED" in err and err.strip().splitlines()[-1].startswith("kbr-export: error: the exported depth")
    only(tmp_path)


def test_an_error_while_writing_leaves_nothing(model, tmp_path, monkeypatch):
    def broken(module, args, f, **kwargs):
        Path(f).write_bytes(b"half an ONNX file")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch.onnx, "export", broken)
    with pytest.raises(OSError, match="No space"):
        export_model(model, "onnx", tmp_path / "depth.onnx", sizes=SMALL[:1])
    only(tmp_path)


def test_help_texts_state_defaults():
    from kbr.cli.export import build_parser

    for action in build_parser()._actions:
        if action.option_strings and action.dest != "help":
            assert action.help and "(default" in action.help, action.dest
    assert build_parser().get_default("sizes") == ",".join(f"{h}x{w}" for h, w in CHECK_SIZES)


def test_run_on_a_file_that_is_no_export(ckpt, tmp_path, capsys):
    (tmp_path / "notes.onnx").write_text("hello")
    for path, says in ((ckpt, "is not a TorchScript file"), (tmp_path / "notes.onnx", "is not an ONNX file"),
                       (tmp_path / "nope.onnx", "does not exist")):
        assert cli("--run", path) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], err
