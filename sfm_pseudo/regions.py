"""Where two neighbouring cameras can see the same points: the region masks for matching.

Two rules:
- `paper`: SurroundDepth's fixed split, the left fraction of camera i and the right fraction
  of camera i+1 (for a ring that runs right-to-left, as DDAD's 01 -> 05 does).
- `overlap` (default): derived from the calibration. Camera j's viewing frustum between
  `near` and `far` metres is sampled, projected into camera i and filled (convex hull), then
  dilated by `margin` pixels; likewise the other way round. It works for any ring direction,
  layout and focal length without tuning.
"""

from __future__ import annotations

import cv2
import numpy as np

from . import geometry as geo
from .camera_models import Lens
from .config import RegionConfig


def pair_regions(
    K_i: np.ndarray,
    size_i: tuple[int, int],
    K_j: np.ndarray,
    size_j: tuple[int, int],
    cam_j_from_cam_i: np.ndarray,
    cfg: RegionConfig,
    lenses: tuple[Lens, Lens] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Masks (H_i, W_i) and (H_j, W_j), bool, of the parts of images i and j to match (in raw
    pixels: through the cameras' `lenses` when they have any)."""
    if cfg.rule == "full":
        return np.ones(size_i[::-1], bool), np.ones(size_j[::-1], bool)
    if cfg.rule == "paper":
        mi, mj = np.zeros(size_i[::-1], bool), np.zeros(size_j[::-1], bool)
        mi[:, : int(round(cfg.fraction * size_i[0]))] = True
        mj[:, size_j[0] - int(round(cfg.fraction * size_j[0])) :] = True
        return mi, mj
    if lenses is not None and not all(lens.is_pinhole for lens in lenses):
        i_from_j = geo.invert_pose(cam_j_from_cam_i)
        return (
            lens_frustum_projection(lenses[1], lenses[0], i_from_j, cfg),
            lens_frustum_projection(lenses[0], lenses[1], cam_j_from_cam_i, cfg),
        )
    mi = frustum_projection(K_j, size_j, K_i, size_i, geo.invert_pose(cam_j_from_cam_i), cfg)
    mj = frustum_projection(K_i, size_i, K_j, size_j, cam_j_from_cam_i, cfg)
    return mi, mj


def frustum_projection(
    K_src: np.ndarray,
    size_src: tuple[int, int],
    K_dst: np.ndarray,
    size_dst: tuple[int, int],
    dst_from_src: np.ndarray,
    cfg: RegionConfig,
    samples: int = 24,
) -> np.ndarray:
    """Mask (H_dst, W_dst) of where camera src's frustum [near, far] appears in camera dst."""
    w, h = size_src
    t = np.linspace(0, 1, samples)
    border = np.concatenate(
        [
            np.c_[t * (w - 1), np.zeros_like(t)],
            np.c_[t * (w - 1), np.full_like(t, h - 1)],
            np.c_[np.zeros_like(t), t * (h - 1)],
            np.c_[np.full_like(t, w - 1), t * (h - 1)],
        ]
    )
    depths = np.geomspace(cfg.near, cfg.far, samples)
    X = geo.backproject(K_src, np.repeat(border, len(depths), 0), np.tile(depths, len(border)))
    X_dst = geo.transform_points(dst_from_src, X)
    W, H = size_dst
    mask = np.zeros((H, W), np.uint8)
    front = X_dst[:, 2] > 1e-3
    if front.sum() < 3:
        return mask.astype(bool)
    uv, _ = geo.project(K_dst, X_dst[front])
    return _filled_hull(uv, (W, H), cfg.margin)


def lens_frustum_projection(
    src: Lens, dst: Lens, dst_from_src: np.ndarray, cfg: RegionConfig, samples: int = 24
) -> np.ndarray:
    """frustum_projection through lenses: the rays of src's image border (and its centre lines,
    which a fisheye's periphery bends) between near and far metres along each ray, projected
    through dst's lens, filled and dilated. Only the points dst's lens sees count."""
    w, h = src.width, src.height
    t = np.linspace(0, 1, samples)
    lines = [np.c_[t * (w - 1), np.full_like(t, y)] for y in (0, (h - 1) / 2, h - 1)] + [
        np.c_[np.full_like(t, x), t * (h - 1)] for x in (0, (w - 1) / 2, w - 1)
    ]
    rays = src.unproject(np.concatenate(lines))
    ranges = np.geomspace(cfg.near, cfg.far, samples)
    X = geo.transform_points(dst_from_src, (rays[:, None] * ranges[None, :, None]).reshape(-1, 3))
    uv, seen = dst.project(X)
    mask = np.zeros((dst.height, dst.width), bool)
    if seen.sum() < 3:
        return mask
    return _filled_hull(uv[seen], (dst.width, dst.height), cfg.margin)


def _filled_hull(uv: np.ndarray, size: tuple[int, int], margin: float) -> np.ndarray:
    """Mask (H, W) of the convex hull of the pixels uv (M, 2), dilated by margin x W."""
    W, H = size
    mask = np.zeros((H, W), np.uint8)
    lim = 4.0 * max(W, H)  # far-off projections only need to pull the hull past the border
    uv = np.clip(uv, -lim, lim)
    # Dilating a convex polygon by a disc = the hull of its vertices shifted around the disc;
    # exact up to the 32-gon, and far cheaper than a morphological dilation of the mask.
    r = margin * W
    ring = r * np.stack(
        [
            np.cos(np.linspace(0, 2 * np.pi, 32, endpoint=False)),
            np.sin(np.linspace(0, 2 * np.pi, 32, endpoint=False)),
        ],
        1,
    )
    hull = cv2.convexHull(uv.astype(np.float32))[:, 0]
    grown = (hull[:, None] + ring[None]).reshape(-1, 2) if r > 0 else hull
    cv2.fillConvexPoly(mask, cv2.convexHull(np.round(grown).astype(np.int32)), 1)
    return mask.astype(bool)
