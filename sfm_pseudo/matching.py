"""Descriptor matching (mutual nearest neighbours with Lowe's ratio test) and the epipolar filter.

Brute force is exact and, as blocks of torch matrix products with one pass serving both
directions, fast up to tens of thousands of descriptors; FLANN (OpenCV's kd-trees, approximate)
takes over above `flann_above` candidate pairs. Both return plain arrays, never DMatch lists.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from . import geometry as geo


@dataclass(frozen=True)
class MatchConfig:
    ratio: float = 0.75  # Lowe's ratio: nearest / second nearest distance
    mutual: bool = True
    matcher: str = "auto"  # auto | brute | flann
    flann_above: int = 400_000_000  # auto: FLANN when n_a * n_b exceeds this (20k x 20k)
    gamma: float = 1.0  # epipolar threshold, pixels at the working resolution, in both images

    def __post_init__(self):
        if self.matcher not in ("auto", "brute", "flann"):
            raise ValueError(f"unknown matcher '{self.matcher}' (auto, brute or flann)")
        if not 0 < self.ratio <= 1:
            raise ValueError("ratio must be in (0, 1]")
        if self.gamma <= 0:
            raise ValueError("gamma must be positive")

    def to_dict(self) -> dict:
        return asdict(self)


def two_nearest(query: np.ndarray, train: np.ndarray, *, method: str = "brute",
                block: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """Indices (Q, 2) and Euclidean distances (Q, 2) of the two nearest train descriptors."""
    if method == "flann":
        return _flann_two_nearest(query, train)
    return _brute_two_nearest(query, train, block=block)[0]


def _flann_two_nearest(query, train):
    if len(train) < 2 or len(query) == 0:
        return np.zeros((len(query), 2), np.int64), np.full((len(query), 2), np.inf, np.float32)
    index = cv2.flann_Index(np.ascontiguousarray(train, np.float32), {"algorithm": 1, "trees": 4})
    idx, d2 = index.knnSearch(np.ascontiguousarray(query, np.float32), 2, params={"checks": 64})
    return idx.astype(np.int64), np.sqrt(np.maximum(d2, 0)).astype(np.float32)


def _brute_two_nearest(a: np.ndarray, b: np.ndarray, *, block: int = 2048):
    """Exact two nearest neighbours in both directions: ((idx_ab, d_ab), (idx_ba, d_ba))."""
    return nearest_two(a, b, block=block), nearest_two(b, a, block=block)


def nearest_two(query: np.ndarray, train: np.ndarray, *, block: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Exact two nearest train descriptors of each query, for unit-norm descriptors.

    For unit vectors |x - y|^2 = 2 - 2 x.y, so the nearest neighbours are the largest dot
    products: one torch matrix product per block of queries (multi-threaded BLAS, float32) with
    a contiguous top-2. Memory is one block x the train set. Returns indices (Q, 2) and
    Euclidean distances (Q, 2).
    """
    import torch

    if len(train) < 2 or len(query) == 0:
        return np.zeros((len(query), 2), np.int64), np.full((len(query), 2), np.inf, np.float32)
    q_all = torch.from_numpy(np.ascontiguousarray(query, np.float32))
    t_all = torch.from_numpy(np.ascontiguousarray(train, np.float32))
    idx, dist = [], []
    for s in range(0, len(q_all), block):
        sim, i = torch.topk(q_all[s:s + block] @ t_all.T, 2, dim=1)
        idx.append(i)
        dist.append((2.0 - 2.0 * sim).clamp_min_(0).sqrt_())
    return torch.cat(idx).numpy(), torch.cat(dist).numpy()


def match_queries(desc_a: np.ndarray, desc_b: np.ndarray, queries: np.ndarray, cfg: MatchConfig
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Ratio-test matches of a subset of a (indices `queries`) against all of b, with the mutual
    check against all of a: the same answer as full matching for those keypoints, at a
    fraction of the cost. Returns matches (M, 2) into a and b, and the ratio (M,)."""
    nn_ab, d_ab = nearest_two(desc_a[queries], desc_b)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = d_ab[:, 0] / d_ab[:, 1]
    keep = ratio < cfg.ratio
    if cfg.mutual and keep.any():
        cand = np.flatnonzero(keep)
        nn_ba, d_ba = nearest_two(desc_b[nn_ab[cand, 0]], desc_a)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio_ba = d_ba[:, 0] / d_ba[:, 1]
        ok = (nn_ba[:, 0] == queries[cand]) & (ratio_ba < cfg.ratio)
        keep[cand[~ok]] = False
        ratio[cand] = np.maximum(ratio[cand], ratio_ba)
    sel = np.flatnonzero(keep)
    return np.stack([queries[sel], nn_ab[sel, 0]], 1), ratio[sel].astype(np.float32)


def match_descriptors(desc_a: np.ndarray, desc_b: np.ndarray, cfg: MatchConfig,
                      uv_a: np.ndarray | None = None, uv_b: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mutual ratio-test matches: indices (M, 2) into a and b, and the ratio (M,) (worse direction).

    uv_a, uv_b (optional): keypoint locations; SIFT repeats a keypoint at the same location
    for each dominant orientation, and such duplicates are collapsed so that a location is
    matched at most once (the best ratio wins).
    """
    method = cfg.matcher
    if method == "auto":
        method = "flann" if len(desc_a) * len(desc_b) > cfg.flann_above else "brute"
    if method == "brute":
        (nn_ab, d_ab), (nn_ba, d_ba) = _brute_two_nearest(desc_a, desc_b)
    else:
        nn_ab, d_ab = _flann_two_nearest(desc_a, desc_b)
        nn_ba, d_ba = _flann_two_nearest(desc_b, desc_a) if cfg.mutual else (None, None)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio_ab = d_ab[:, 0] / d_ab[:, 1]
    keep = ratio_ab < cfg.ratio
    ratio = ratio_ab
    if cfg.mutual and len(desc_a) and len(desc_b):
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio_ba = d_ba[:, 0] / d_ba[:, 1]
        back = nn_ba[nn_ab[:, 0], 0]
        keep &= back == np.arange(len(desc_a))
        keep &= ratio_ba[nn_ab[:, 0]] < cfg.ratio
        ratio = np.maximum(ratio_ab, ratio_ba[nn_ab[:, 0]])
    ia = np.flatnonzero(keep)
    matches = np.stack([ia, nn_ab[ia, 0]], 1)
    ratio = ratio[ia].astype(np.float32)
    if uv_a is not None and uv_b is not None and len(matches):
        matches, ratio = _collapse_duplicates(matches, ratio, uv_a, uv_b)
    return matches, ratio


def _collapse_duplicates(matches, ratio, uv_a, uv_b, tol: float = 0.01):
    """Keep one match per keypoint location in each image, the one with the best ratio."""
    order = np.argsort(ratio, kind="stable")
    matches, ratio = matches[order], ratio[order]
    loc_a = np.unique(np.round(uv_a[matches[:, 0]] / tol), axis=0, return_inverse=True)[1].ravel()
    loc_b = np.unique(np.round(uv_b[matches[:, 1]] / tol), axis=0, return_inverse=True)[1].ravel()
    first_a = np.zeros(len(matches), bool)
    first_a[np.unique(loc_a, return_index=True)[1]] = True
    first_b = np.zeros(len(matches), bool)
    first_b[np.unique(loc_b, return_index=True)[1]] = True
    keep = first_a & first_b
    out = np.sort(np.flatnonzero(keep))
    return matches[out], ratio[out]


def epipolar_filter(K_i: np.ndarray, K_j: np.ndarray, cam_j_from_cam_i: np.ndarray, uv_i: np.ndarray,
                    uv_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """F from the calibration and the epipolar distances (M, 2) [in image j, in image i], px."""
    F = geo.fundamental_matrix(K_i, K_j, cam_j_from_cam_i)
    d_j, d_i = geo.epipolar_distances(F, uv_i, uv_j)
    return F, np.stack([d_j, d_i], 1).astype(np.float32)
