"""Robust scale of residuals: the spread of the inliers among residuals that hold outliers."""

from __future__ import annotations

import functools

import numpy as np


def robust_spread(d: np.ndarray, *, sigmas: float = 3.0, iterations: int = 8) -> float:
    """Scale of the inliers among non-negative residuals d (px): the sigma of a half-normal
    fitted to the values below `sigmas` times the current estimate, iterated from the median.

    Outliers spread over the whole band inflate a plain median; trimming converges to the
    inliers' spread when they are the majority near zero. NaN when d is empty."""
    d = np.asarray(d, np.float64)
    d = d[np.isfinite(d)]
    if len(d) == 0:
        return float("nan")
    s = np.median(d) / 0.6745
    for _ in range(iterations):
        inside = d[d <= sigmas * s]
        if len(inside) < 5:
            break
        # The median of a half-normal truncated at k sigma, over sigma (0.6745 untruncated).
        s_new = np.median(inside) / _truncated_median_factor(sigmas)
        if abs(s_new - s) < 1e-6 * max(s, 1e-12):
            break
        s = s_new
    return float(max(s, 1e-9))


@functools.lru_cache(maxsize=None)
def _truncated_median_factor(k: float) -> float:
    from scipy.special import ndtr, ndtri  # scipy.stats' norm costs 20 ms a call

    # |x| with x ~ N(0, 1) truncated to |x| <= k: its median m solves 2 Phi(m) - 1 = (2 Phi(k) - 1)
    # / 2.
    return float(ndtri(0.5 + (2 * ndtr(k) - 1) / 4))
