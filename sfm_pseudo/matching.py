"""Descriptor matching (mutual nearest neighbours with Lowe's ratio test) and the epipolar filter.

Guided matching (default when the calibration is known; sfm_pseudo.guided) compares each
keypoint only with the keypoints of the other image within `guided_band` px of its epipolar
line, in both images, and, as the poses are metric, only along the image of its ray between
`guided_near` m and infinity; the matches that segment keeps are checked again against the
whole line (a look-alike elsewhere on it makes a match ambiguous). The ratio test weighs a match
against the other candidates on its epipolar line, not against look-alikes anywhere in the
image (repeated windows, lane marks), so it keeps more true matches. Matches beyond the band
would fail any epipolar threshold a later stage applies, as long as that threshold stays below
the band. It trusts the calibration to within the band: to re-fit a calibration from the
matches alone (`calibrate`, with errors beyond the band), match unguided, since guided
candidates lean toward the epipolar lines of the calibration in doubt.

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
from .guided import Guide, guided_two_nearest, segment_share, segments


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


def _is_guided(guide: Guide | None, uv_a, uv_b) -> bool:
    if guide is None or guide.band <= 0:
        return False
    if uv_a is None or uv_b is None:
        raise ValueError("guided matching needs the keypoint locations uv_a and uv_b")
    return True


def _ratio(dist: np.ndarray, no_second: float = 1.0) -> np.ndarray:
    """Nearest / second nearest distance; `no_second` (1: rejected) when there is no second
    candidate."""
    with np.errstate(divide="ignore", invalid="ignore"):
        r = dist[:, 0] / dist[:, 1]
    return np.where(np.isfinite(dist[:, 1]) & np.isfinite(r), r, no_second)


def match_queries(
    desc_a: np.ndarray,
    desc_b: np.ndarray,
    queries: np.ndarray,
    cfg: MatchConfig,
    *,
    uv_a: np.ndarray | None = None,
    uv_b: np.ndarray | None = None,
    guide: Guide | None = None,
    block: int = 128,
    device: str = "cpu",
    tally: dict | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Ratio-test matches of a subset of a (indices `queries`) against all of b, with the mutual
    check against all of a: the same answer as full matching for those keypoints, at a
    fraction of the cost. Guided (sfm_pseudo.guided) when a guide of the pair (a, b) is given.
    Returns matches (M, 2) into a and b, and the ratio (M,)."""
    guided = _is_guided(guide, uv_a, uv_b)
    # a depth segment: the whole band's matches on it, as match_descriptors gives
    line = guide.whole_line() if guided and guide.bounded else guide
    run = dict(block=block, reverse=False, device=device, tally=tally)
    if guided:
        (nn_ab, d_ab), _ = guided_two_nearest(
            desc_a[queries], uv_a[queries], desc_b, uv_b, line, **run
        )
    else:
        nn_ab, d_ab = _best(exact_two_nearest(desc_a[queries], desc_b))
    ratio = _ratio(d_ab)
    keep = ratio < cfg.ratio
    if cfg.mutual and keep.any():
        cand = np.flatnonzero(keep)
        back = nn_ab[cand]
        if guided:
            (nn_ba, d_ba), _ = guided_two_nearest(
                desc_b[back], uv_b[back], desc_a, uv_a, line.reversed(), **run
            )
        else:
            nn_ba, d_ba = _best(exact_two_nearest(desc_b[back], desc_a))
        ratio_ba = _ratio(d_ba)
        ok = (nn_ba == queries[cand]) & (ratio_ba < cfg.ratio)
        keep[cand[~ok]] = False
        ratio[cand] = np.maximum(ratio[cand], ratio_ba)
    sel = np.flatnonzero(keep)
    matches, ratio = np.stack([queries[sel], nn_ab[sel]], 1), ratio[sel].astype(np.float32)
    if line is not guide:
        on = _on_segment(guide, uv_a, uv_b, matches)
        matches, ratio = matches[on], ratio[on]
    return matches, ratio


def _best(two: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(nearest index (Q,), distances (Q, 2)) from two_nearest's (indices (Q, 2), distances)."""
    return two[0][:, 0], two[1]


def match_descriptors(
    desc_a: np.ndarray,
    desc_b: np.ndarray,
    cfg: MatchConfig,
    uv_a: np.ndarray | None = None,
    uv_b: np.ndarray | None = None,
    *,
    guide: Guide | None = None,
    block: int = 128,
    device: str = "cpu",
    tally: dict | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Mutual ratio-test matches: indices (M, 2) into a and b, and the ratio (M,) (worse direction).

    uv_a, uv_b (optional): keypoint locations; SIFT repeats a keypoint at the same location
    for each dominant orientation, and such duplicates are collapsed so that a location is
    matched at most once (the best ratio wins). guide (sfm_pseudo.guided.Guide of the pair
    (a, b), band > 0): guided matching (module doc), which needs the locations, on `device`;
    with a depth segment (guide.bounded), match_on_segment. tally: guided_two_nearest's.
    """
    if _is_guided(guide, uv_a, uv_b) and guide.bounded:
        matches, ratio = match_on_segment(
            desc_a, desc_b, cfg, uv_a, uv_b, guide, block=block, device=device, tally=tally
        )
    else:
        if _is_guided(guide, uv_a, uv_b):
            (nn_ab, d_ab), (nn_ba, d_ba) = guided_two_nearest(
                desc_a, uv_a, desc_b, uv_b, guide, block=block, device=device, tally=tally
            )
        else:
            (nn_ab, d_ab), (nn_ba, d_ba) = _unguided(desc_a, desc_b, cfg)
        matches, ratio = _mutual_ratio(nn_ab, d_ab, nn_ba, d_ba, cfg)
    if uv_a is not None and uv_b is not None and len(matches):
        matches, ratio = _collapse_duplicates(matches, ratio, uv_a, uv_b)
    return matches, ratio


def _unguided(desc_a, desc_b, cfg: MatchConfig):
    method = cfg.matcher
    if method == "auto":
        method = "flann" if len(desc_a) * len(desc_b) > cfg.flann_above else "brute"
    if method == "brute":
        return tuple(map(_best, _exact_both_ways(desc_a, desc_b)))
    fwd = _best(_flann_two_nearest(desc_a, desc_b))
    return fwd, (_best(_flann_two_nearest(desc_b, desc_a)) if cfg.mutual else (None, None))


def _mutual_ratio(nn_ab, d_ab, nn_ba, d_ba, cfg: MatchConfig, *, lonely: bool = False):
    """Matches (M, 2) and ratios (M,) from both directions' two nearest: the ratio test (and the
    mutual check, with cfg.mutual) in each. lonely: a keypoint with a single candidate passes
    (ratio 0) instead of failing, for a later test with more candidates to decide."""
    no_second = 0.0 if lonely else 1.0
    ratio = _ratio(d_ab, no_second)
    keep = (ratio < cfg.ratio) & (nn_ab >= 0)
    if cfg.mutual and nn_ba is not None and len(nn_ab) and len(nn_ba):
        ratio_ba = _ratio(d_ba, no_second)
        fwd = np.maximum(nn_ab, 0)
        keep &= nn_ba[fwd] == np.arange(len(nn_ab))
        keep &= ratio_ba[fwd] < cfg.ratio
        ratio = np.maximum(ratio, ratio_ba[fwd])
    ia = np.flatnonzero(keep)
    return np.stack([ia, nn_ab[ia]], 1), ratio[ia].astype(np.float32)


SEGMENT_PAYS = 0.5  # search the segment first when it covers at most this share of the band
# A comparison of a sparse set of queries (the survivors) costs about this many of a dense one
# (smaller blocks): an estimate from per-pair timings, not a benchmark row.
SPARSE_COST = 2.0


def match_on_segment(
    desc_a,
    desc_b,
    cfg,
    uv_a,
    uv_b,
    guide: Guide,
    *,
    block=128,
    device="cpu",
    tally=None,
    path: str = "auto",
) -> tuple[np.ndarray, np.ndarray]:
    """The mutual ratio matches of the whole epipolar band (the band's second nearest weighs
    each ratio) whose match lies on the depth segment [guide.near, inf) of its line.

    A look-alike elsewhere on the line (a repeated texture, a point nearer than near) makes a
    match ambiguous, so the band decides, not the segment alone. Two ways to the same answer
    (path "segment" or "line"; "auto" picks by cost): search the segments, then search again
    only the survivors, a's beyond their segment's ends (guide.sides) and b's along their whole
    line; or search the whole band and keep the matches on the segment. The first costs about
    share + f (2 - share) of the second, share being the segment's part of the band
    (segment_share) and f the survivors' part of the keypoints (a tenth on the DDAD sample),
    sparse comparisons costing SPARSE_COST dense ones: "auto" takes the segment where the share
    is at most SEGMENT_PAYS, and goes on to the whole band after the segments when the
    survivors are too many for the checks to pay.
    """
    line = guide.whole_line()
    share = segment_share(guide, uv_a, uv_b)
    run = dict(block=block, device=device, tally=tally)
    if path == "line" or (path == "auto" and share > SEGMENT_PAYS):
        return _line_then_segment(desc_a, desc_b, cfg, uv_a, uv_b, guide, run)
    (nn_ab, d_ab), (nn_ba, d_ba) = guided_two_nearest(desc_a, uv_a, desc_b, uv_b, guide, **run)
    matches, _ = _mutual_ratio(nn_ab, d_ab, nn_ba, d_ba, cfg, lonely=True)
    if path == "auto" and SPARSE_COST * len(matches) * (2 - share) > len(desc_a):
        return _line_then_segment(desc_a, desc_b, cfg, uv_a, uv_b, guide, run)
    q, p = matches[:, 0], matches[:, 1]
    other = d_ab[q, 1].copy()  # the nearest candidate but the match, so far
    for side in guide.sides():
        (nn, dist), _ = guided_two_nearest(
            desc_a[q], uv_a[q], desc_b, uv_b, side, reverse=False, **run
        )
        # a side overlaps the segment by the band at its end: the match itself may be there
        other = np.minimum(other, np.where(nn == p, dist[:, 1], dist[:, 0]))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(np.isfinite(other), d_ab[q, 0] / other, 1.0)
    keep = ratio < cfg.ratio
    if cfg.mutual:
        (nn, dist), _ = guided_two_nearest(
            desc_b[p], uv_b[p], desc_a, uv_a, line.reversed(), reverse=False, **run
        )
        back = _ratio(dist)
        keep &= (nn == q) & (back < cfg.ratio)
        ratio = np.maximum(ratio, back)
    return matches[keep], ratio[keep].astype(np.float32)


def _line_then_segment(desc_a, desc_b, cfg, uv_a, uv_b, guide: Guide, run: dict):
    """match_on_segment's other path: the whole band, then the matches on the segment."""
    (nn_ab, d_ab), (nn_ba, d_ba) = guided_two_nearest(
        desc_a, uv_a, desc_b, uv_b, guide.whole_line(), **run
    )
    matches, ratio = _mutual_ratio(nn_ab, d_ab, nn_ba, d_ba, cfg)
    on = _on_segment(guide, uv_a, uv_b, matches)
    return matches[on], ratio[on]


def _on_segment(guide: Guide, uv_a, uv_b, matches: np.ndarray) -> np.ndarray:
    """(M,) bool: each match's keypoint in b lies on its a keypoint's depth segment (band
    included)."""
    seg = segments(guide, uv_a[matches[:, 0]], uv_b)
    y = uv_b[matches[:, 1]]
    return np.abs(np.sum(seg[:, :2] * y, 1) + seg[:, 2]) <= seg[:, 3]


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
