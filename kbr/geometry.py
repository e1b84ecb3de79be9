"""Camera geometry as pure, batched, differentiable torch functions.

Conventions (one source of truth for the whole project):
- intrinsics ``K`` are (B, 4, 4) homogeneous matrices;
- pixel coordinates put the centre of pixel (row i, column j) at (u=j, v=i);
- a relative pose ``T`` (B, 4, 4) maps points from the target camera into the support camera;
- camera axes: x right, y down, z forward.

``convention`` selects how K follows an image through resizing, cropping and flipping, and how view
synthesis turns projected pixels into sampling locations:

- ``"official"`` (the default, what the published KBR numbers were trained with): K rows are scaled by
  the resize factor (no half-pixel term), a centre crop scales the principal point by the crop
  ratio, a flip leaves K unchanged, a normalised principal point c means ``c * W``, and sampling
  normalises pixels by ``W - 1`` while ``grid_sample`` runs with ``align_corners=False``;
- ``"corrected"``: every step exact for pixel centres at integers (``(u + 0.5) * s - 0.5``,
  ``cx - x0``, ``W - 1 - cx``, ``c * W - 0.5``, sampling at ``(u + 0.5) / W``), so a warp with the
  true depth, pose and K reproduces the target image.
"""
from __future__ import annotations

import torch
from torch import Tensor
import torch.nn.functional as F

__all__ = [
    "CONVENTIONS", "check_convention", "pixel_grid", "backproject", "project", "axis_angle_to_matrix",
    "pose_vector_to_matrix", "invert_pose", "scale_intrinsics", "crop_intrinsics", "flip_intrinsics",
    "make_intrinsics", "intrinsics_from_normalised", "disp_to_depth", "depth_to_disp", "sigmoid_to_disp",
    "sigmoid_to_depth", "sampling_grid", "warp_supports", "warp_image",
]

CONVENTIONS = ("official", "corrected")


def check_convention(convention: str) -> str:
    if convention not in CONVENTIONS:
        raise ValueError(f"unknown convention '{convention}': expected one of {CONVENTIONS}")
    return convention


def pixel_grid(h: int, w: int, device=None, dtype=torch.float32) -> Tensor:
    """Homogeneous pixel coordinates (3, h*w) ordered row-major."""
    v, u = torch.meshgrid(torch.arange(h, device=device, dtype=dtype),
                          torch.arange(w, device=device, dtype=dtype), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(h * w, device=device, dtype=dtype)])


def unproject(depth: Tensor, K_inv: Tensor) -> Tensor:
    """Depth (..., 1, H, W) and inverse intrinsics (..., 4, 4), leading dimensions broadcasting ->
    camera points (..., 3, H*W)."""
    h, w = depth.shape[-2:]
    rays = K_inv[..., :3, :3] @ pixel_grid(h, w, depth.device, depth.dtype)
    return rays * depth.flatten(-3)[..., None, :]


def backproject(depth: Tensor, K_inv: Tensor) -> Tensor:
    """Depth (B, 1, H, W) and inverse intrinsics (B, 4, 4) -> homogeneous points (B, 4, H*W)."""
    pts = unproject(depth, K_inv)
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


def intrinsics_from_normalised(f: Tensor, c: Tensor, h: int, w: int, convention: str = "official") -> Tensor:
    """Pixel K (B, 4, 4) of an (h, w) image from normalised focal lengths and principal points (B, 2),
    i.e. fractions of the image width/height (the learned-K heads, KITTI's fixed K)."""
    off = 0.5 if check_convention(convention) == "corrected" else 0.0
    return make_intrinsics(f[:, 0] * w, f[:, 1] * h, c[:, 0] * w - off, c[:, 1] * h - off)


def scale_intrinsics(K: Tensor, sx: float | Tensor, sy: float | Tensor, convention: str = "official") -> Tensor:
    """Intrinsics after resizing an image by (sx, sy). Works on (4, 4) or (B, 4, 4).

    ``corrected``: pixel-area (align_corners=False) resizing maps pixel centres as
    u' = (u + 0.5) * sx - 0.5, hence the half-pixel terms. ``official``: rows scaled by the factors.
    """
    K = K.clone()
    K[..., 0, 0] = K[..., 0, 0] * sx
    K[..., 1, 1] = K[..., 1, 1] * sy
    if check_convention(convention) == "corrected":
        K[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
        K[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    else:
        K[..., 0, 2] = K[..., 0, 2] * sx
        K[..., 1, 2] = K[..., 1, 2] * sy
    return K


def crop_intrinsics(K: Tensor, x0: float | Tensor, y0: float | Tensor, crop_shape: tuple[int, int] | None = None,
                    shape: tuple[int, int] | None = None, convention: str = "official") -> Tensor:
    """Intrinsics after cropping an image to the window whose top-left pixel was (x0, y0).

    ``corrected``: the principal point moves by the offset. ``official`` (centre crops only, as the
    official AR-Aug): the principal point is scaled by the crop ratio ``crop_shape / shape``, which is
    exact only for a principal point at the image centre.
    """
    K = K.clone()
    if check_convention(convention) == "corrected":
        K[..., 0, 2] = K[..., 0, 2] - x0
        K[..., 1, 2] = K[..., 1, 2] - y0
    else:
        if crop_shape is None or shape is None:
            raise ValueError("crop_intrinsics(convention='official') needs crop_shape and shape")
        K[..., 0, 2] = K[..., 0, 2] * crop_shape[1] / shape[1]
        K[..., 1, 2] = K[..., 1, 2] * crop_shape[0] / shape[0]
    return K


def flip_intrinsics(K: Tensor, width: int, convention: str = "official") -> Tensor:
    """Intrinsics after a horizontal flip of an image ``width`` pixels wide (``official``: unchanged,
    as the official loader, which is exact only for a principal point at the centre)."""
    K = K.clone()
    if check_convention(convention) == "corrected":
        K[..., 0, 2] = (width - 1) - K[..., 0, 2]
    return K


def sigmoid_to_disp(sigmoid: Tensor, min_depth: float = 0.1, max_depth: float = 100.0) -> Tensor:
    """Map a sigmoid output in [0, 1] to the scaled disparity in [1 / max_depth, 1 / min_depth]
    (a tensor, or a NumPy array: the same arithmetic, precision kept)."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return min_disp + (max_disp - min_disp) * sigmoid


def sigmoid_to_depth(sigmoid: Tensor, min_depth: float = 0.1, max_depth: float = 100.0) -> Tensor:
    """Map a sigmoid output in [0, 1] to depth in [min_depth, max_depth] via scaled disparity."""
    return 1.0 / sigmoid_to_disp(sigmoid, min_depth, max_depth)


def disp_to_depth(disp: Tensor, eps: float = 1e-7) -> Tensor:
    """Inverse of a (positive) disparity; zeros stay zero (invalid)."""
    return torch.where(disp > 0, 1.0 / disp.clamp(min=eps), torch.zeros_like(disp))


depth_to_disp = disp_to_depth  # the same reciprocal, named for readability at call sites


def sampling_grid(depth: Tensor, K: Tensor, T: Tensor, convention: str = "official") -> tuple[Tensor, Tensor]:
    """Where each target pixel lands in the support, as ``grid_sample`` coordinates.

    depth (..., 1, H, W), K (..., 4, 4) and T (..., 4, 4) target->support, with leading dimensions
    that broadcast (e.g. scales x supports x batch). Returns the grid (..., H, W, 2) in [-1, 1] and
    the depth in the support camera (..., H, W). See ``warp_image`` for the two conventions.
    """
    h, w = depth.shape[-2:]
    # inv_ex: the same inverse as linalg.inv without its singularity check, a device->host sync per call.
    cam = T[..., :3, :3] @ unproject(depth, torch.linalg.inv_ex(K).inverse) + T[..., :3, 3:]
    z = cam[..., 2:3, :]
    if check_convention(convention) == "official":
        # Divides x, y and z by max(z, 0.1) and keeps K @ (.) undivided below z = 0.1.
        pix = (K[..., :3, :3] @ (cam / z.clamp(min=0.1)))[..., :2, :]
        gx, gy = 2 * pix[..., 0, :] / (w - 1) - 1, 2 * pix[..., 1, :] / (h - 1) - 1
    else:
        pix = (K[..., :3, :3] @ cam)[..., :2, :] / z.clamp(min=1e-7)
        gx, gy = 2 * (pix[..., 0, :] + 0.5) / w - 1, 2 * (pix[..., 1, :] + 0.5) / h - 1
    grid = torch.stack([gx, gy], dim=-1)
    return grid.unflatten(-2, (h, w)), z[..., 0, :].unflatten(-1, (h, w))


def in_view(grid: Tensor, z: Tensor) -> Tensor:
    """Where a ``sampling_grid`` sample lands inside the support image, in front of its camera."""
    return (grid.abs() <= 1).all(-1) & (z > 0)


def warp_supports(supports: Tensor, depth: Tensor, K: Tensor, T: Tensor, convention: str = "official",
                  return_valid: bool = False) -> Tensor | tuple[Tensor, Tensor]:
    """Every support (N, B, C, H, W) warped with every depth map (S, B, 1, H, W) (e.g. the decoder
    scales, upsampled), K (B, 4, 4), T (N, B, 4, 4) -> (S, N, B, C, H, W). Always fp32.

    One ``grid_sample`` per support image with the S grids stacked along the height: the supports are
    never copied S times. Values equal ``warp_image`` pair by pair; ``return_valid`` also returns its
    mask, (S, N, B, 1, H, W) bool: the pixel lands inside the support, in front of its camera.
    """
    s, b = depth.shape[:2]
    n, _, c, h, w = supports.shape
    with torch.autocast(device_type=depth.device.type, enabled=False):
        grid, z = sampling_grid(depth.float()[:, None], K.float()[None, None], T.float()[None], convention)
        valid = in_view(grid, z) if return_valid else None                        # (S, N, B, H, W)
        grid = grid.permute(1, 2, 0, 3, 4, 5).reshape(n * b, s * h, w, 2)   # (N*B, S*H, W, 2)
        out = F.grid_sample(supports.float().flatten(0, 1), grid, mode="bilinear", padding_mode="border",
                            align_corners=False)                               # (N*B, C, S*H, W)
    out = out.view(n, b, c, s, h, w).permute(3, 0, 1, 2, 4, 5)
    return (out, valid.unsqueeze(-3)) if return_valid else out


def warp_image(support: Tensor, depth: Tensor, K: Tensor, T: Tensor,
               convention: str = "official") -> tuple[Tensor, Tensor]:
    """Synthesise the target view by sampling ``support`` at the reprojected target pixels.

    support (B, C, H, W), depth (B, 1, H, W) of the target, K (B, 4, 4), T target->support; B can
    stack several supports and scales. Returns the warped image and a (B, 1, H, W) mask of pixels
    that land inside the support in front of its camera. Always runs in fp32: bf16/fp16 here
    produced NaNs for others.

    ``official`` divides by the depth clamped at 0.1 and normalises by ``W - 1`` (sampling location
    ``u * W / (W - 1) - 0.5`` in pixel-centre coordinates: a slight zoom and half-pixel shift);
    ``corrected`` samples exactly at the projected pixel.
    """
    with torch.autocast(device_type=depth.device.type, enabled=False):
        depth, K, T, support = depth.float(), K.float(), T.float(), support.float()
        grid, z = sampling_grid(depth, K, T, convention)
        warped = F.grid_sample(support, grid, mode="bilinear", padding_mode="border", align_corners=False)
        valid = in_view(grid, z)
    return warped, valid.unsqueeze(1).to(warped.dtype)
