"""Guided two-nearest-neighbour search: each keypoint meets only the keypoints of the other image
that can be its match under the known relative pose (sfm_pseudo.guide.Guide).

A (query, train) pair is a candidate when each keypoint lies within `band` px of the other's
epipolar line and, for a guide with a depth segment (`near` > 0), the train keypoint lies
within `band` px of the segment of the query's line where its ray between `near` and infinity
appears.

The cost grows with the candidates, not with the product of the keypoint counts. Every
epipolar line of the query image passes through its epipole, so a line is one angle there
(mod pi): with both sets sorted by angle, a block of queries consecutive in angle meets one
contiguous window of train keypoints. Within that window the queries are grouped by their
lines' strips (or segments), and each group meets only the train keypoints of its span. Each
group is one matrix product with the geometry applied as a penalty.

The kernel is torch on any device (`device`: "cpu" or "cuda"), written with float arithmetic,
max-reductions and matrix products only: on this project's CPU, comparisons, masked fills,
topk and argmax ran 5-20x slower than float arithmetic on blocks of this size. The same code
gives the same neighbours on every device, up to float rounding at the band's edge.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np

from . import geometry as geo
from .guide import Guide, segment_share, segments

__all__ = ["Guide", "guided_two_nearest", "segment_share", "segments"]

NONE = 4.0  # a similarity below any pair of unit vectors (>= -1): "no candidate"
_PENALTY = 8.0  # subtracted from the similarity of a pair outside the geometry
_SHARP = 1e6  # penalty slope: fully applied 2.5e-7 band widths outside the band
_FAN = 4  # angular blocks hold this many row groups
_PARALLEL = np.cos(0.05)  # lines within 0.05 rad of each other: grouped along them
_CELL_PX = 64.0  # else by the 2-D cells of their segments' midpoints
_PAD = 1e6  # the padding items' geometry: far outside every band
# entries of one batch's padded product: on a CPU one block (padding costs more than it saves)
_BATCH_CPU = 1 << 16
_BATCH_GPU = 1 << 25


def pencil_angles(F: np.ndarray, uv_q: np.ndarray, lines_q: np.ndarray, band: float):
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


def windows(
    angle_q: np.ndarray, half: np.ndarray, angle_t: np.ndarray, block: int
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(query indices, train indices) per block of queries consecutive in angle."""
    order_t = np.argsort(angle_t, kind="stable")
    sorted_t = angle_t[order_t]
    # unrolled for wrap-around
    tripled = np.concatenate([sorted_t - np.pi, sorted_t, sorted_t + np.pi])
    # Queries close to the epipole have wide windows: kept apart so as not to widen the others'.
    wide = half > 0.05
    # a block spans at most two typical windows, so that a sparse set of queries (a subset
    # searched again) does not widen its windows to the whole image; the wide group's windows
    # are cut down to its lines' strips by along_lines
    span = 2 * np.median(half[~wide] if (~wide).any() else half)
    for group in (np.flatnonzero(~wide), np.flatnonzero(wide)):
        if np.any(np.diff(angle_q[group]) < 0):
            group = group[np.argsort(angle_q[group], kind="stable")]
        for rows in chunks(group, angle_q[group], span, block):
            lo, hi = np.min(angle_q[rows] - half[rows]), np.max(angle_q[rows] + half[rows])
            cols = window_columns(lo, hi, tripled, order_t)
            if len(cols):
                yield rows, cols


def window_columns(lo: float, hi: float, tripled: np.ndarray, order_t: np.ndarray) -> np.ndarray:
    """The train keypoints (indices) whose pencil angle lies in [lo, hi], every one for a window
    of pi or more: order_t (T,) sorts their angles, tripled (3T,) holds the sorted angles
    shifted by -pi, 0 and +pi (a window may wrap around)."""
    if hi - lo >= np.pi:
        return np.arange(len(order_t))
    i0, i1 = np.searchsorted(tripled, lo, "left"), np.searchsorted(tripled, hi, "right")
    return order_t[np.arange(i0, i1) % len(order_t)] if i1 > i0 else order_t[:0]


def chunks(items: np.ndarray, key: np.ndarray, span: float, size: int) -> list[np.ndarray]:
    """items sorted by key, cut into runs of at most `size` items whose keys lie within `span`
    of the run's first bin."""
    if not len(items):
        return []
    cell = np.floor((key - key[0]) / max(span, 1e-12)).astype(np.int64)
    starts = np.flatnonzero(np.diff(cell, prepend=cell[0] - 1))
    ends = np.append(starts[1:], len(items))
    return [items[i : min(i + size, e)] for s, e in zip(starts, ends) for i in range(s, e, size)]


def along_lines(
    rows: np.ndarray,
    cols: np.ndarray,
    seg: np.ndarray,
    uv_t: np.ndarray,
    band: float,
    block: int,
    short: bool = True,
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Split one angular window into groups of at most `block` queries whose segments lie close
    together, each with the train keypoints of its span.

    A group's span is the bounding box of its segments, `band` px wider, in the frame of one
    direction u (the first query's line) and its normal: a train keypoint within `band` of a
    segment is inside, whatever the angle between the lines, so no candidate is lost. Queries
    are grouped by where their segments lie along u when the window's lines are near-parallel,
    by their midpoints' 2-D cells when they fan out (around the epipole), and in angle order
    when the segments are not `short` (whole lines). Queries without a line meet the whole
    window.
    """
    d = seg[rows, :2]
    bounded = np.any(d != 0, axis=1)
    if not bounded.all():
        yield rows[~bounded], cols
        rows, d = rows[bounded], d[bounded]
    if not len(rows):
        return
    u = d[0]
    frame = np.stack([u, [-u[1], u[0]]], 1)  # (2, 2): columns u, normal
    # a segment is y = m + tau d, |tau| <= half (band included)
    mid = seg[rows, 4:6]
    arm = seg[rows, 3:4] * np.abs(d @ frame)  # its half extent on u and on the normal
    lo, hi = mid @ frame - arm - (band + 1.0), mid @ frame + arm + (band + 1.0)
    on_t = uv_t[cols] @ frame
    length = np.median(hi[:, 0] - lo[:, 0])
    if not short:
        # whole lines (or half-lines to the image's edge): neighbours in angle share most
        groups = [np.arange(s, min(s + block, len(rows))) for s in range(0, len(rows), block)]
    elif np.abs(d @ u).min() > _PARALLEL:
        centre = (lo[:, 0] + hi[:, 0]) / 2
        order = np.argsort(centre, kind="stable")
        groups = chunks(order, centre[order], length, block)
    else:
        cell = np.floor((mid - mid.min(0)) / _CELL_PX).astype(np.int64)
        order = np.lexsort((cell[:, 0], cell[:, 1]))
        groups = [order[s : s + block] for s in range(0, len(order), block)]
    for part in groups:
        box_lo, box_hi = lo[part].min(0), hi[part].max(0)
        inside = (on_t >= box_lo) & (on_t <= box_hi)
        span = cols[inside[:, 0] & inside[:, 1]]
        if len(span):
            yield rows[part], span


def batches(
    groups: Iterator[tuple[np.ndarray, np.ndarray]], budget: int
) -> Iterator[list[tuple[np.ndarray, np.ndarray]]]:
    """Consecutive groups in lists whose padded product (groups x most rows x most columns)
    stays within `budget` entries (one group may exceed it alone)."""
    batch, R, C = [], 0, 0
    for rows, cols in groups:
        r, c = max(R, len(rows)), max(C, len(cols))
        if batch and (len(batch) + 1) * r * c > budget:
            yield batch
            batch, r, c = [], len(rows), len(cols)
        batch.append((rows, cols))
        R, C = r, c
    if batch:
        yield batch


def guided_two_nearest(
    desc_q: np.ndarray,
    uv_q: np.ndarray,
    desc_t: np.ndarray,
    uv_t: np.ndarray,
    guide: Guide,
    *,
    block: int = 128,
    reverse: bool = True,
    device: str = "cpu",
    budget: int | None = None,
    tally: dict | None = None,
):
    """Two nearest neighbours under the guide's geometry, for unit-norm descriptors.

    desc_q (Q, D), uv_q (Q, 2), desc_t (T, D), uv_t (T, 2). Returns ((idx (Q,), dist (Q, 2)),
    reverse): each query's nearest candidate and the distances to its two nearest; reverse is
    the same for the train keypoints over the queries (or None). No candidate: index -1 and
    distance inf; no second: inf. Two candidates at exactly the same distance: both distances
    equal (a ratio of 1). Blocks of `block` queries are compared in batches of at most
    `budget` products' entries (default: one block at a time on a CPU, where padding costs
    more than the calls it saves; 2^25 on a GPU); neither changes the answer. tally (a dict):
    "comparisons" (descriptor pairs compared), "products_s" (seconds in the batched products)
    and "grouping_s" (the rest) are added to it.
    """
    import torch

    start = time.perf_counter()

    F = np.asarray(guide.F, np.float64)
    back = geo.homogeneous(uv_t) @ F  # (T, 3): each train keypoint's line in the query image
    angle_q, half, angle_t = pencil_angles(F, uv_q, back, guide.band)
    # Stored in the order the blocks visit them, so that consecutive blocks gather neighbouring
    # rows: 2x faster than gathering across the whole image (cache).
    oq, ot = np.argsort(angle_q, kind="stable"), np.argsort(angle_t, kind="stable")
    uv_t = uv_t[ot]
    search = _Search(
        (desc_q, oq), uv_q[oq], (desc_t, ot), uv_t, back[ot], guide, torch.device(device)
    )
    short = guide.bounded and guide.part == "segment"
    if not search.empty:
        groups = (
            group
            for rows, cols in windows(angle_q[oq], half[oq], angle_t[ot], block * _FAN)
            for group in along_lines(rows, cols, search.seg, uv_t, guide.band, block, short)
        )
        on_cpu = torch.device(device).type == "cpu"
        budget = budget or (_BATCH_CPU if on_cpu else _BATCH_GPU)
        # One thread on a CPU: the blocks are too small to share, and BLAS rounds a product
        # differently with another thread count, so the matches would depend on -j.
        threads = torch.get_num_threads()
        if on_cpu:
            torch.set_num_threads(1)
        try:
            for batch in batches(groups, budget):
                search.compare(batch, reverse=reverse)
        finally:
            torch.set_num_threads(threads)
    fwd, rev = search.result(reverse)
    if tally is not None:
        tally["comparisons"] = tally.get("comparisons", 0) + search.comparisons
        tally["products_s"] = tally.get("products_s", 0.0) + search.seconds
        elapsed = time.perf_counter() - start - search.seconds
        tally["grouping_s"] = tally.get("grouping_s", 0.0) + elapsed
    return _unsort(fwd, oq, ot), (_unsort(rev, ot, oq) if rev is not None else None)


def _unsort(result, order, other):
    """A search result of items stored in `order`, back in input order, its indices into the
    other side's input order."""
    idx, dist = result
    out_idx, out_dist = np.empty_like(idx), np.empty_like(dist)
    out_idx[order] = np.where(idx >= 0, other[np.maximum(idx, 0)], -1)
    out_dist[order] = dist
    return out_idx, out_dist


class _Search:
    """The running state of one guided search: geometry as matrices, the best candidates so far.

    Rows and columns carry one extra item each, the padding of batched blocks: a seventh
    geometry component puts every pair of a padding item with a real one outside the band, in
    the same matrix product as the gates, so that no mask is needed.
    """

    def __init__(self, desc_q: tuple, uv_q, desc_t: tuple, uv_t, back, guide: Guide, dev):
        """desc_q, desc_t: (descriptors, the order to store them in); back (T, 3): each train
        keypoint's line in the query image."""
        import torch

        self.torch, self.dev = torch, dev
        self.F = np.asarray(guide.F, np.float64)
        self.nq, self.nt = len(uv_q), len(uv_t)
        hq, ht = geo.homogeneous(uv_q), geo.homogeneous(uv_t)
        self.empty = not (len(hq) and len(ht) and np.any(self.F))  # F = 0: no line, no match
        self.seg = segments(guide, uv_q, uv_t)
        lines = hq @ self.F.T  # (Q, 3): each query's line in the train image
        with np.errstate(divide="ignore", invalid="ignore"):
            unit = np.nan_to_num(lines / np.hypot(lines[:, 0], lines[:, 1])[:, None])
            norm_q = np.hypot(back[:, 0], back[:, 1])
            ht_q = np.where(norm_q[:, None] > 0, ht / norm_q[:, None], 1e9)
        # Gates, each <= 1 inside: the distance to the line in the train image, in the query
        # image (|l . y| / |line of y|), the position along the segment: (3, Q, 7) @ (T, 7), the
        # seventh component for the padding.
        left = np.zeros((self.nq + 1, 3, 7))
        left[:-1, 0, :3] = unit / guide.band
        left[:-1, 1, 3:6] = lines / guide.band
        left[:-1, 2, :3] = self.seg[:, :3] / self.seg[:, 3:4]
        left[:-1, 0, 6] = 1.0  # a padding column's 7th component is _PAD: outside
        left[-1, 0, 2] = _PAD  # the padding row: outside for every real column (their z is 1)
        as_t = lambda a: torch.from_numpy(np.ascontiguousarray(a, np.float32)).to(dev)  # noqa: E731
        self.left = as_t(left.transpose(1, 0, 2))  # (3, Q + 1, 7)
        right = np.zeros((self.nt + 1, 7))
        right[:-1, :3], right[:-1, 3:6], right[-1, 6] = ht, ht_q, _PAD
        self.right = as_t(right)
        self.desc_q = torch.from_numpy(_padded(*desc_q)).to(dev)
        self.desc_t = torch.from_numpy(_padded(*desc_t)).to(dev)
        self.best_q = [torch.full((self.nq + 1,), -NONE, device=dev) for _ in range(2)]
        self.idx_q = torch.full((self.nq + 1,), -1, dtype=torch.int64, device=dev)
        self.best_t = [torch.full((self.nt + 1,), -NONE, device=dev) for _ in range(2)]
        self.idx_t = torch.full((self.nt + 1,), -1, dtype=torch.int64, device=dev)
        self.comparisons, self.seconds = 0, 0.0

    def compare(self, groups: list[tuple[np.ndarray, np.ndarray]], *, reverse: bool) -> None:
        """A batch of blocks (rows, cols), padded to one shape: the descriptor products, the
        geometry as a penalty, the two best of each row (each query is in one block) and merged
        into each column's."""
        torch = self.torch
        start = time.perf_counter()
        self.comparisons += sum(len(r) * len(c) for r, c in groups)
        R, C = max(len(r) for r, _ in groups), max(len(c) for _, c in groups)
        rows = np.full((len(groups), R), self.nq)
        cols = np.full((len(groups), C), self.nt)
        for k, (r, c) in enumerate(groups):
            rows[k, : len(r)], cols[k, : len(c)] = r, c
        r, c = torch.from_numpy(rows).to(self.dev), torch.from_numpy(cols).to(self.dev)
        G = len(groups)
        left = self.left[:, r].transpose(0, 1).reshape(G, 3 * R, 7)
        gate = torch.bmm(left, self.right[c].transpose(1, 2)).abs_().view(G, 3, R, C).amax(1)
        sim = torch.bmm(self.desc_q[r], self.desc_t[c].transpose(1, 2))
        sim.sub_(gate.sub_(1.0).mul_(_SHARP).clamp_(0.0, _PENALTY))
        v0, v1, i = _top2(torch, sim, 2)
        flat = r.reshape(-1)
        self.best_q[0][flat], self.best_q[1][flat] = v0.reshape(-1), v1.reshape(-1)
        self.idx_q[flat] = c.gather(1, i).reshape(-1)
        if reverse:
            w0, w1, j = _top2(torch, sim, 1)
            self._merge_columns(c.reshape(-1), w0.reshape(-1), w1.reshape(-1), r.gather(1, j))
        self.seconds += time.perf_counter() - start

    def _merge_columns(self, c, w0, w1, who) -> None:
        """Fold a batch's per-column best, second and best's row into the running ones (a column
        can be in several blocks of the batch)."""
        torch = self.torch
        b0, b1 = self.best_t
        old0, old1 = b0[c], b1[c]
        b0.scatter_reduce_(0, c, w0, reduce="amax")
        new0 = b0[c]
        top = w0 == new0  # the entries that hold the new best
        # the second: the old best if it lost, else the old second; an entry's best if it
        # lost, else its second (an exact tie across blocks is missed: a ratio just below 1)
        runner = torch.maximum(torch.where(top, w1, w0), torch.where(old0 == new0, old1, old0))
        b1.scatter_reduce_(0, c, runner, reduce="amax")
        win = top & (w0 > old0)
        self.idx_t[c[win]] = who.reshape(-1)[win]

    def result(self, reverse: bool):
        out = _distances(self.torch, self.best_q, self.idx_q, self.nq)
        return out, (_distances(self.torch, self.best_t, self.idx_t, self.nt) if reverse else None)


def _padded(desc: np.ndarray, order: np.ndarray) -> np.ndarray:
    """desc[order] (N, D) float32 with a zero row appended (the padding item), in one copy."""
    out = np.empty((len(order) + 1, desc.shape[1]), np.float32)
    np.take(np.asarray(desc, np.float32), order, axis=0, out=out[:-1])
    out[-1] = 0.0
    return out


def _top2(torch, sim, dim: int):
    """Best and second-best values along dim (1 or 2 of (G, R, C)) and the best's index, with
    float arithmetic, max-reductions and matrix products only (an exact tie: second = best, the
    index by argmax)."""
    best = sim.amax(dim, keepdim=True)
    # 1 where a value equals the best: any other float is at least one ulp below it
    at_best = (sim - best).mul_(1e12).add_(1.0).clamp_(0.0, 1.0)
    second = sim.sub(at_best, alpha=_PENALTY).amax(dim)
    n = sim.shape[dim]
    count_index = torch.stack(
        [torch.ones(n, device=sim.device), torch.arange(n, device=sim.device, dtype=sim.dtype)]
    )
    if dim == 2:
        stats = (at_best @ count_index.T).unbind(2)  # (G, R) each
    else:
        stats = (count_index @ at_best).unbind(1)  # (G, C) each
    count, index_sum = stats
    best = best.squeeze(dim)
    index = index_sum.round().long()
    tie = count > 1.5
    if bool(tie.any()):
        second = torch.where(tie, best, second)
        index = torch.where(tie, sim.argmax(dim), index)
    return best, second, index


def _distances(torch, best: list, idx, n: int):
    """(idx (n,), Euclidean distances (n, 2)) of unit vectors from their similarities (the
    padding item dropped)."""
    sim = torch.stack(best, 1)[:n]
    dist = (2.0 - 2.0 * sim).clamp_min(0).sqrt()
    dist[sim <= -2.0] = float("inf")
    idx = torch.where(best[0][:n] <= -2.0, -1, idx[:n])
    return idx.cpu().numpy(), dist.cpu().numpy()
