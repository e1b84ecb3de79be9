import math

import pytest
import torch

from kbr.geometry import (axis_angle_to_matrix, backproject, crop_intrinsics, flip_intrinsics,
                          intrinsics_from_normalised, invert_pose, make_intrinsics, pose_vector_to_matrix, project,
                          scale_intrinsics, sigmoid_to_depth, warp_image)


def test_axis_angle_known_rotations():
    R = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, math.pi / 2]]))[0]
    # 90 degrees about z maps x to y.
    assert torch.allclose(R @ torch.tensor([1.0, 0, 0]), torch.tensor([0.0, 1, 0]), atol=1e-6)
    R = axis_angle_to_matrix(torch.tensor([[math.pi, 0.0, 0.0]]))[0]
    assert torch.allclose(R, torch.diag(torch.tensor([1.0, -1, -1])), atol=1e-6)
    R = axis_angle_to_matrix(torch.zeros(1, 3))[0]
    assert torch.allclose(R, torch.eye(3))


def test_axis_angle_is_orthonormal_and_matches_angle():
    aa = torch.randn(16, 3)
    R = axis_angle_to_matrix(aa)
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(16, 3, 3), atol=1e-5)
    angle = torch.arccos(((R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1))
    expected = aa.norm(dim=-1) % (2 * math.pi)
    expected = torch.minimum(expected, 2 * math.pi - expected)
    assert torch.allclose(angle, expected, atol=1e-4)


def test_pose_inverse():
    T = pose_vector_to_matrix(torch.randn(4, 3) * 0.3, torch.randn(4, 3))
    assert torch.allclose(invert_pose(T) @ T, torch.eye(4).expand(4, 4, 4), atol=1e-5)


def test_backproject_project_roundtrip():
    K = make_intrinsics([50.0], [55.0], [31.5], [23.0])
    depth = torch.rand(1, 1, 48, 64) * 10 + 1
    pts = backproject(depth, torch.linalg.inv(K))
    pix, z = project(pts, K)
    v, u = torch.meshgrid(torch.arange(48.0), torch.arange(64.0), indexing="ij")
    assert torch.allclose(pix[0, 0], u.reshape(-1), atol=1e-3)
    assert torch.allclose(pix[0, 1], v.reshape(-1), atol=1e-3)
    assert torch.allclose(z[0, 0], depth.reshape(-1), atol=1e-4)


@pytest.mark.parametrize("sx,sy", [(0.5, 0.5), (2.0, 1.5), (160 / 256, 96 / 144)])
def test_scale_intrinsics_matches_resized_projection(sx, sy):
    K = make_intrinsics([100.0], [90.0], [60.0], [40.0])
    X = torch.tensor([[[1.0], [-0.5], [4.0], [1.0]]])
    u, _ = project(X, K)
    u2, _ = project(X, scale_intrinsics(K, sx, sy, "corrected"))
    # A pixel centre u maps to (u + 0.5) * s - 0.5 under align_corners=False resizing.
    assert torch.allclose(u2[0, 0], (u[0, 0] + 0.5) * sx - 0.5, atol=1e-4)
    assert torch.allclose(u2[0, 1], (u[0, 1] + 0.5) * sy - 0.5, atol=1e-4)
    # The official rule scales the rows: u' = u * s (half a pixel off per unit of scale change).
    u3, _ = project(X, scale_intrinsics(K, sx, sy))
    assert torch.allclose(u3[0, 0], u[0, 0] * sx, atol=1e-4) and torch.allclose(u3[0, 1], u[0, 1] * sy, atol=1e-4)


def test_crop_and_flip_intrinsics():
    K = make_intrinsics([100.0], [90.0], [60.0], [40.0])
    Kc = crop_intrinsics(K, 10, 5, convention="corrected")
    assert Kc[0, 0, 2] == 50 and Kc[0, 1, 2] == 35
    # Official centre-crop rule: the principal point scales with the crop (here 108x70 of 128x80).
    Ko = crop_intrinsics(K, 10, 5, (70, 108), (80, 128))
    assert torch.allclose(Ko[0, :2, 2], torch.tensor([60.0 * 108 / 128, 40.0 * 70 / 80]))
    assert torch.equal(Ko[0, :2, :2], K[0, :2, :2])
    with pytest.raises(ValueError, match="crop_shape"):
        crop_intrinsics(K, 10, 5)
    Kf = flip_intrinsics(K, 128, "corrected")
    assert Kf[0, 0, 2] == 127 - 60
    assert torch.equal(flip_intrinsics(K, 128), K)          # official: K unchanged by a flip
    X = torch.tensor([[[1.0], [0.5], [3.0], [1.0]]])
    Xf = X.clone()
    Xf[0, 0] = -Xf[0, 0]
    u, _ = project(X, K)
    uf, _ = project(Xf, Kf)
    assert torch.allclose(uf[0, 0], 127 - u[0, 0], atol=1e-4)
    with pytest.raises(ValueError, match="unknown convention"):
        flip_intrinsics(K, 128, "exact")


def test_intrinsics_from_normalised():
    f, c = torch.tensor([[0.58, 1.92]]), torch.tensor([[0.5, 0.5]])
    K = intrinsics_from_normalised(f, c, 192, 640)
    assert torch.allclose(K[0, :2, :3], torch.tensor([[371.2, 0.0, 320.0], [0.0, 368.64, 96.0]]))
    Kc = intrinsics_from_normalised(f, c, 192, 640, "corrected")
    assert torch.allclose(Kc[0, :2, 2], torch.tensor([319.5, 95.5]))   # the image centre, (W - 1) / 2


def test_sigmoid_to_depth_range():
    d = sigmoid_to_depth(torch.tensor([0.0, 1.0]), 0.1, 100.0)
    assert torch.allclose(d, torch.tensor([100.0, 0.1]))


def test_warp_plane_with_true_depth_and_pose_reproduces_target():
    """A textured fronto-parallel plane: warping the support with the true depth/pose/K gives the target."""
    h, w, Z = 48, 64, 5.0
    K = make_intrinsics([40.0], [40.0], [31.5], [23.5])
    T = pose_vector_to_matrix(torch.tensor([[0.0, 0.02, 0.0]]), torch.tensor([[0.1, 0.0, -0.3]]))

    def texture(X):  # colour as a function of the world point on the plane z = Z
        return torch.stack([torch.sin(3 * X[:, 0]) * torch.cos(2 * X[:, 1]), torch.sin(5 * X[:, 1]),
                            torch.cos(4 * X[:, 0] + X[:, 1])], 1) * 0.4 + 0.5

    # Target: world points on the plane seen by the identity camera.
    pts_t = backproject(torch.full((1, 1, h, w), Z), torch.linalg.inv(K))[:, :3].reshape(1, 3, h, w)
    target = texture(pts_t)
    # Support camera: sees the same plane; for each support pixel find its world point on z = Z.
    Tinv = invert_pose(T)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    rays_s = torch.linalg.inv(K[0, :3, :3]) @ torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(h * w)])
    R, t = Tinv[0, :3, :3], Tinv[0, :3, 3:]
    o, d = t, R @ rays_s                       # support camera centre and rays in the target frame
    lam = (Z - o[2]) / d[2]
    Xw = (o + lam * d).reshape(1, 3, h, w)
    support = texture(Xw)
    warped, valid = warp_image(support, torch.full((1, 1, h, w), Z), K, T, "corrected")
    err = ((warped - target).abs() * valid).sum() / (3 * valid.sum())
    assert valid.mean() > 0.8
    assert err < 0.01
    # A wrong depth must not reproduce the target.
    wrong, _ = warp_image(support, torch.full((1, 1, h, w), 2.0), K, T, "corrected")
    assert ((wrong - target).abs() * valid).sum() / (3 * valid.sum()) > 5 * err
    # The official normalisation samples at u * W / (W - 1) - 0.5: measurably off the target.
    off, _ = warp_image(support, torch.full((1, 1, h, w), Z), K, T, "official")
    assert ((off - target).abs() * valid).sum() / (3 * valid.sum()) > 2 * err


def test_official_warp_sampling_location_hand_computed():
    """Identity pose: the official warp samples pixel u at u * W / (W - 1) - 0.5, the corrected one at u."""
    h, w = 4, 9
    K = make_intrinsics([5.0], [5.0], [4.0], [1.5])
    ramp = torch.arange(w, dtype=torch.float32).expand(1, 1, h, w).contiguous()   # value = column
    depth, T = torch.full((1, 1, h, w), 3.0), torch.eye(4)[None]
    exact, _ = warp_image(ramp, depth, K, T, "corrected")
    assert torch.allclose(exact, ramp, atol=1e-5)
    official, _ = warp_image(ramp, depth, K, T, "official")
    u = torch.arange(w, dtype=torch.float32)
    expected = (u * w / (w - 1) - 0.5).clamp(0, w - 1)          # border padding clamps the ends
    assert torch.allclose(official[0, 0, 0], expected, atol=1e-5)
    # Points nearer than 0.1 m are divided by 0.1, not by their depth, and K @ (.) is not
    # dehomogenised: at z = 0.05 pixel u projects to u * z / 0.1 = u / 2.
    near, _ = warp_image(ramp, torch.full((1, 1, h, w), 0.05), K, T, "official")
    expected = (u / 2 * w / (w - 1) - 0.5).clamp(0, w - 1)
    assert torch.allclose(near[0, 0, 0], expected, atol=1e-5)


@pytest.mark.parametrize("convention", ["official", "corrected"])
def test_warp_supports_valid_mask_closed_form_and_equal_to_warp_image(convention):
    """A sideways translation of tx with a fronto-parallel plane at depth Z shifts every pixel by
    f * tx / Z: columns that land past the image's right edge are out of view, and the batched warp's
    mask equals ``warp_image``'s support by support."""
    from kbr.geometry import warp_supports

    h, w, f, Z = 6, 20, 10.0, 2.0
    K = make_intrinsics([f], [f], [(w - 1) / 2], [(h - 1) / 2])
    shifts = torch.tensor([0.0, 3.0, -5.0])                                   # pixels
    T = torch.eye(4).repeat(3, 1, 1)
    T[:, 0, 3] = shifts * Z / f
    supports = torch.rand(3, 1, 2, h, w)
    depth = torch.full((1, 1, 1, h, w), Z)
    out, valid = warp_supports(supports, depth, K, T[:, None], convention, return_valid=True)
    assert out.shape == (1, 3, 1, 2, h, w) and valid.shape == (1, 3, 1, 1, h, w) and valid.dtype == torch.bool
    u = torch.arange(w, dtype=torch.float32)
    if convention == "corrected":   # the image spans [-0.5, w - 0.5] in pixel coordinates
        expected = [(u + s >= -0.5) & (u + s <= w - 0.5) for s in shifts.tolist()]
        for i, e in enumerate(expected):
            assert torch.equal(valid[0, i, 0, 0, 0], e), (i, valid[0, i, 0, 0, 0], e)
    assert valid[0, 0].all()                                                  # no motion: all in view
    assert valid[0, 1, ..., -3:].sum() == 0 and valid[0, 2, ..., :5].sum() == 0
    for i in range(3):
        ref, ref_valid = warp_image(supports[i], depth[0], K, T[i:i + 1], convention)
        assert torch.allclose(out[0, i, 0], ref[0], atol=1e-6)
        assert torch.equal(valid[0, i, 0].float(), ref_valid[0])
