"""Why a pseudo depth is wrong (issue 50, step 1): each point off by more than `GROSS` against
its ground truth is put in one class, from what its track's other views say about the ground
truth's 3D point.

The ground truth's point X is the scored image's ray at the ground-truth depth. Projected into
every other image of the point's track (with the poses triangulate used), it lands at the
track's own keypoint there when the match is right; then the depth is wrong because the
geometry (poses, calibration, the ray intersection at a small angle) puts the right rays' meeting
point elsewhere. When it lands far from the keypoint, some view matched another 3D point: a
look-alike on the epipolar line (the matches passed the epipolar gate, so they lie near their
lines), or, for the views over time, an object that moved (nothing here tells the two apart).

Classes:
- `ground truth at an edge`: some ground-truth value within `edge_radius` px of the point lies
  within GROSS of the pseudo depth, where the scorer's window took another: at an occluding
  edge the LiDAR, mounted apart from the camera, sees background the camera does not, and the
  window's median mixes the two (the lookup, not the point, may be wrong). How specific this is
  the table says beside it: the share of outliers that would find such a value by chance
  (`edge_chance`, the depth moved as far again from the ground truth by EDGE_CHANCE_SCALE);
- `right match, geometry`: X reprojects within `tolerance_px` of the track's keypoint in every
  other view;
- `wrong match` (split by the point's kind in the table): some view is farther;
- `no other view`: the track was written to this image only (its other images lost the point to
  the motion bound), so nothing can be checked.

Shapes: N points, V observations of the scene's tracks.
"""

from __future__ import annotations

import numpy as np

from .outliers import GROSS

EDGE, GEOMETRY, WRONG, ALONE = (
    "ground truth at an edge",
    "right match, geometry",
    "wrong match",
    "no other view",
)
CLASSES = (EDGE, GEOMETRY, WRONG, ALONE)
# the chance control of the edge class: a depth this much farther from the ground truth
EDGE_CHANCE_SCALE = 0.75


def lift(
    uv: np.ndarray, depth: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray
) -> np.ndarray:
    """(N, 3) world points at z-depth `depth` (N,) along the rays of pixels uv (N, 2) of an
    ideal pinhole K (3, 3) posed at world_from_cam (N, 4, 4) or (4, 4)."""
    rays = np.linalg.solve(K, np.c_[uv, np.ones(len(uv))].T).T  # z = 1
    W = np.broadcast_to(world_from_cam, (len(uv), 4, 4))
    return np.einsum("nij,nj->ni", W[:, :3, :3], rays * depth[:, None]) + W[:, :3, 3]


def project(X: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of world points X (N, 3) in pinholes K (N, 3, 3) at world_from_cam
    (N, 4, 4); NaN behind the camera."""
    R, c = world_from_cam[:, :3, :3], world_from_cam[:, :3, 3]
    Xc = np.einsum("nji,nj->ni", R, X - c)
    uv = np.einsum("nij,nj->ni", K, Xc)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = uv[:, :2] / uv[:, 2:3]
    out[Xc[:, 2] <= 0] = np.nan
    return out


def gt_reprojection(
    point_track: np.ndarray,
    point_image: np.ndarray,
    X_gt: np.ndarray,
    obs_track: np.ndarray,
    obs_image: np.ndarray,
    obs_uv: np.ndarray,
    K: np.ndarray,
    world_from_cam: np.ndarray,
) -> np.ndarray:
    """(N,) the largest distance (px) between the projection of each point's ground-truth point
    X_gt (N, 3) and its track's keypoints in the track's other images (observations: track,
    image (V,), uv (V, 2); K, world_from_cam per image); NaN where the track has no other
    image."""
    order = np.argsort(obs_track, kind="stable")
    t_sorted = obs_track[order]
    lo = np.searchsorted(t_sorted, point_track, "left")
    hi = np.searchsorted(t_sorted, point_track, "right")
    n = np.where(point_track >= 0, hi - lo, 0)  # -1: no track
    # every (point, observation of its track) pair: a track has a few views
    pair_point = np.repeat(np.arange(len(point_track)), n)
    pair_obs = order[np.repeat(lo - np.cumsum(np.r_[0, n[:-1]]), n) + np.arange(n.sum())]
    other = obs_image[pair_obs] != point_image[pair_point]
    pair_point, pair_obs = pair_point[other], pair_obs[other]
    img = obs_image[pair_obs]
    uv = project(X_gt[pair_point], K[img], world_from_cam[img])
    d = np.linalg.norm(uv - obs_uv[pair_obs], axis=1)
    d = np.where(np.isfinite(d), d, np.inf)  # behind a camera that saw it: wrong
    out = np.full(len(point_track), np.nan)
    has = np.zeros(len(point_track), bool)
    has[pair_point] = True
    out[has] = 0.0
    np.maximum.at(out, pair_point, d)
    return out


def classify(
    depth: np.ndarray,
    gt: np.ndarray,
    window_near: np.ndarray,
    reprojection: np.ndarray,
    *,
    tolerance_px: float,
) -> np.ndarray:
    """(N,) the class (CLASSES) of each outlier, None for the points within GROSS or unscored.
    depth, gt (N,); window_near (N,) whether a ground-truth value in the point's window lies
    within GROSS of its depth; reprojection (N,) from gt_reprojection."""
    rel = np.abs(depth - gt) / gt
    out = np.full(len(depth), None, dtype=object)
    bad = np.isfinite(rel) & (rel > GROSS)
    out[bad & np.isnan(reprojection)] = ALONE
    out[bad & ~np.isnan(reprojection) & (reprojection > tolerance_px)] = WRONG
    out[bad & (reprojection <= tolerance_px)] = GEOMETRY
    out[bad & window_near] = EDGE
    return out


def window_near(gt_img: np.ndarray, uv: np.ndarray, depth: np.ndarray, radius: int) -> np.ndarray:
    """(N,) whether any valid ground-truth value of gt_img (H, W; 0 = none) within `radius` px
    of uv (N, 2) lies within GROSS of depth (N,)."""
    H, W = gt_img.shape
    off = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(off, off)
    u = np.clip(np.round(uv[:, 0]).astype(np.int64)[:, None] + du.ravel(), 0, W - 1)
    v = np.clip(np.round(uv[:, 1]).astype(np.int64)[:, None] + dv.ravel(), 0, H - 1)
    vals = gt_img[v, u].astype(np.float64)
    near = (vals > 0) & (np.abs(vals - depth[:, None]) <= GROSS * vals)
    return near.any(axis=1)


def measured_tolerance(depth: np.ndarray, gt: np.ndarray, reprojection: np.ndarray) -> float | None:
    """The distance (px) that tells a right match from a wrong one, measured: the 95th
    percentile of `reprojection` over the points within GROSS (None with fewer than 20)."""
    rel = np.abs(depth - gt) / gt
    good = np.isfinite(rel) & (rel <= GROSS) & np.isfinite(reprojection)
    return float(np.percentile(reprojection[good], 95)) if good.sum() >= 20 else None


def edge_chance(gt_img: np.ndarray, uv: np.ndarray, depth: np.ndarray, gt: np.ndarray, radius: int):
    """(N,) window_near for a depth as far again from the ground truth gt (N,): depth times
    EDGE_CHANCE_SCALE where it is nearer than gt, divided by it where farther. The share of
    outliers it flags is how often the edge class would find an agreeing value by chance."""
    with np.errstate(invalid="ignore"):
        scale = np.where(depth < gt, EDGE_CHANCE_SCALE, 1.0 / EDGE_CHANCE_SCALE)
    return window_near(gt_img, uv, depth * scale, radius)


def cause_table(
    depth: np.ndarray,
    gt: np.ndarray,
    near: np.ndarray,
    reprojection: np.ndarray,
    *,
    chance: np.ndarray | None = None,
    edge_radius: int | None = None,
) -> dict:
    """pseudo_eval.json's `outliers.by_cause`: the measured tolerance (px), per class the
    outliers and their share of all outliers, the share of the scored points off by more than
    GROSS once the edge class is left out, and with `chance` (N,) (edge_chance) the edge class's
    chance level. Inputs (N,) as classify's; edge_radius the window `near` was looked up in."""
    tolerance = measured_tolerance(depth, gt, reprojection)
    if tolerance is None:
        return {"tolerance_px": None, "classes": {}}
    cls = classify(depth, gt, near, reprojection, tolerance_px=tolerance)
    outlier = cls != None  # noqa: E711 (an object array)
    bad = int(outlier.sum())
    scored = int(np.isfinite(np.abs(depth - gt) / gt).sum())
    out = {
        "tolerance_px": tolerance,
        "edge_radius_px": edge_radius,
        "classes": {
            c: {"outliers": int((cls == c).sum()), "share": float((cls == c).sum()) / bad}
            for c in CLASSES
            if bad
        },
        "share_of_scored_without_edge": float((outlier & (cls != EDGE)).sum()) / scored
        if scored
        else None,
    }
    if chance is not None and bad:
        out["edge_chance_share"] = float((chance & outlier).sum()) / bad
    return out


class TrackViews:
    """Every image of a scene with its written points (track, uv) and the pose triangulate
    used (the manifest's world pose, else the rig's, turned by `rotations` (C, 3, 3)), added
    image by image (`add`); then each image's points' gt_reprojection (`reprojection`).
    Classes pinhole scenes with tracks only (`ok`)."""

    def __init__(self, m, rotations: np.ndarray):
        self.m, self.R = m, rotations
        self.ok = all(c.lens.is_pinhole for c in m.cameras.values())
        self.K, self.pose, self.uv, self.track = [], [], [], []
        self._all = None

    def add(self, frame, name: str, pts: dict) -> int:
        """Add one image's points (read_pseudo_depth's dict); its index."""
        cam = self.m.cameras[name]
        W = frame.world_from_camera(cam)
        W = (cam.rig_from_cam if W is None else W).copy()
        W[:3, :3] = W[:3, :3] @ self.R[self.m.ring.index(name)]
        self.K.append(cam.K)
        self.pose.append(W)
        self.uv.append(np.asarray(pts["uv"], np.float64))
        self.ok &= pts.get("track") is not None
        self.track.append(pts.get("track"))
        self._all = None
        return len(self.K) - 1

    def reprojection(self, image: int, gt: np.ndarray) -> np.ndarray:
        """(N,) gt_reprojection of image `image`'s points at their ground truth gt (N,; NaN
        where there is none)."""
        if self._all is None:
            n = [len(u) for u in self.uv]
            self._all = (
                np.concatenate(self.track),
                np.repeat(np.arange(len(n)), n),
                np.concatenate(self.uv),
                np.array(self.K),
                np.array(self.pose),
            )
        track, img, uv, K, pose = self._all
        got = np.flatnonzero(np.isfinite(gt))
        out = np.full(len(gt), np.nan)
        X = lift(self.uv[image][got], gt[got], K[image], pose[image])
        own = self.track[image][got]
        out[got] = gt_reprojection(own, np.full(len(got), image), X, track, img, uv, K, pose)
        return out
