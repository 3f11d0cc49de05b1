"""Descriptor matching (mutual nearest neighbours with Lowe's ratio test) and the epipolar filter.

Guided matching (default when the calibration is known) compares each keypoint only with the
keypoints of the other image that lie within `guided_band` px of its epipolar line, in both
images: the matrix products shrink to the band (spatial matching of a DDAD sample: 6.6 s ->
0.57 s on one thread, benchmarks/bench_extract.py shows the stage split), and the ratio
test weighs a match against the other candidates on its epipolar line, not against look-alikes
anywhere in the image (repeated windows, lane marks), so it keeps more true matches. Matches
beyond the band would fail any epipolar threshold a later stage applies, as long as that
threshold stays below the band. It trusts the calibration to within the band: to re-fit a
calibration from the matches alone (`calibrate`, with errors beyond the band), match unguided, since
guided candidates lean toward the epipolar lines of the calibration in doubt.

Without a calibration (or `guided_band` 0): brute force is exact and, as blocks of torch matrix
products with one pass serving both directions, fast up to tens of thousands of descriptors;
FLANN (OpenCV's kd-trees, approximate) takes over above `flann_above` candidate pairs. All
return plain arrays, never DMatch lists.
"""

from __future__ import annotations

import cv2
import numpy as np

from . import geometry as geo
from .config import MatchConfig


def two_nearest(
    query: np.ndarray, train: np.ndarray, *, method: str = "brute", block: int = 4096
) -> tuple[np.ndarray, np.ndarray]:
    """Indices (Q, 2) and Euclidean distances (Q, 2) of the two nearest train descriptors."""
    if method == "flann":
        return _flann_two_nearest(query, train)
    return _exact_both_ways(query, train, block=block)[0]


def _flann_two_nearest(query, train):
    if len(train) < 2 or len(query) == 0:
        return np.zeros((len(query), 2), np.int64), np.full((len(query), 2), np.inf, np.float32)
    index = cv2.flann_Index(np.ascontiguousarray(train, np.float32), {"algorithm": 1, "trees": 4})
    idx, d2 = index.knnSearch(np.ascontiguousarray(query, np.float32), 2, params={"checks": 64})
    return idx.astype(np.int64), np.sqrt(np.maximum(d2, 0)).astype(np.float32)


def _exact_both_ways(a: np.ndarray, b: np.ndarray, *, block: int = 2048):
    """Exact two nearest neighbours in both directions: ((idx_ab, d_ab), (idx_ba, d_ba))."""
    return exact_two_nearest(a, b, block=block), exact_two_nearest(b, a, block=block)


def exact_two_nearest(
    query: np.ndarray, train: np.ndarray, *, block: int = 2048
) -> tuple[np.ndarray, np.ndarray]:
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
        sim, i = torch.topk(q_all[s : s + block] @ t_all.T, 2, dim=1)
        idx.append(i)
        dist.append((2.0 - 2.0 * sim).clamp_min_(0).sqrt_())
    return torch.cat(idx).numpy(), torch.cat(dist).numpy()


def guided_two_nearest(
    desc_q: np.ndarray,
    uv_q: np.ndarray,
    desc_t: np.ndarray,
    uv_t: np.ndarray,
    F: np.ndarray,
    band: float,
    *,
    block: int = 128,
    reverse: bool = True,
):
    """Two nearest neighbours under the epipolar constraint, for unit-norm descriptors.

    A (query, train) pair is a candidate when each keypoint lies within `band` px of the
    other's epipolar line. desc_q (Q, D), uv_q (Q, 2), desc_t (T, D), uv_t (T, 2); F (3, 3)
    with x_t^T F x_q = 0. Returns ((idx (Q, 2), dist (Q, 2)), reverse), reverse being
    (idx (T, 2), dist (T, 2)) over the queries, or None; a missing neighbour has index -1 and
    distance inf.

    Every epipolar line of the query image passes through its epipole, so a line is one angle
    there (mod pi). A query at distance r from the epipole is within `band` of the lines whose
    angle is within asin(band / r) of its own: with both sets sorted by angle, each `block` of
    consecutive queries meets one contiguous window of train keypoints, and only those pairs
    are compared (and then checked exactly in both images).
    """
    import torch

    q_desc = torch.from_numpy(np.ascontiguousarray(desc_q, np.float32))
    t_desc = torch.from_numpy(np.ascontiguousarray(desc_t, np.float32))
    hq, ht = geo.homogeneous(uv_q), geo.homogeneous(uv_t)
    F = np.asarray(F, np.float64)
    lines = hq @ F.T  # (Q, 3): each query's epipolar line in the train image
    norm_t = np.hypot(lines[:, 0], lines[:, 1])
    back = ht @ F  # (T, 3): each train keypoint's line in the query image
    norm_q = np.hypot(back[:, 0], back[:, 1])
    angle_q, half, angle_t = _pencil_angles(F, hq[:, :2], back, band)
    # Unit lines: |l . x_t| is the distance in the train image, that times norm_t / norm_q the
    # one in the query image; float32 is exact to ~1e-4 px on images of a few thousand px.
    # F = 0 (no baseline): no line, nothing matches
    with np.errstate(divide="ignore", invalid="ignore"):
        unit = torch.from_numpy(
            np.nan_to_num(lines / norm_t[:, None], nan=0.0, posinf=0.0, neginf=0.0).astype(
                np.float32
            )
        )
    ht32 = torch.from_numpy(ht.astype(np.float32))
    band_q = torch.from_numpy((band * norm_q).astype(np.float32))
    norm_t = torch.from_numpy(norm_t.astype(np.float32))
    best_q = _Top2(len(hq))
    best_t = _Top2(len(ht)) if reverse else None
    for rows, cols in _windows(angle_q, half, angle_t, block):
        rows, cols = torch.from_numpy(rows), torch.from_numpy(cols)
        dist_t = (unit[rows] @ ht32[cols].T).abs_()  # (q, c) distance in the train image
        outside = (dist_t > band) | (dist_t * norm_t[rows, None] > band_q[None, cols])
        sim = (q_desc[rows] @ t_desc[cols].T).masked_fill_(outside, -_NONE)
        best_q.update(rows, cols, sim, first=True)  # each query is in one block
        if best_t is not None:
            best_t.update(cols, rows, sim.T.contiguous())
    return best_q.result(), (best_t.result() if best_t is not None else None)


def _pencil_angles(F: np.ndarray, uv_q: np.ndarray, lines_q: np.ndarray, band: float):
    """Angles (mod pi) at the query image's epipole of the queries (Q,) and of the train
    keypoints' lines (T,), and each query's half window asin(band / r) (Q,), radians."""
    e = np.linalg.svd(F)[2][-1]  # F e = 0
    scale = np.hypot(e[0], e[1])
    # An epipole at infinity (baseline parallel to the image): a point far along its direction.
    e_xy = e[:2] / e[2] if abs(e[2]) > 1e-9 * scale else e[:2] / scale * 1e9
    d = uv_q - e_xy
    angle_q = np.mod(np.arctan2(d[:, 1], d[:, 0]), np.pi)
    half = np.arcsin(np.minimum(1.0, band / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12))) + 1e-6
    angle_t = np.mod(np.arctan2(-lines_q[:, 0], lines_q[:, 1]), np.pi)  # direction (l2, -l1)
    return angle_q, half, angle_t


def _windows(angle_q: np.ndarray, half: np.ndarray, angle_t: np.ndarray, block: int):
    """(query indices, train indices) per block of queries consecutive in angle."""
    order_t = np.argsort(angle_t, kind="stable")
    sorted_t = angle_t[order_t]
    # unrolled for wrap-around
    tripled = np.concatenate([sorted_t - np.pi, sorted_t, sorted_t + np.pi])
    everything = np.arange(len(angle_t))
    # Queries close to the epipole have wide windows: kept apart so as not to widen the others'.
    wide = half > 0.05
    for group in (np.flatnonzero(~wide), np.flatnonzero(wide)):
        group = group[np.argsort(angle_q[group], kind="stable")]
        for s in range(0, len(group), block):
            rows = group[s : s + block]
            lo, hi = np.min(angle_q[rows] - half[rows]), np.max(angle_q[rows] + half[rows])
            if hi - lo >= np.pi:
                cols = everything
            else:
                i0, i1 = np.searchsorted(tripled, lo, "left"), np.searchsorted(tripled, hi, "right")
                cols = order_t[np.arange(i0, i1) % len(order_t)] if i1 > i0 else everything[:0]
            if len(cols):
                yield rows, cols


_NONE = 4.0  # a similarity below any pair of unit vectors (>= -1): "no candidate"


class _Top2:
    """Running two largest similarities per item over blocks of candidates."""

    def __init__(self, n: int):
        import torch

        self.sim = torch.full((n, 2), -_NONE, dtype=torch.float32)
        self.idx = torch.full((n, 2), -1, dtype=torch.int64)

    def update(self, items, cands, sim, *, first: bool = False):
        """Merge the candidates (columns of sim) of these items; first: the items have none yet."""
        import torch

        k = min(2, sim.shape[1])
        v, i = torch.topk(sim, k, dim=1)
        if first:
            self.sim[items, :k] = v
            self.idx[items, :k] = cands[i]
            return
        all_v = torch.cat([self.sim[items], v], 1)
        all_i = torch.cat([self.idx[items], cands[i]], 1)
        v, j = torch.topk(all_v, 2, dim=1)
        self.sim[items] = v
        self.idx[items] = torch.gather(all_i, 1, j)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        missing = self.sim <= -_NONE
        dist = (2.0 - 2.0 * self.sim).clamp_min(0).sqrt()
        dist[missing] = float("inf")
        idx = self.idx.clone()
        idx[missing] = -1
        return idx.numpy(), dist.numpy()


def _is_guided(F, band: float, uv_a, uv_b) -> bool:
    if F is None or band <= 0:
        return False
    if uv_a is None or uv_b is None:
        raise ValueError("guided matching needs the keypoint locations uv_a and uv_b")
    return True


def _ratio(dist: np.ndarray) -> np.ndarray:
    """Nearest / second nearest distance; 1 (rejected) when there is no second candidate."""
    with np.errstate(divide="ignore", invalid="ignore"):
        r = dist[:, 0] / dist[:, 1]
    return np.where(np.isfinite(dist[:, 1]) & np.isfinite(r), r, 1.0)


def match_queries(
    desc_a: np.ndarray,
    desc_b: np.ndarray,
    queries: np.ndarray,
    cfg: MatchConfig,
    *,
    uv_a: np.ndarray | None = None,
    uv_b: np.ndarray | None = None,
    F: np.ndarray | None = None,
    band: float = 0.0,
    block: int = 128,
) -> tuple[np.ndarray, np.ndarray]:
    """Ratio-test matches of a subset of a (indices `queries`) against all of b, with the mutual
    check against all of a: the same answer as full matching for those keypoints, at a
    fraction of the cost. Guided by F (x_b^T F x_a = 0) within `band` px when both are given.
    Returns matches (M, 2) into a and b, and the ratio (M,)."""
    guided = _is_guided(F, band, uv_a, uv_b)
    if guided:
        (nn_ab, d_ab), _ = guided_two_nearest(
            desc_a[queries], uv_a[queries], desc_b, uv_b, F, band, block=block, reverse=False
        )
    else:
        nn_ab, d_ab = exact_two_nearest(desc_a[queries], desc_b)
    ratio = _ratio(d_ab)
    keep = ratio < cfg.ratio
    if cfg.mutual and keep.any():
        cand = np.flatnonzero(keep)
        back = nn_ab[cand, 0]
        if guided:
            (nn_ba, d_ba), _ = guided_two_nearest(
                desc_b[back], uv_b[back], desc_a, uv_a, F.T, band, block=block, reverse=False
            )
        else:
            nn_ba, d_ba = exact_two_nearest(desc_b[back], desc_a)
        ratio_ba = _ratio(d_ba)
        ok = (nn_ba[:, 0] == queries[cand]) & (ratio_ba < cfg.ratio)
        keep[cand[~ok]] = False
        ratio[cand] = np.maximum(ratio[cand], ratio_ba)
    sel = np.flatnonzero(keep)
    return np.stack([queries[sel], nn_ab[sel, 0]], 1), ratio[sel].astype(np.float32)


def match_descriptors(
    desc_a: np.ndarray,
    desc_b: np.ndarray,
    cfg: MatchConfig,
    uv_a: np.ndarray | None = None,
    uv_b: np.ndarray | None = None,
    *,
    F: np.ndarray | None = None,
    band: float = 0.0,
    block: int = 128,
) -> tuple[np.ndarray, np.ndarray]:
    """Mutual ratio-test matches: indices (M, 2) into a and b, and the ratio (M,) (worse direction).

    uv_a, uv_b (optional): keypoint locations; SIFT repeats a keypoint at the same location
    for each dominant orientation, and such duplicates are collapsed so that a location is
    matched at most once (the best ratio wins). F (x_b^T F x_a = 0) and band > 0 (pixels):
    guided matching (module doc), which needs the locations.
    """
    if _is_guided(F, band, uv_a, uv_b):
        (nn_ab, d_ab), (nn_ba, d_ba) = guided_two_nearest(
            desc_a, uv_a, desc_b, uv_b, F, band, block=block
        )
    else:
        method = cfg.matcher
        if method == "auto":
            method = "flann" if len(desc_a) * len(desc_b) > cfg.flann_above else "brute"
        if method == "brute":
            (nn_ab, d_ab), (nn_ba, d_ba) = _exact_both_ways(desc_a, desc_b)
        else:
            nn_ab, d_ab = _flann_two_nearest(desc_a, desc_b)
            nn_ba, d_ba = _flann_two_nearest(desc_b, desc_a) if cfg.mutual else (None, None)
    ratio = _ratio(d_ab)
    keep = ratio < cfg.ratio
    if cfg.mutual and len(desc_a) and len(desc_b):
        ratio_ba = _ratio(d_ba)
        fwd = np.maximum(nn_ab[:, 0], 0)
        keep &= (nn_ab[:, 0] >= 0) & (nn_ba[fwd, 0] == np.arange(len(desc_a)))
        keep &= ratio_ba[fwd] < cfg.ratio
        ratio = np.maximum(ratio, ratio_ba[fwd])
    ia = np.flatnonzero(keep)
    matches = np.stack([ia, nn_ab[ia, 0]], 1)
    ratio = ratio[ia].astype(np.float32)
    if uv_a is not None and uv_b is not None and len(matches):
        matches, ratio = _collapse_duplicates(matches, ratio, uv_a, uv_b)
    return matches, ratio


def _collapse_duplicates(matches, ratio, uv_a, uv_b, tol: float = 0.01):
    """Keep one match per keypoint location in each image, the one with the best ratio (the
    survivors keep their input order)."""
    order = np.argsort(ratio, kind="stable")
    loc_a = np.unique(np.round(uv_a[matches[order, 0]] / tol), axis=0, return_inverse=True)[
        1
    ].ravel()
    loc_b = np.unique(np.round(uv_b[matches[order, 1]] / tol), axis=0, return_inverse=True)[
        1
    ].ravel()
    first_a = np.zeros(len(matches), bool)
    first_a[np.unique(loc_a, return_index=True)[1]] = True
    first_b = np.zeros(len(matches), bool)
    first_b[np.unique(loc_b, return_index=True)[1]] = True
    keep = np.zeros(len(matches), bool)
    keep[order] = first_a & first_b
    return matches[keep], ratio[keep]


def calibrated_epipolar_distances(
    K_i: np.ndarray,
    K_j: np.ndarray,
    cam_j_from_cam_i: np.ndarray,
    uv_i: np.ndarray,
    uv_j: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """F from the calibration and the epipolar distances (M, 2) [in image j, in image i], px."""
    F = geo.fundamental_matrix(K_i, K_j, cam_j_from_cam_i)
    d_j, d_i = geo.epipolar_distances(F, uv_i, uv_j)
    return F, np.stack([d_j, d_i], 1).astype(np.float32)
