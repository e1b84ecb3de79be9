"""The demo's pose network: a fixed correlation stem (kbr.nets.flow) under a grid MLP head. The stem
recovers known shifts of real rendered texture, tells expansion from contraction, and the network is a
plain PoseNet (learned K heads, checkpoints, any input size)."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from kbr.nets import PoseNet, create_encoder
from kbr.nets.flow import FlowPyramidEncoder, box_filter, soft_flow


def rendered_frame(h: int = 96, w: int = 160) -> torch.Tensor:
    from kbr.data.synthetic.scene import random_scene
    from kbr.data.synthetic.trajectory import random_trajectory

    rng = np.random.default_rng(3)
    scene = random_scene(rng, "natural", 10)
    pose = random_trajectory(rng, "natural", 2)[0]
    K = np.array([[0.8 * w, 0, w / 2, 0], [0, 0.8 * w, h / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    rgb, _ = scene.render(K, pose, h, w)
    return torch.from_numpy(rgb).float().permute(2, 0, 1)[None]


def test_box_filter_is_the_replicate_padded_mean():
    x = torch.rand(2, 3, 11, 17)
    ref = F.avg_pool2d(F.pad(x, (2, 2, 2, 2), mode="replicate"), 5, stride=1)
    assert torch.allclose(box_filter(x, 2), ref, atol=1e-6)
    assert box_filter(x, 0) is x


def test_soft_flow_finds_an_integer_shift_of_texture():
    g = torch.rand(1, 1, 40, 60)
    g = box_filter(g, 1)   # a smooth texture: its correlation peak is unambiguous
    from kbr.nets.flow import normalised_texture
    for dx, dy in [(2, 0), (0, -1), (-3, 2)]:
        shifted = torch.roll(g, shifts=(dy, dx), dims=(2, 3))   # the support: content moved by (dx, dy)
        flow = soft_flow(normalised_texture(g), normalised_texture(shifted), radius=3)
        inner = flow[:, :, 6:-6, 6:-6]
        assert inner[:, 0].median().item() == pytest.approx(dx, abs=0.25)
        assert inner[:, 1].median().item() == pytest.approx(dy, abs=0.25)
        assert inner[:, 2].median().item() > 0.5          # a confident match
    with pytest.raises(ValueError, match="single-channel"):
        soft_flow(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8))


def test_the_stem_tells_expansion_from_contraction_on_a_rendered_frame():
    """A zoom about the centre: flow pointing away from it (divergence > 0) for a zoom-in, towards
    it for a zoom-out; the flow grid's x-component changes sign across the image."""
    x = rendered_frame()
    enc = FlowPyramidEncoder(grid=(4, 4))
    div = {}
    for f in (1.06, 1 / 1.06):
        theta = torch.tensor([[[1 / f, 0, 0], [0, 1 / f, 0]]], dtype=torch.float32)
        zoomed = F.grid_sample(x, F.affine_grid(theta, x.shape, align_corners=False), padding_mode="border",
                               align_corners=False)
        g = enc(torch.cat([x, zoomed], 1))[0][0]            # (9, 4, 4): (u, v, conf) per level
        u = g[[0, 3, 6]].mean(0)                             # the levels' u, averaged
        div[f > 1] = float((u[:, 2:].mean() - u[:, :2].mean()))   # right half minus left half
    assert div[True] > 0.02 and div[False] < -0.02, div


def test_pose_net_with_the_stem_runs_at_any_size_and_learns_K():
    net = PoseNet("flow_pyramid", pretrained=False, learn_K=True, hidden=8, head="grid", grid=(4, 4),
                  head_width=16, convention="corrected")
    for h, w in [(96, 160), (160, 96), (64, 64)]:
        T, K = net(torch.rand(2, 3, h, w), torch.rand(2, 3, h, w))
        assert T.shape == (2, 4, 4) and K.shape == (2, 4, 4) and torch.isfinite(T).all()
    # Gradients reach the heads; the stem has no parameters.
    T, K = net(torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96))
    (T[:, :3, 3].sum() + K[:, 0, 0].sum()).backward()
    assert all(p.grad is not None for p in net.parameters())
    assert sum(p.numel() for p in net.encoder.parameters()) == 0
    # bf16 autocast elsewhere: the stem still computes in fp32.
    with torch.autocast("cpu", dtype=torch.bfloat16):
        feat = net.encoder(torch.rand(1, 6, 64, 96))[0]
    assert feat.dtype == torch.float32


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="no weights"):
        create_encoder("flow_pyramid", pretrained=True, in_chans=6)
    with pytest.raises(ValueError, match="in_chans must be 6"):
        create_encoder("flow_pyramid", in_chans=3)
    with pytest.raises(ValueError, match="head must be"):
        PoseNet("flow_pyramid", pretrained=False, head="flat")
    with pytest.raises(ValueError, match="too small"):
        FlowPyramidEncoder()(torch.rand(1, 6, 4, 4))


def test_frozen_K_heads_get_no_gradient_until_their_step():
    """model.K_frozen_steps: the warp uses the K heads' output, but no gradient reaches them before that
    optimiser step (global step 0 here, no trainer); the pose heads learn all along."""
    from kbr.module import KBRModule
    from kbr.nets import DepthNet

    torch.manual_seed(0)
    b, h, w = 2, 64, 96
    imgs = torch.rand(b, 3, 3, h, w)
    batch = {"imgs": imgs, "imgs_aug": imgs, "offsets": torch.tensor([[-1, 1]] * b),
             "K": torch.eye(4).repeat(b, 1, 1)}
    for frozen, expect_grad in [(10, False), (0, True)]:
        torch.manual_seed(0)
        pose = PoseNet("flow_pyramid", pretrained=False, learn_K=True, hidden=8, head="grid", grid=(4, 4),
                       head_width=16, convention="corrected")
        model = KBRModule(DepthNet("test_resnet", pretrained=False, num_scales=4, decoder_channels=(8, 16, 32, 64, 128)),
                          pose, convention="corrected", K_frozen_steps=frozen)
        model.train()
        loss, _ = model.forward_losses(batch)
        loss.backward()
        k_grads = [p.grad for n, p in pose.named_parameters() if n.startswith(("decoders.focal", "decoders.offset"))]
        assert all((g is not None) == expect_grad for g in k_grads), frozen
        assert all(p.grad is not None for n, p in pose.named_parameters() if n.startswith("decoders.pose"))


def test_zero_init_pose_starts_at_the_identity_and_still_learns():
    torch.manual_seed(0)
    net = PoseNet("flow_pyramid", pretrained=False, learn_K=True, hidden=8, head="grid", grid=(4, 4), head_width=16,
                  out_scale=0.05, zero_init_pose=True, convention="corrected")
    a, b = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    T, K = net(a, b)
    assert torch.equal(T, torch.eye(4).expand(2, 4, 4))
    T[:, :3, 3].sum().backward()
    assert net.decoders["pose"][-1].weight.grad.abs().sum() > 0       # the zeroed layer gets a gradient
    off = PoseNet("flow_pyramid", pretrained=False, hidden=8, head="grid", grid=(4, 4), head_width=16, out_scale=0.05)
    assert not torch.equal(off(a, b)[0], torch.eye(4).expand(2, 4, 4))
    pooled = PoseNet("test_resnet", pretrained=False, hidden=8, zero_init_pose=True)   # the official head too
    assert torch.equal(pooled(a, b)[0], torch.eye(4).expand(2, 4, 4))
