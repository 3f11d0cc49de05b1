"""Each point's chance of being right: `inlier_prob`, written beside sigma (issue 50, step 3).

sigma says how far a point's depth moves under matching noise; it does not see a gross error,
a match to the wrong point. Two things a point carries predict one, measured against LiDAR on
two rigs (benchmarks/bench_outlier_causes.py): its relative sigma (a fragile geometry, where a
few pixels move the depth far) and how far its depth lies from its image neighbours' (a surface
seldom jumps at one point). Either alone ranks the outliers weakly; their product ranks them
well on both rigs, and on a rendered street with a planted repeated texture it doubts the wrong
matches (tests/test_repeated_texture.py).

    evidence e = log(sigma / depth) + log(gap + GAP_FLOOR)
    gap        = min(|log depth - median log depth of the image's NEIGHBOURS nearest points|,
                     the SUPPORT-th smallest |log depth - log depth of one of them|)
    t          = (e - median e) / (1.4826 MAD e), over the scene's points
    inlier_prob = 1 / (1 + exp(t - CUT))

The second term of the gap is the support of a small object. A car in the next lane, a pole or
a pedestrian is seen by a few points in front of a far background: the median of its
neighbours is the background's, but SUPPORT of them agree with its depth, so its right points
are not doubted (tests/test_moving_object.py). A gross error is alone at its depth. A cluster of
SUPPORT or more wrong matches at one wrong depth looks like an object and is missed.

Nothing in it is tuned to a rig: both terms are dimensionless (a rig at another scale, or
with other baselines, moves e by a constant that the scene's own median takes out), and the
scene's spread of e sets the scale, so a point is doubted when its evidence lies CUT robust
sigmas above its scene's. A scene with fewer than MIN_POINTS points has no spread to measure:
its points get 1 (no evidence either way). Nothing is dropped: the pretraining loss may weight
by it (depth_train's `inlier_weighting`).

Shapes: N points; every input (N,), uv (N, 2).
"""

from __future__ import annotations

import numpy as np

# the image's nearest points a depth is compared with (benchmarks/bench_outlier_causes.py
# sweeps it)
NEIGHBOURS = 16
SUPPORT = 3  # neighbours that agree with a depth make it a surface (a small object), not an error
GAP_FLOOR = 1e-3  # a gap below 0.1% of the depth counts as none (log of zero)
CUT = 3.0  # robust sigmas of evidence above the scene's median: inlier_prob 0.5
MIN_POINTS = 50  # fewer in a scene: no spread to measure, inlier_prob 1
_MAD_TO_SIGMA = 1.4826  # MAD of a normal distribution to its standard deviation


def neighbour_gap(
    uv: np.ndarray, depth: np.ndarray, *, k: int = NEIGHBOURS, support: int = SUPPORT
) -> np.ndarray:
    """(N,) the log-depth gap of each of one image's points uv (N, 2), depth (N,) to its k
    nearest other points (in uv; with fewer than k others, all of them): the smaller of
    |log depth - their median log depth| and the support-th smallest |log depth - log depth of
    one of them| (with fewer others, the largest); 0 for a lone point."""
    n = len(depth)
    if n < 2:
        return np.zeros(n)
    from scipy.spatial import cKDTree

    k = min(k, n - 1)
    _, near = cKDTree(uv).query(uv, k=k + 1)
    log_z = np.log(depth)
    theirs = log_z[near[:, 1:]]  # (N, k)
    to_median = np.abs(log_z - np.median(theirs, axis=1))
    to_each = np.abs(log_z[:, None] - theirs)
    agreeing = np.partition(to_each, min(support, k) - 1, axis=1)[:, min(support, k) - 1]
    return np.minimum(to_median, agreeing)


def gross_evidence(
    image: np.ndarray,
    uv: np.ndarray,
    depth: np.ndarray,
    sigma: np.ndarray,
    *,
    k: int = NEIGHBOURS,
    support: int = SUPPORT,
) -> np.ndarray:
    """(N,) e = log(sigma / depth) + log(gap + GAP_FLOOR), each point's gap (neighbour_gap) to
    the k nearest points of its own image (`image` (N,): any label of the image a point lies
    in)."""
    gap = np.zeros(len(depth))
    for i in np.unique(image):
        sel = np.flatnonzero(image == i)
        gap[sel] = neighbour_gap(uv[sel], depth[sel], k=k, support=support)
    rel_sigma = np.maximum(sigma / depth, np.finfo(np.float64).tiny)
    return np.log(rel_sigma) + np.log(gap + GAP_FLOOR)


def inlier_prob(
    image: np.ndarray,
    uv: np.ndarray,
    depth: np.ndarray,
    sigma: np.ndarray,
    *,
    k: int = NEIGHBOURS,
    support: int = SUPPORT,
) -> np.ndarray:
    """(N,) float in (0, 1]: 1 / (1 + exp(t - CUT)), t the point's evidence in robust sigmas
    of the scene's (module docstring; k and support: those of the gap); all 1 for a scene of
    fewer than MIN_POINTS points."""
    depth = np.asarray(depth, np.float64)
    if len(depth) < MIN_POINTS:
        return np.ones(len(depth))
    e = gross_evidence(
        np.asarray(image),
        np.asarray(uv, np.float64),
        depth,
        np.asarray(sigma),
        k=k,
        support=support,
    )
    centre = np.median(e)
    spread = _MAD_TO_SIGMA * np.median(np.abs(e - centre))
    if not spread > 0:
        return np.ones(len(depth))
    t = (e - centre) / spread
    return 1.0 / (1.0 + np.exp(np.minimum(t - CUT, 50.0)))
