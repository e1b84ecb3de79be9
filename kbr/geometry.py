"""Camera geometry as pure, batched, differentiable torch functions.

Conventions (one source of truth for the whole project):
- intrinsics ``K`` are (B, 4, 4) homogeneous matrices;
- pixel coordinates put the centre of pixel (row i, column j) at (u=j, v=i);
- a relative pose ``T`` (B, 4, 4) maps points from the target camera into the support camera;
- camera axes: x right, y down, z forward.
"""
from __future__ import annotations

import torch
from torch import Tensor
import torch.nn.functional as F

__all__ = [
    "pixel_grid", "backproject", "project", "axis_angle_to_matrix", "pose_vector_to_matrix",
    "invert_pose", "scale_intrinsics", "crop_intrinsics", "flip_intrinsics", "make_intrinsics",
    "disp_to_depth", "depth_to_disp", "sigmoid_to_depth", "warp_image",
]


def pixel_grid(h: int, w: int, device=None, dtype=torch.float32) -> Tensor:
    """Homogeneous pixel coordinates (3, h*w) ordered row-major."""
    v, u = torch.meshgrid(torch.arange(h, device=device, dtype=dtype),
                          torch.arange(w, device=device, dtype=dtype), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(h * w, device=device, dtype=dtype)])


def backproject(depth: Tensor, K_inv: Tensor) -> Tensor:
    """Depth (B, 1, H, W) and inverse intrinsics (B, 4, 4) -> homogeneous points (B, 4, H*W)."""
    b, _, h, w = depth.shape
    pix = pixel_grid(h, w, depth.device, depth.dtype)
    rays = K_inv[:, :3, :3] @ pix.unsqueeze(0)
    pts = rays * depth.reshape(b, 1, -1)
    return torch.cat([pts, torch.ones_like(pts[:, :1])], dim=1)


def project(points: Tensor, K: Tensor, T: Tensor | None = None, eps: float = 1e-7) -> tuple[Tensor, Tensor]:
    """Project homogeneous points (B, 4, N) through ``K @ T``.

    Returns pixel coordinates (B, 2, N) and the depth in the projecting camera (B, 1, N).
    """
    P = K if T is None else K @ T
    cam = (P @ points)[:, :3]
    z = cam[:, 2:3]
    pix = cam[:, :2] / z.clamp(min=eps)
    return pix, z


def axis_angle_to_matrix(aa: Tensor) -> Tensor:
    """Rodrigues' formula: axis-angle (B, 3) -> rotation (B, 3, 3). Stable near zero angle."""
    theta = aa.norm(dim=-1, keepdim=True)
    small = theta < 1e-6
    axis = aa / torch.where(small, torch.ones_like(theta), theta)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    Kx = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(-1, 3, 3)
    s = torch.sin(theta)[..., None]
    c = torch.cos(theta)[..., None]
    eye = torch.eye(3, device=aa.device, dtype=aa.dtype).expand_as(Kx)
    R = eye + s * Kx + (1 - c) * (Kx @ Kx)
    # First-order expansion keeps the gradient alive for (near) zero rotations.
    x0, y0, z0 = aa.unbind(-1)
    R_small = eye + torch.stack([zero, -z0, y0, z0, zero, -x0, -y0, x0, zero], dim=-1).reshape(-1, 3, 3)
    return torch.where(small[..., None], R_small, R)


def pose_vector_to_matrix(rotation: Tensor, translation: Tensor) -> Tensor:
    """Axis-angle (B, 3) and translation (B, 3) -> (B, 4, 4) transform ``[R | t]``."""
    b = rotation.shape[0]
    T = torch.zeros(b, 4, 4, device=rotation.device, dtype=rotation.dtype)
    T[:, :3, :3] = axis_angle_to_matrix(rotation)
    T[:, :3, 3] = translation
    T[:, 3, 3] = 1
    return T


def invert_pose(T: Tensor) -> Tensor:
    """Closed-form inverse of rigid transforms (B, 4, 4)."""
    R = T[:, :3, :3]
    t = T[:, :3, 3:]
    out = torch.zeros_like(T)
    out[:, :3, :3] = R.transpose(1, 2)
    out[:, :3, 3:] = -R.transpose(1, 2) @ t
    out[:, 3, 3] = 1
    return out


def make_intrinsics(fx, fy, cx, cy) -> Tensor:
    """Stack per-sample focal lengths and principal points (B,) into (B, 4, 4) intrinsics."""
    fx = torch.as_tensor(fx, dtype=torch.float32)
    fy, cx, cy = (torch.as_tensor(v, dtype=fx.dtype, device=fx.device) for v in (fy, cx, cy))
    fx, fy, cx, cy = torch.broadcast_tensors(fx.reshape(-1), fy.reshape(-1), cx.reshape(-1), cy.reshape(-1))
    K = torch.zeros(fx.shape[0], 4, 4, dtype=fx.dtype, device=fx.device)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2] = fx, fy, cx, cy
    K[:, 2, 2] = K[:, 3, 3] = 1
    return K


def scale_intrinsics(K: Tensor, sx: float | Tensor, sy: float | Tensor) -> Tensor:
    """Intrinsics after resizing an image by (sx, sy) with pixel-area (align_corners=False) sampling.

    Pixel centres map as u' = (u + 0.5) * sx - 0.5, hence the half-pixel terms.
    Works on (4, 4) or (B, 4, 4).
    """
    K = K.clone()
    K[..., 0, 0] = K[..., 0, 0] * sx
    K[..., 1, 1] = K[..., 1, 1] * sy
    K[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K


def crop_intrinsics(K: Tensor, x0: float | Tensor, y0: float | Tensor) -> Tensor:
    """Intrinsics after cropping an image whose new top-left pixel was (x0, y0)."""
    K = K.clone()
    K[..., 0, 2] = K[..., 0, 2] - x0
    K[..., 1, 2] = K[..., 1, 2] - y0
    return K


def flip_intrinsics(K: Tensor, width: int) -> Tensor:
    """Intrinsics after a horizontal flip of an image ``width`` pixels wide."""
    K = K.clone()
    K[..., 0, 2] = (width - 1) - K[..., 0, 2]
    return K


def sigmoid_to_depth(sigmoid: Tensor, min_depth: float = 0.1, max_depth: float = 100.0) -> Tensor:
    """Map a sigmoid output in [0, 1] to depth in [min_depth, max_depth] via scaled disparity."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return 1.0 / (min_disp + (max_disp - min_disp) * sigmoid)


def disp_to_depth(disp: Tensor, eps: float = 1e-7) -> Tensor:
    """Inverse of a (positive) disparity; zeros stay zero (invalid)."""
    return torch.where(disp > 0, 1.0 / disp.clamp(min=eps), torch.zeros_like(disp))


depth_to_disp = disp_to_depth  # the same reciprocal, named for readability at call sites


def warp_image(support: Tensor, depth: Tensor, K: Tensor, T: Tensor) -> tuple[Tensor, Tensor]:
    """Synthesise the target view by sampling ``support`` at the reprojected target pixels.

    support (B, C, H, W), depth (B, 1, H, W) of the target, K (B, 4, 4), T target->support.
    Returns the warped image and a (B, 1, H, W) mask of pixels that land inside the support
    in front of its camera. Always runs in fp32: bf16/fp16 here produced NaNs for others.
    """
    b, _, h, w = depth.shape
    with torch.autocast(device_type=depth.device.type, enabled=False):
        depth, K, T, support = depth.float(), K.float(), T.float(), support.float()
        pts = backproject(depth, torch.linalg.inv(K))
        pix, z = project(pts, K, T)
        pix = pix.reshape(b, 2, h, w)
        gx = 2 * (pix[:, 0] + 0.5) / w - 1
        gy = 2 * (pix[:, 1] + 0.5) / h - 1
        grid = torch.stack([gx, gy], dim=-1)
        warped = F.grid_sample(support, grid, mode="bilinear", padding_mode="border", align_corners=False)
        valid = (gx.abs() <= 1) & (gy.abs() <= 1) & (z.reshape(b, h, w) > 0)
    return warped, valid.unsqueeze(1).to(warped.dtype)
