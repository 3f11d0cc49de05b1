"""The reprojection bundle adjustment of a scene's multi-view tracks with the points eliminated:
their residuals as a function of where each view's camera was. calibrate's rotations
(`fit.refine_tracks`: each camera turned about its centre) and the time model (`models`:
each view's camera moved along its trajectory by when it fired and read its row) are both
judged by it, so that neither model is scored on evidence the other never saw.

Shapes: O observations (the tracks' nodes), T tracks, C ring cameras.
"""

from __future__ import annotations

import numpy as np

from ..geometry import rotation_matrices, solve_normal
from ..robust import robust_spread
from ..tracks import SceneGraph, TrackPoints, triangulate_tracks
from .evidence import distinct_positions

MIN_ANGLE_DEG = 1.0  # a track's widest ray angle: narrower ones flip through infinity


class TrackProblem:
    """Reprojection residuals of the tracks of `track` (M,) (-1: in none) under per-view poses.

    Rays are fixed in each camera's frame; the poses (Rw (O, 3, 3) world_from_cam rotations,
    c (O, 3) centres) place them, the points are re-triangulated (weighted midpoint, weights
    from the poses the problem starts at) and the residual is the projection error in every
    view. `row` (O,) is each view's raw image row, for a rolling shutter's line time."""

    def __init__(self, g: SceneGraph, track: np.ndarray):
        node = np.flatnonzero(track >= 0)
        node = node[np.argsort(track[node], kind="stable")]
        self.track = track[node]
        self.starts = np.searchsorted(self.track, np.arange(int(self.track.max()) + 1))
        self.img = g.image[node]
        self.cam = g.camera[self.img]
        self.R0 = g.world_from_cam[self.img, :3, :3]
        self.c = g.world_from_cam[self.img, :3, 3]
        K = g.K[self.img]
        self.f = K[:, [0, 1], [0, 1]]
        self.pp = K[:, [0, 1], [2, 2]]
        self.uv = g.uv[node]
        self.row = g.raw_uv[node, 1]
        self.rays = np.concatenate([(self.uv - self.pp) / self.f, np.ones((len(node), 1))], 1)
        self.w = np.ones(len(node))

    def weigh(self, Rw: np.ndarray, c: np.ndarray) -> TrackProblem:
        """Fix the triangulation's weights, (f / r)^2, at these poses; returns self."""
        self.w = np.ones(len(self.track))
        X = self.points(Rw, c)
        self.w = (self.f[:, 0] / np.maximum(np.linalg.norm(X[self.track] - c, axis=1), 1e-3)) ** 2
        return self

    def rotated(self, rotvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The poses with camera k turned about its centre by rotvec[k] (C, 3), camera frame."""
        return self.R0 @ rotation_matrices(rotvec)[self.cam], self.c

    def points(self, Rw: np.ndarray, c: np.ndarray) -> np.ndarray:
        """(T, 3) every track's point under the poses."""
        d = np.einsum("oij,oj->oi", Rw, self.rays)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        P = (np.eye(3) - d[:, :, None] * d[:, None, :]) * self.w[:, None, None]
        A = np.add.reduceat(P, self.starts, axis=0)
        b = np.add.reduceat(np.einsum("oij,oj->oi", P, c), self.starts, axis=0)
        return solve_normal(A, b)

    def residuals(self, Rw: np.ndarray, c: np.ndarray) -> np.ndarray:
        """(2 O,) px: each view's reprojection error of its track's point."""
        X = self.points(Rw, c)
        Xc = np.einsum("oji,oj->oi", Rw, X[self.track] - c)
        z = Xc[:, 2:3]
        with np.errstate(divide="ignore", invalid="ignore"):
            res = self.f * Xc[:, :2] / np.maximum(z, 1e-3) + self.pp - self.uv
        return res.ravel()


def information(fun, x: np.ndarray, scale: float, step: float = 1e-5) -> np.ndarray:
    """(n, n) Gauss-Newton information of the parameters x (n,) of the residuals fun(x): J^T W J
    over the residuals' robust spread squared, W the Cauchy weights at `scale` px (forward
    differences, as the adjustments' own Jacobian)."""
    r = fun(x)
    J = np.stack([(fun(x + step * e) - r) / step for e in np.eye(len(x))], 1)
    ok = np.isfinite(r) & np.isfinite(J).all(1)
    w = 1.0 / (1.0 + (r[ok] / scale) ** 2)
    return (J[ok] * w[:, None]).T @ J[ok] / robust_spread(np.abs(r[ok])) ** 2


def multi_view(
    g: SceneGraph, track: np.ndarray, poses: np.ndarray, pos: np.ndarray, max_error: float
) -> tuple[TrackPoints, np.ndarray, np.ndarray]:
    """The tracks of `track` (M,) triangulated under poses (I, 4, 4); which of them see depth
    (seen from 3+ positions `pos` (I,), from 2+ cameras, at a ray angle of MIN_ANGLE_DEG or
    more) and which misfit (a view off by over max_error px): (points, good (T,), misfit (T,))."""
    pts = triangulate_tracks(g, track, poses)
    good = (
        (distinct_positions(g, track, pos) >= 3) & (pts.angle >= MIN_ANGLE_DEG) & (pts.cameras >= 2)
    )
    misfit = np.zeros(len(pts.X), bool)
    np.logical_or.at(misfit, pts.track, pts.error > max_error)
    return pts, good, misfit


def fit_problem(
    g: SceneGraph,
    track: np.ndarray,
    poses: np.ndarray,
    pos: np.ndarray,
    *,
    max_error: float,
    max_tracks: int,
    min_tracks: int,
    rng: np.random.Generator,
) -> tuple[TrackProblem | None, tuple[TrackPoints, np.ndarray, np.ndarray]]:
    """The tracks of `track` that see depth and fit `poses` (I, 4, 4) within max_error px
    (`multi_view`; max_tracks of them at most, drawn by rng) as a TrackProblem weighted at those
    poses, None with fewer than min_tracks; and multi_view's (points, good, misfit)."""
    pts, good, misfit = multi_view(g, track, poses, pos, max_error)
    ids = np.flatnonzero(good & ~misfit)
    if len(ids) < min_tracks:
        return None, (pts, good, misfit)
    if len(ids) > max_tracks:
        ids = np.sort(rng.choice(ids, max_tracks, replace=False))
    problem = TrackProblem(g, renumber(track, ids, len(pts.X)))
    return problem.weigh(poses[problem.img, :3, :3], poses[problem.img, :3, 3]), (pts, good, misfit)


def renumber(track: np.ndarray, ids: np.ndarray, n_tracks: int) -> np.ndarray:
    """(M,) the nodes of the tracks ids (K,) numbered 0..K-1 in that order, every other -1."""
    lut = np.full(n_tracks + 1, -1)
    lut[ids] = np.arange(len(ids))
    return np.where(track >= 0, lut[track], -1)


def robust_fit(fun, n: int, lim, loss_scale: float, x0=None) -> np.ndarray:
    """The n parameters, within +-lim, that minimise fun's residuals under a Cauchy loss, from
    x0 (zeros)."""
    from scipy.optimize import least_squares

    sol = least_squares(
        fun,
        np.zeros(n) if x0 is None else x0,
        loss="cauchy",
        f_scale=loss_scale,
        bounds=(-lim, lim),
        x_scale=1e-3,
        diff_step=1e-4,
        max_nfev=40,
        ftol=1e-6,
        xtol=1e-6,
    )
    return sol.x
