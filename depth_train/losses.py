"""Training losses of the SurroundDepth recipe, for batches of images (B, 3, H, W) in [0, 1].

- photometric error: 0.85 (1 - SSIM) / 2 + 0.15 L1 (Monodepth2);
- warping a source image into the target view with a depth map and a relative pose;
- temporal loss: per-pixel minimum reprojection over the sources, with auto-masking;
- spatial loss: photometric error into a ring neighbour with the known extrinsics, masked by
  validity (in the neighbour's image, in front of it) and by the occlusion mask;
- edge-aware smoothness of the mean-normalised disparity;
- sparse pseudo-depth loss: L1 in metres at the pseudo points, sampled bilinearly.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .geometry import backproject, pixels_to_grid, project


def ssim_dissimilarity(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(1 - SSIM) / 2 per pixel over 3x3 windows (reflection padded), (B, C, H, W)."""
    c1, c2 = 0.01**2, 0.03**2
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    # One pass over the five moments, as a depthwise 3x3 box convolution: the same means as
    # avg_pool2d(3, 1), 4.3-4.7x faster on the CPU forward and backward at 160x96-320x192
    # (benchmarks/bench_networks.py).
    moments = torch.cat([x, y, x * x, y * y, x * y], 1)
    box = moments.new_full((moments.shape[1], 1, 3, 3), 1 / 9)
    mu_x, mu_y, xx, yy, xy = F.conv2d(moments, box, groups=moments.shape[1]).chunk(5, 1)
    sigma_x, sigma_y, sigma_xy = xx - mu_x**2, yy - mu_y**2, xy - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
    den = (mu_x**2 + mu_y**2 + c1) * (sigma_x + sigma_y + c2)
    return torch.clamp((1 - num / den) / 2, 0, 1)


def photometric_error(
    pred: torch.Tensor, target: torch.Tensor, alpha: float = 0.85
) -> torch.Tensor:
    """alpha SSIM + (1 - alpha) L1, averaged over channels: (B, 1, H, W)."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    return alpha * ssim_dissimilarity(pred, target).mean(1, keepdim=True) + (1 - alpha) * l1


def warp(
    source: torch.Tensor,
    depth: torch.Tensor,
    K_target: torch.Tensor,
    K_source: torch.Tensor,
    source_from_target: torch.Tensor,
    *,
    padding: str = "zeros",
    source_mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Resample `source` (B, 3, H, W) into the target view: target depth (B, 1, H, W), intrinsics
    (B, 3, 3), pose (B, 4, 4); padding: grid_sample's ("border" for temporal warps, as the
    recipe). Returns (warped (B, 3, H, W), valid (B, 1, H, W) bool): valid where the point lands
    inside the source image, in front of it and, with source_mask (B, 1, H, W), on a pixel the
    source's own mask keeps (sampled nearest, as the recipe warps the neighbour's mask)."""
    B, _, H, W = depth.shape
    pts = backproject(depth, torch.linalg.inv(K_target))
    uv, z = project(pts, K_source, source_from_target)
    Hs, Ws = source.shape[-2:]
    grid = pixels_to_grid(uv.reshape(B, 2, H, W).permute(0, 2, 3, 1), Hs, Ws)  # (B, H, W, 2)
    warped = F.grid_sample(source, grid, mode="bilinear", padding_mode=padding, align_corners=True)
    inside = (
        (uv[:, 0] >= 0)
        & (uv[:, 0] <= Ws - 1)
        & (uv[:, 1] >= 0)
        & (uv[:, 1] <= Hs - 1)
        & (z[:, 0] > 1e-3)
    )
    inside = inside.view(B, 1, H, W)
    if source_mask is not None:
        kept = F.grid_sample(
            source_mask.float(), grid, mode="nearest", padding_mode="zeros", align_corners=True
        )
        inside = inside & (kept > 0.5)
    return warped, inside


def temporal_loss(
    target: torch.Tensor,
    warped: list[torch.Tensor],
    sources: list[torch.Tensor],
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-pixel minimum reprojection over the warped sources (t-1, t+1), auto-masked, as the
    recipe (Monodepth2): the minimum is taken over the warped and the unwarped sources, so a
    pixel that an unwarped source explains best (a static scene, an object moving with the
    camera) adds its identity error and no gradient; masked pixels (mask False) add 0; the mean
    is over all pixels. (Ties are broken by a fixed 1e-5 ramp, not random noise.)"""
    reproj = torch.cat([photometric_error(w, target) for w in warped], 1)
    if mask is not None:
        reproj = reproj * mask
    identity = torch.cat([photometric_error(s, target) for s in sources], 1)
    identity = identity + 1e-5 * torch.linspace(
        0, 1, identity.shape[1], device=identity.device
    ).view(1, -1, 1, 1)
    return torch.cat([identity, reproj], 1).min(1)[0].mean()


def spatial_loss(
    target: torch.Tensor,
    warped: torch.Tensor,
    valid: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    norm: str = "all",
) -> torch.Tensor:
    """Photometric error into a ring neighbour where the warp is valid (and unmasked), (B, 3, H,
    W) images, (B, 1, H, W) bool valid and mask. norm "all" (the recipe): the mean over all
    pixels, so only the overlap contributes, a smaller overlap weighs less, and a depth that
    moves points out of the overlap lowers the loss for free (a minimum at "nothing overlaps").
    norm "valid": the mean over the valid pixels of each image, averaged over the images that
    have any (no such minimum; about 1 / overlap fraction heavier at the same weight)."""
    keep = (valid if mask is None else valid & mask).float()
    err = photometric_error(warped, target)
    if norm == "all":
        return (err * keep).mean()
    if norm == "valid":
        return image_mean(err, keep)
    raise ValueError(f"spatial norm must be 'all' or 'valid', got '{norm}'")


def smoothness_loss(disp: torch.Tensor, image: torch.Tensor, scale: int = 0) -> torch.Tensor:
    """Edge-aware smoothness of the mean-normalised disparity, weighted 1e-3 / 2^scale."""
    d = disp / disp.mean((2, 3), keepdim=True).clamp_min(1e-7)
    dx, dy = (d[..., :, 1:] - d[..., :, :-1]).abs(), (d[..., 1:, :] - d[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return 1e-3 / 2**scale * ((dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean())


def sample_depth(depth: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """`depth` (B, 1, H, W) sampled bilinearly at uv (B, P, 2, pixels of this resolution): (B,
    P)."""
    B, _, H, W = depth.shape
    grid = pixels_to_grid(uv, H, W)[:, None]  # (B, 1, P, 2)
    return F.grid_sample(depth, grid, mode="bilinear", align_corners=True)[:, 0, 0]


def sparse_depth_loss(
    depth: torch.Tensor, uv: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """L1 in metres between `depth` (B, 1, H, W) sampled bilinearly at uv (B, P, 2, pixels of this
    resolution) and the pseudo depths target (B, P): the (weighted) mean of each image, averaged
    over the images that have points, as the recipe. weight (B, P): 0 drops a point (padding),
    1/sigma weights by confidence."""
    pred = sample_depth(depth, uv)
    return image_mean((pred - target).abs(), torch.ones_like(target) if weight is None else weight)


def shape_depth_loss(
    depth: torch.Tensor, uv: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """The pseudo depths' shape without their scale: the L1 of log(pred / target) after each
    image's weighted mean of it is taken out, the weighted mean of each image, averaged over the
    images that have points. Shapes as sparse_depth_loss. Scaling an image's depths leaves it
    unchanged, so it holds the structure (which points are nearer than which, by how much) and
    leaves the scale to the other terms; relative, so a near point weighs as much as a far one."""
    w = torch.ones_like(target) if weight is None else weight
    log_ratio = torch.log(sample_depth(depth, uv).clamp_min(1e-3)) - torch.log(
        target.clamp_min(1e-3)
    )
    offset = (log_ratio * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp_min(1e-12)
    return image_mean((log_ratio - offset).abs(), w)


def image_mean(err: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """The weighted mean of each image's errors err (B, ...), weight of the same shape (0 =
    not counted), averaged over the images with any weight; a zero that keeps the graph when
    none has."""
    err, weight = err.flatten(1), weight.flatten(1)
    count = weight.sum(1)
    has = count > 0
    return ((err * weight).sum(1)[has] / count[has]).mean() if has.any() else (err * 0).sum()


def track_loss(
    uv: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    source_from_target: torch.Tensor,
    uv_source: torch.Tensor,
    weight: torch.Tensor,
    *,
    width: int,
) -> torch.Tensor:
    """Pose supervision by the pseudo tracks: the points uv (B, P, 2) at their pseudo depth
    (B, P, metres) moved by the predicted source_from_target (B, 4, 4) and projected with K
    (B, 3, 3) should land where their track is seen in the source image, uv_source (B, P, 2).
    The L1 pixel distance in units of the image width, the weighted mean of each image
    (weight (B, P), 0 = no correspondence), averaged over the images that have any. Smooth in
    the pose with one wide basin, where the photometric loss has a narrow one on a plateau;
    metric through the pseudo depths; only the pose gets a gradient."""
    rays = torch.linalg.inv(K) @ torch.cat([uv, torch.ones_like(uv[..., :1])], -1).transpose(1, 2)
    moved, z = project(rays * depth[:, None], K, source_from_target)
    err = (moved.transpose(1, 2) - uv_source).abs().sum(-1) / width
    return image_mean(err, weight * (z[:, 0] > 1e-3))


def scale_ratio(
    depth: torch.Tensor, uv: torch.Tensor, target: torch.Tensor, weight: torch.Tensor
) -> torch.Tensor:
    """Median predicted / pseudo depth over the points with weight > 0 (NaN without any): how far
    the network's scale is from the metric one of the pseudo depths. Shapes as sparse_depth_loss."""
    pred = sample_depth(depth, uv)
    keep = (weight > 0) & (target > 0)
    return (pred[keep] / target[keep]).median() if keep.any() else depth.new_tensor(float("nan"))


def translation_ratio(poses: torch.Tensor, travel: torch.Tensor) -> torch.Tensor:
    """Median predicted / true camera travel (NaN without a known travel): the pose network's
    scale. poses (*, 4, 4) source_from_target; travel (*) metres, NaN = unknown."""
    known = torch.isfinite(travel) & (travel > 1e-3)
    if not known.any():
        return poses.new_tensor(float("nan"))
    return (torch.linalg.vector_norm(poses[..., :3, 3], dim=-1)[known] / travel[known]).median()


def velocity_loss(poses: torch.Tensor, travel: torch.Tensor) -> torch.Tensor:
    """PackNet-SfM's velocity supervision: |(|t_pred|) - travel| in metres, mean over the cameras
    with a known travel. poses (*, 4, 4) source_from_target; travel (*) metres, NaN = unknown."""
    known = torch.isfinite(travel)
    if not known.any():
        return poses.new_zeros(())
    speed = torch.linalg.vector_norm(poses[..., :3, 3], dim=-1)
    return (speed[known] - travel[known]).abs().mean()
