"""SIFT keypoints and descriptors of one image, restricted to a mask, at a working resolution.

Backends: OpenCV's SIFT (default) and pycolmap's SIFT. Keypoints are always returned in the
original image's pixels with OpenCV's convention ((0, 0) is the centre of the top-left pixel):
COLMAP's keypoints are +0.5 from that and are converted here, at the boundary.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from .config import SiftConfig
from .geometry import nearest_pixel


@dataclass(frozen=True, eq=False)
class Features:
    uv: np.ndarray  # (N, 2) float32, original image pixels, OpenCV convention
    scale: np.ndarray  # (N,) float32, keypoint size in original pixels (sigma-like)
    orientation: np.ndarray  # (N,) float32, degrees
    descriptors: np.ndarray  # (N, 128) float32, unit L2 norm

    def __len__(self) -> int:
        return len(self.uv)


def decode_reduction(scale: float) -> int:
    """The largest JPEG decode reduction (1, 2, 4, 8) that stays at or above the working scale."""
    return max(r for r in (1, 2, 4, 8) if 1.0 / r >= scale - 1e-9)


def detect(
    gray: np.ndarray,
    mask: np.ndarray | None,
    cfg: SiftConfig,
    *,
    full_size: tuple[int, int] | None = None,
) -> Features:
    """SIFT where mask (H, W, bool, full resolution) is True (None = everywhere).

    gray: (h, w) uint8, the image at full resolution or already reduced at decoding (then give
    full_size = (W, H) of the original). Keypoints come back in original pixels.
    """
    w, h = full_size or (gray.shape[1], gray.shape[0])
    size = (max(1, round(w * cfg.scale)), max(1, round(h * cfg.scale)))
    if size != (gray.shape[1], gray.shape[0]):
        work = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
        work_mask = (
            None
            if mask is None
            else cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(
                bool
            )
        )
    else:
        work, work_mask = gray, mask
    sx, sy = size[0] / w, size[1] / h
    uv, size_px, ori, desc = _detect_crops(work, work_mask, cfg)
    # Back to the original image, pixel-centre convention: u = (u_w + 0.5) / sx - 0.5.
    uv = np.stack([(uv[:, 0] + 0.5) / sx - 0.5, (uv[:, 1] + 0.5) / sy - 0.5], 1) if len(uv) else uv
    norm = np.linalg.norm(desc, axis=1, keepdims=True)
    desc = desc / np.maximum(norm, 1e-12)
    return Features(
        uv.astype(np.float32).reshape(-1, 2),
        (size_px / np.sqrt(sx * sy)).astype(np.float32),
        ori.astype(np.float32),
        desc.astype(np.float32).reshape(-1, 128),
    )


CROP_ALIGN = 64  # working px: crop origins on the sampling grid of every octave up to 2^6
CROP_MARGIN = 64  # working px around the mask: blur, border and descriptor support


def mask_crops(
    mask: np.ndarray, *, margin: int = CROP_MARGIN, align: int = CROP_ALIGN, max_cover: float = 0.8
) -> list[tuple[slice, slice]]:
    """Boxes (rows, cols) that cover `mask` (H, W, bool), one per connected part of the mask
    dilated by `margin`, with origins on a multiple of `align`; the whole image when they would
    cover more than `max_cover` of it.

    OpenCV's SIFT builds its whole pyramid however little of the mask is set (one DDAD image,
    1 thread: 1.52 s full, 1.15 s masked to two thirds, 0.39 s for a third as a crop). On an
    aligned crop the octaves sample the same pixels as on the full image, so keypoints and
    descriptors away from the crop border are the same; only octaves coarser than the crop
    allows (blobs of ~100 px and more) are lost (tests/test_features.py).
    """
    H, W = mask.shape
    full = [(slice(0, H), slice(0, W))]
    if not mask.any():
        return []
    k = 2 * margin + 1
    grown = cv2.dilate(mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_RECT, (k, k)))
    _, _, stats, _ = cv2.connectedComponentsWithStats(grown)
    boxes = []
    for x, y, bw, bh, _ in stats[1:]:
        x0, y0 = (x // align) * align, (y // align) * align
        boxes.append((slice(y0, min(H, y + bh)), slice(x0, min(W, x + bw))))
    area = sum((b[0].stop - b[0].start) * (b[1].stop - b[1].start) for b in boxes)
    return full if area > max_cover * H * W else boxes


def _detect_crops(img: np.ndarray, mask: np.ndarray | None, cfg: SiftConfig):
    """SIFT over the mask's crops (or the whole image); each masked pixel belongs to one crop."""
    backend = _opencv if cfg.backend == "opencv" else _colmap
    # A keypoint cap per crop is not the cap over the image: caps run on the whole image.
    if mask is None or not cfg.crops or cfg.max_features:
        return backend(img, mask, cfg)
    taken = np.zeros_like(mask)
    parts = []
    for rows, cols in mask_crops(mask):
        sub = mask[rows, cols] & ~taken[rows, cols]
        if not sub.any():
            continue
        uv, size, ori, desc = backend(np.ascontiguousarray(img[rows, cols]), sub, cfg)
        parts.append((uv + np.array([cols.start, rows.start], np.float32), size, ori, desc))
        taken[rows, cols] |= mask[rows, cols]
    if not parts:
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 128))
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(4))


def _opencv(img, mask, cfg: SiftConfig):
    sift = cv2.SIFT_create(
        nfeatures=cfg.max_features,
        contrastThreshold=cfg.contrast_threshold,
        edgeThreshold=cfg.edge_threshold,
        sigma=cfg.sigma,
        enable_precise_upscale=cfg.precise_upscale,
    )
    kps, desc = sift.detectAndCompute(img, None if mask is None else mask.astype(np.uint8) * 255)
    if desc is None or not kps:
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 128))
    if cfg.root:  # Hellinger: L1-normalise, then the square root (unit L2 norm by construction)
        desc = np.sqrt(desc / np.maximum(desc.sum(1, keepdims=True), 1e-12))
    uv = cv2.KeyPoint_convert(kps)  # (N, 2) without a Python loop over the keypoints
    # OpenCV exposes size and angle only per KeyPoint object: ~1 us each, <1% of detection.
    size = np.array([k.size for k in kps], dtype=np.float32)
    ori = np.array([k.angle for k in kps], dtype=np.float32)
    return uv, size, ori, desc


def _colmap(img, mask, cfg: SiftConfig):
    import pycolmap

    opts = pycolmap.FeatureExtractionOptions()
    opts.use_gpu = False
    opts.num_threads = 1
    opts.sift.peak_threshold = cfg.contrast_threshold / 3  # OpenCV divides by the 3 layers
    opts.sift.edge_threshold = cfg.edge_threshold
    opts.sift.max_num_features = cfg.max_features or 1_000_000
    opts.max_image_size = max(img.shape) * 2
    level = pycolmap.logging.minloglevel  # glog's INFO line per image would drown the progress bar
    try:
        pycolmap.logging.minloglevel = max(level, pycolmap.logging.WARNING.value)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            sift = pycolmap.Sift(options=opts, device=pycolmap.Device.cpu)
    finally:
        pycolmap.logging.minloglevel = level
    kp, desc = sift.extract(np.ascontiguousarray(img))
    uv = kp[:, :2] - 0.5  # COLMAP: (0.5, 0.5) is the centre of the top-left pixel
    if mask is not None and len(uv):
        keep = mask[nearest_pixel(uv, mask.shape)]
        kp, desc, uv = kp[keep], desc[keep], uv[keep]
    return uv, kp[:, 2], np.degrees(kp[:, 3]), desc
