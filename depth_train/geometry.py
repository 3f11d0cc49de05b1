"""Differentiable camera geometry in torch (the training-time twin of sfm_pseudo.geometry).

Shapes: B = batch (often batch x views), H x W image, pixels in OpenCV's convention.
"""

from __future__ import annotations

import torch


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (*, 3) rotation vectors -> (*, 3, 3) rotation matrices (safe at zero angle)."""
    theta = axis_angle.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    k = axis_angle / theta
    K = skew(k)
    th = theta[..., None]
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand(K.shape)
    return eye + torch.sin(th) * K + (1 - torch.cos(th)) * (K @ K)


def skew(v: torch.Tensor) -> torch.Tensor:
    """(*, 3) -> (*, 3, 3) cross-product matrices."""
    z = torch.zeros_like(v[..., 0])
    return torch.stack(
        [
            torch.stack([z, -v[..., 2], v[..., 1]], -1),
            torch.stack([v[..., 2], z, -v[..., 0]], -1),
            torch.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def pose_from_vector(axis_angle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """(*, 3), (*, 3) -> (*, 4, 4) rigid transforms [R(axis_angle) | translation]."""
    T = torch.zeros(
        axis_angle.shape[:-1] + (4, 4), dtype=axis_angle.dtype, device=axis_angle.device
    )
    T[..., :3, :3] = axis_angle_to_matrix(axis_angle)
    T[..., :3, 3] = translation
    T[..., 3, 3] = 1.0
    return T


def pixel_grid(height: int, width: int, *, device=None, dtype=torch.float32) -> torch.Tensor:
    """(3, H*W) homogeneous pixel centres [u, v, 1] in row-major order."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack(
        [u.reshape(-1), v.reshape(-1), torch.ones(height * width, device=device, dtype=dtype)]
    )


def backproject(depth: torch.Tensor, inv_K: torch.Tensor) -> torch.Tensor:
    """depth (B, 1, H, W), inv_K (B, 3, 3) -> camera-frame points (B, 3, H*W)."""
    B, _, H, W = depth.shape
    rays = inv_K @ pixel_grid(H, W, device=depth.device, dtype=depth.dtype)
    return rays * depth.reshape(B, 1, H * W)


def project(points: torch.Tensor, K: torch.Tensor, b_from_a: torch.Tensor, eps: float = 1e-6):
    """points (B, 3, P) in frame a, K (B, 3, 3) of camera b, b_from_a (B, 4, 4) -> (uv (B, 2, P),
    z (B, 1, P)) in camera b."""
    X = b_from_a[:, :3, :3] @ points + b_from_a[:, :3, 3:]
    z = X[:, 2:3]
    uv = (K @ (X / z.clamp_min(eps)))[:, :2]
    return uv, z


def pixels_to_grid(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates (*, 2) of an image of height x width -> grid_sample coordinates (*, 2)
    in [-1, 1], for align_corners=True."""
    return torch.stack([2 * uv[..., 0] / (width - 1) - 1, 2 * uv[..., 1] / (height - 1) - 1], -1)
