"""The step's named profiling regions, and the compiled step (``model.compile=true``) against eager."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch.profiler import ProfilerActivity, profile

from conftest import tiny_overrides
from kbr.module import KBRModule
from kbr.nets import DepthNet, PoseNet
from kbr.profiling import GROUPS, OTHER, labelled, mark_module, region, step_profile

REPO = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent


def _batch(b=2, h=64, w=96, seed=0):
    g = torch.Generator().manual_seed(seed)
    imgs = torch.rand(b, 3, 3, h, w, generator=g)
    K = torch.eye(4).repeat(b, 1, 1)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2] = 0.8 * w, 1.2 * h, w / 2, h / 2
    return {"imgs": imgs, "imgs_aug": imgs.clone(), "K": K, "offsets": torch.tensor([[-1, 1]] * b),
            "redraws": torch.zeros(b, dtype=torch.long)}


def _model(compile=False, seed=0):
    torch.manual_seed(seed)
    return KBRModule(DepthNet("test_resnet", pretrained=False, num_scales=4, decoder_channels=(8, 16, 32, 64, 128)),
                     PoseNet("test_resnet", pretrained=False, learn_K=True, hidden=8), compile=compile)


def test_every_region_has_forward_and_backward_time():
    model = _model()
    model.train()
    for head in ("focal", "offset"):
        mark_module(model.pose_net.decoders[head], "intrinsics_head")
    batch = _batch()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        loss, _ = model.forward_losses(batch)
        loss.backward()
    res = step_profile(prof.events())
    for g in GROUPS:
        assert res["forward"][g] > 0, f"no forward time in region {g}"
        assert res["backward"][g] > 0, f"no backward time credited to region {g}"
    assert "GridSampler2DBackward0" in res["backward_ops"]["view_synthesis"]
    assert "ReflectBoxMean3Backward" in res["backward_ops"]["ssim"]
    assert "ConvolutionBackward0" in res["backward_ops"]["depth_net"]
    assert any("Min" in k for k in res["backward_ops"]["min_reprojection"])
    # The regions take most of the backward: little is left unattributed (AccumulateGrad, the sum).
    assert res["backward"][OTHER] < 0.2 * sum(res["backward"].values())


def test_region_names_are_checked():
    with pytest.raises(ValueError, match="unknown profiling region 'sssim'"):
        region("sssim")
    with pytest.raises(ValueError, match="expected one of depth_net"):
        labelled(lambda: None, "warp")


def _no_compiler() -> str | None:
    if not (shutil.which("g++") or shutil.which("c++")):
        return "torch.compile's CPU backend (inductor) needs a C++ compiler; none on PATH"
    return None


@pytest.mark.skipif(_no_compiler() is not None, reason=_no_compiler() or "")
def test_compiled_loss_and_gradients_equal_eager():
    batch = _batch()
    out = []
    for compile in (False, True):
        model = _model(compile=compile)
        model.train()
        torch.manual_seed(1)              # the automask noise
        loss, _ = model.forward_losses(batch)
        loss.backward()
        grads = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
        out.append((float(loss), grads, sorted(model.state_dict())))
    (l0, g0, k0), (l1, g1, k1) = out
    assert abs(l0 - l1) < 1e-5 * abs(l0), (l0, l1)
    # Fused kernels sum in another order: the gradients agree to float accumulation, not bitwise.
    assert float((g0 - g1).norm() / g0.norm()) < 1e-3
    assert k0 == k1      # in-place compile: the checkpoint keys of the eager networks, no "_orig_mod."


def test_compiled_run_resumed_after_a_kill_is_bit_identical(tiny_synthetic, tmp_path):
    """train.py with model.compile=true, killed after step 5 and run again, against an uninterrupted
    compiled run. The aot_eager backend: the same graph capture (Dynamo, AOT autograd) and the same
    in-place compile of the networks as inductor, without its minutes of C++ kernels per run on 2 cores
    (the loss equality above runs inductor)."""
    env = {**os.environ, "PYTHONPATH": f"{TESTS}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}

    def train(run_dir, extra=(), expect=0):
        cmd = [sys.executable, str(REPO / "train.py"), *tiny_overrides(tiny_synthetic, run_dir), "evaluate=false",
               "model.compile=true", "model.compile_backend=aot_eager", "trainer.max_epochs=1",
               "+trainer.limit_train_batches=6", "data.eval.every_n_epochs=null",
               "checkpoint_every_n_steps=2", *extra]
        p = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
        assert p.returncode == expect, p.stderr[-3000:]
        return p

    def weights(run_dir):
        ck = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
        return ck["global_step"], ck["state_dict"]

    ref_dir, run_dir = tmp_path / "ref", tmp_path / "run"
    train(ref_dir)
    train(run_dir, ["+callbacks.kill._target_=train_hooks.KillAfterStep", "+callbacks.kill.step=5",
                    "+callbacks.kill.at=batch_end"], expect=-9)
    assert weights(run_dir)[0] == 4
    p = train(run_dir)
    assert "Resuming from" in p.stderr + p.stdout
    (step, w), (ref_step, ref) = weights(run_dir), weights(ref_dir)
    assert step == ref_step == 6
    assert not any("_orig_mod" in k for k in w)
    for k in ref:
        assert torch.equal(w[k], ref[k]), k
