"""The guided search as it was before sfm_pseudo.guided (commit 7fa6ef4, sfm_pseudo/matching.py),
kept only so that bench_extract.py can time the two side by side in one run and check that
they find the same neighbours: blocks of 128 queries consecutive in angle against their whole
angular window, the geometry as boolean masks, torch.topk. (The pencil angles are the same
function as today's, imported.)
"""

from __future__ import annotations

import numpy as np

from sfm_pseudo import geometry as geo
from sfm_pseudo.guided import pencil_angles, window_columns  # unchanged since then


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
    angle_q, half, angle_t = pencil_angles(F, hq[:, :2], back, band)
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


def _windows(angle_q: np.ndarray, half: np.ndarray, angle_t: np.ndarray, block: int):
    """(query indices, train indices) per block of queries consecutive in angle."""
    order_t = np.argsort(angle_t, kind="stable")
    sorted_t = angle_t[order_t]
    # unrolled for wrap-around
    tripled = np.concatenate([sorted_t - np.pi, sorted_t, sorted_t + np.pi])
    # Queries close to the epipole have wide windows: kept apart so as not to widen the others'.
    wide = half > 0.05
    for group in (np.flatnonzero(~wide), np.flatnonzero(wide)):
        group = group[np.argsort(angle_q[group], kind="stable")]
        for s in range(0, len(group), block):
            rows = group[s : s + block]
            lo, hi = np.min(angle_q[rows] - half[rows]), np.max(angle_q[rows] + half[rows])
            cols = window_columns(lo, hi, tripled, order_t)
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
