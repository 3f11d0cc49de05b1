"""What the fit did not see: the tracks (or, without tracks that see depth, the spatial
matches) held out of calibrate's fit, and their residual spread under a correction
(`verify.decide`, `models.compare_models`).

Shapes: I images, M nodes, C ring cameras.
"""

from __future__ import annotations

import numpy as np

from ..robust import robust_spread
from ..tracks import SampsonResiduals, SceneGraph, triangulate_tracks
from .evidence import corrected_poses, distinct_positions
from .track_problem import TrackProblem, renumber


class HeldOut:
    """The residual spread (px) of what was held out of the fit, under a correction: the
    reprojection errors of the held-out tracks seen from 3+ positions (they see depth) when
    there are min_tracks of them, else the Sampson errors of the held-out spatial matches."""

    def __init__(
        self,
        g: SceneGraph,
        track: np.ndarray,
        spatial: np.ndarray,
        min_tracks: int,
        pos: np.ndarray,
    ):
        self.g, self.spatial = g, spatial
        pts = triangulate_tracks(g, track, g.world_from_cam)
        multi = np.flatnonzero((distinct_positions(g, track, pos) >= 3) & (pts.cameras >= 2))
        self.track = None
        if len(multi) >= min_tracks:
            self.track = renumber(track, multi, len(pts.X))
        self.sees_depth = self.track is not None
        self.kind = "multi-view tracks" if self.sees_depth else "spatial matches"
        self._problem = None

    def problem(self) -> TrackProblem | None:
        """The held-out tracks that see depth as a TrackProblem (weights at the given poses),
        for models whose poses differ view by view; None without such tracks."""
        if self._problem is None and self.track is not None:
            p = TrackProblem(self.g, self.track)
            self._problem = p.weigh(self.g.world_from_cam[p.img, :3, :3], p.c)
        return self._problem

    def spread(self, rotvec: np.ndarray) -> float:
        return self.spread_of(corrected_poses(self.g, rotvec))

    def preference(self, a: np.ndarray, b: np.ndarray) -> float:
        """Sign test, as a z-score, that correction a fits what was held out better than b:
        each held-out track's RMS reprojection error or, without such tracks, each held-out
        spatial match's Sampson error (ties left out). NaN with nothing held out."""
        return self.prefers(corrected_poses(self.g, a), corrected_poses(self.g, b))

    def prefers(self, a: np.ndarray, b: np.ndarray) -> float:
        """The sign test of `preference` between two sets of poses (I, 4, 4)."""
        ea, eb = self._errors(a), self._errors(b)
        both = np.isfinite(ea) & np.isfinite(eb)
        d = ea[both] - eb[both]
        d = d[d != 0]
        if not len(d):
            return 0.0 if both.any() else float("nan")
        return float(((d < 0).sum() - len(d) / 2) / np.sqrt(len(d) / 4))

    def _errors(self, poses: np.ndarray) -> np.ndarray:
        if self.track is None:
            return np.abs(SampsonResiduals(self.g, self.spatial)(poses))
        pts = triangulate_tracks(self.g, self.track, poses)
        e2 = np.where(pts.depth > 0, pts.error**2, np.inf)
        return np.sqrt(np.bincount(pts.track, e2, len(pts.X)) / np.maximum(pts.views, 1))

    def spread_of(self, poses: np.ndarray) -> float:
        if self.track is not None:
            pts = triangulate_tracks(self.g, self.track, poses)
            return robust_spread(np.where(pts.depth > 0, pts.error, np.inf))
        if not len(self.spatial):
            return float("nan")
        return robust_spread(np.abs(SampsonResiduals(self.g, self.spatial)(poses)))
