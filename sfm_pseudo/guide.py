"""The geometry of one guided pair (sfm_pseudo.guided): its fundamental matrix and band, and,
when the poses are metric, where along each epipolar line a match may lie (the image of the
ray between a depth and infinity: its segment, and the band beyond the segment's ends)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import geometry as geo


@dataclass(frozen=True, eq=False)
class Guide:
    """The epipolar geometry of one ordered pair (query image q, train image t).

    F (3, 3): x_t^T F x_q = 0. band: px. H (3, 3) = K_t R K_q^-1 maps a query pixel to the image
    of its point at infinity, e (3,) = K_t t is the query camera's centre seen from t (metric t,
    m), near: nearest depth searched, m (0: the whole line). H and e are None for a guide
    built from F alone (the whole line). part: "segment" (depths [near, inf)), or the line
    beyond either end of the segment, "near side" (nearer than near, to the image's edge) or
    "far side" (beyond infinity): the sides cover the rest of the band, and a query whose
    segment is not bounded at both ends gets its whole line there.
    """

    F: np.ndarray
    band: float
    H: np.ndarray | None = None
    e: np.ndarray | None = None
    near: float = 0.0
    part: str = "segment"

    @classmethod
    def from_pose(
        cls,
        K_q: np.ndarray,
        K_t: np.ndarray,
        cam_t_from_cam_q: np.ndarray,
        *,
        band: float,
        near: float = 0.0,
    ) -> Guide:
        T = np.asarray(cam_t_from_cam_q, np.float64)
        K_q, K_t = np.asarray(K_q, np.float64), np.asarray(K_t, np.float64)
        H = K_t @ T[:3, :3] @ np.linalg.inv(K_q)
        return cls(geo.fundamental_matrix(K_q, K_t, T), band, H, K_t @ T[:3, 3], near)

    @property
    def bounded(self) -> bool:
        """Whether the search stops at the segment [near, infinity) of each line."""
        return self.H is not None and self.near > 0

    def whole_line(self) -> Guide:
        """The same pair, searched along the whole band."""
        return Guide(self.F, self.band)

    def sides(self) -> tuple[Guide, Guide]:
        """The two parts of the band beyond the segment's ends."""
        return tuple(
            Guide(self.F, self.band, self.H, self.e, self.near, part)
            for part in ("near side", "far side")
        )

    def reversed(self) -> Guide:
        """The guide of the pair (t, q)."""
        if self.H is None:
            return Guide(self.F.T, self.band)
        H_inv = np.linalg.inv(self.H)
        return Guide(self.F.T, self.band, H_inv, -H_inv @ self.e, self.near)


def segments(guide: Guide, uv_q: np.ndarray, uv_t: np.ndarray) -> np.ndarray:
    """Where each query's match may lie along its epipolar line in image t: (Q, 6) rows
    [d_u, d_v, c, half, m_u, m_v] with the position s = d . y + c of a train pixel y along the
    line (d unit) within [-half, half] (band included) and m the segment's midpoint. Without
    depth bounds the segment is the line across the train keypoints' bounding box; a query
    without a line (F x = 0) gets d = 0, c = 0, half = 1 (every position passes).

    The image of the ray at inverse depth w is p(w) ~ H x + w e, a segment for w in
    [0, 1 / near] when both ends lie in front of camera t, a half-line when one does (cut at
    the far side of the train keypoints), the whole line when neither does.
    """
    out = np.zeros((len(uv_q), 6))
    out[:, 3] = 1.0
    if not len(uv_q) or not len(uv_t):
        return out
    hq = geo.homogeneous(uv_q)
    lo_t, hi_t = uv_t.min(0), uv_t.max(0)
    lines = hq @ np.asarray(guide.F, np.float64).T
    norm = np.hypot(lines[:, 0], lines[:, 1])
    has = norm > 0
    d = np.stack([lines[:, 1], -lines[:, 0]], 1)[has] / norm[has, None]
    centre = (lo_t + hi_t) / 2
    foot = centre - ((lines[has, :2] @ centre + lines[has, 2]) / norm[has])[:, None] * (
        lines[has, :2] / norm[has, None]
    )
    _put(out, has, d, foot, np.full(has.sum(), np.linalg.norm(hi_t - lo_t) / 2), guide.band)
    if guide.bounded:
        _depth_segments(out, guide, hq, lo_t, hi_t)
    return out


def segment_share(guide: Guide, uv_q: np.ndarray, uv_t: np.ndarray) -> float:
    """The mean share of each query's line, within the train keypoints' bounding box, that its
    depth segment covers (band included; 1 where the segment is not bounded)."""
    if not len(uv_q) or not len(uv_t):
        return 1.0
    seg = segments(guide, uv_q, uv_t)
    line = segments(guide.whole_line(), uv_q, uv_t)
    lo, hi = uv_t.min(0), uv_t.max(0)

    def inside(rows):  # the part of each row's [-half, half] within the box
        d, m, half = rows[:, :2], rows[:, 4:6], rows[:, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = (lo - m) / d, (hi - m) / d
        flat = d == 0  # parallel to that axis: the whole range, or none of it
        a = np.where(flat, np.where((m >= lo) & (m <= hi), -np.inf, np.inf), a)
        b = np.where(flat, np.where((m >= lo) & (m <= hi), np.inf, -np.inf), b)
        t0 = np.maximum(np.minimum(a, b).max(1), -half)
        t1 = np.minimum(np.maximum(a, b).min(1), half)
        return np.maximum(t1 - t0, 0.0)

    full = inside(line)
    part = np.where(np.any(seg[:, :2] != 0, 1), inside(seg), full)
    ok = full > 0
    return float(np.mean(np.minimum(part[ok] / full[ok], 1.0))) if ok.any() else 1.0


def _put(out, rows, d, mid_point, half, band) -> None:
    out[rows, 0:2] = d
    out[rows, 2] = -np.sum(d * mid_point, 1)
    out[rows, 3] = half + band
    out[rows, 4:6] = mid_point


def _depth_segments(out, guide: Guide, hq, lo_t, hi_t) -> None:
    """Replace the rows whose ray has a bounded image between guide.near and infinity."""
    h = hq @ guide.H.T
    g = h + guide.e / guide.near
    tiny = 1e-9 * np.linalg.norm(h, axis=1)
    ok0, ok1 = h[:, 2] > tiny, g[:, 2] > tiny
    with np.errstate(divide="ignore", invalid="ignore"):
        p0, p1 = h[:, :2] / h[:, 2:], g[:, :2] / g[:, 2:]
        # direction of growing w at either end (d p / d w ~ e_xy z - xy e_z)
        d0 = guide.e[:2] * h[:, 2:] - h[:, :2] * guide.e[2]
        d1 = -(guide.e[:2] * g[:, 2:] - g[:, :2] * guide.e[2])
    both, only0, only1 = ok0 & ok1, ok0 & ~ok1, ~ok0 & ok1
    anchor = np.where(only1[:, None], p1, p0)
    d = np.where(both[:, None], p1 - p0, np.where(only0[:, None], d0, d1))
    length = np.hypot(d[:, 0], d[:, 1])
    rows = (both | only0 | only1) & (length > 0) & np.isfinite(anchor).all(1)
    if guide.part != "segment":  # half-lines beyond a bounded segment's end, outward
        rows &= both
        if guide.part == "near side":
            anchor = p1
        else:
            d = -d
    d = d[rows] / length[rows, None]
    anchor = anchor[rows]
    # beyond every train keypoint: the half-lines' open end
    corners = np.array([[lo_t[0], lo_t[1]], [lo_t[0], hi_t[1]], [hi_t[0], lo_t[1]], hi_t])
    reach = np.linalg.norm(corners[None] - anchor[:, None], axis=2).max(1)
    segment = both[rows] & (guide.part == "segment")
    half = np.where(segment, length[rows], reach) / 2
    _put(out, rows, d, anchor + half[:, None] * d, half, guide.band)
