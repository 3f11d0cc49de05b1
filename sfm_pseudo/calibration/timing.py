"""The time model of a rig's error: camera c fires dt_c after its pose's time, and a rolling
shutter reads row v at dt_c + readout (v / H - 1/2); each view's pose moves along its camera's
own trajectory by that time. `fit_time_model` fits it for models.compare_models (the trigger
offsets by their Sampson fit, then offsets and readout on the fit tracks' reprojection errors,
as calibrate refines its rotations); `decide_timing` applies the offsets under the rotations'
rule, and triangulate moves each image by them (`trigger_poses`).

Shapes: I images, O observations of tracks, C ring cameras. Times in frame periods.
"""

from __future__ import annotations

import numpy as np

from ..geometry import rotation_matrices
from ..tracks import SceneGraph
from .evidence import num
from .track_problem import TrackProblem, fit_problem, robust_fit

TIMING = "trigger offsets"  # the model of a timing error
MAX_TRACKS = 5000  # multi-view tracks the time model's adjustment is fitted to
MIN_TRACKS = 50  # fewer: the time model is the Sampson fit's trigger offsets alone


def camera_motion(g: SceneGraph) -> tuple[np.ndarray, np.ndarray]:
    """Per image, its camera's motion over one frame period: (rotation vectors (I, 3), translations
    (I, 3)) of W_next W^-1 (world frame), from the camera's previous frame (negated) for its last
    frame; zeros for a camera seen in one frame only."""
    from scipy.spatial.transform import Rotation

    I = g.n_images
    rv, t = np.zeros((I, 3)), np.zeros((I, 3))
    for i in range(I):
        sign, j = 1, g.image_index(int(g.frame[i]) + 1, int(g.camera[i]))
        if j < 0:
            sign, j = -1, g.image_index(int(g.frame[i]) - 1, int(g.camera[i]))
        if j < 0:
            continue
        M = g.world_from_cam[j] @ np.linalg.inv(g.world_from_cam[i])
        if sign < 0:  # the motion from the previous frame to this one: M's inverse
            M = np.linalg.inv(M)
        rv[i], t[i] = Rotation.from_matrix(M[:3, :3]).as_rotvec(), M[:3, 3]
    return rv, t


def trigger_poses(
    g: SceneGraph, motion: tuple[np.ndarray, np.ndarray], dt: np.ndarray
) -> np.ndarray:
    """world_from_cam with camera c's pose moved by dt[c] frame periods along its motion."""
    rv, t = motion
    s = dt[g.camera][:, None]
    D = np.repeat(np.eye(4)[None], g.n_images, 0)
    D[:, :3, :3] = rotation_matrices(s * rv)
    D[:, :3, 3] = s * t
    return D @ g.world_from_cam


class TimedPoses:
    """Each view's pose under the time model: its camera moved along its trajectory by
    s = dt[camera] + readout (row / height - 1/2) frame periods (a rolling shutter reads its
    middle row at the trigger time). Per image (the poses of `trigger_poses`) with readout 0."""

    def __init__(self, g, motion, dt: np.ndarray, readout: float = 0.0, heights=None):
        self.g, self.motion, self.dt, self.readout, self.heights = g, motion, dt, readout, heights

    def image_poses(self) -> np.ndarray:
        return trigger_poses(self.g, self.motion, self.dt)

    def of(self, problem: TrackProblem) -> tuple[np.ndarray, np.ndarray]:
        """(Rw (O, 3, 3), c (O, 3)) of the problem's views."""
        return timed_views(problem, self.motion, self.dt, self.readout, self.heights)


def timed_views(problem: TrackProblem, motion, dt, readout: float, heights):
    """(Rw (O, 3, 3), c (O, 3)): the views of `problem` under the time model (`TimedPoses`)."""
    rv, t = motion
    s = dt[problem.cam]
    if readout and heights is not None:
        s = s + readout * (problem.row / heights[problem.cam] - 0.5)
    D = rotation_matrices(s[:, None] * rv[problem.img])
    return D @ problem.R0, np.einsum("oij,oj->oi", D, problem.c) + s[:, None] * t[problem.img]


def fit_time_model(g, motion, dt, tracks, heights, *, loss_scale, frame_period_s) -> tuple:
    """(parameters, TimedPoses, report) of the time model (models.compare_models): the trigger
    offsets dt (C,) of the Sampson fit, then, given fit tracks that see depth, the offsets and
    one rolling shutter's readout adjusted on their reprojection errors (as calibrate refines
    its rotations)."""
    C = len(dt)
    readout, n_tracks = 0.0, 0
    start = trigger_poses(g, motion, dt)
    problem = None
    if tracks is not None:  # a handful of tracks would let the readout follow their noise
        problem, _ = fit_problem(
            g, tracks[0], start, tracks[1], max_error=4 * loss_scale, max_tracks=MAX_TRACKS,
            min_tracks=MIN_TRACKS, rng=np.random.default_rng(0),
        )  # fmt: skip
    if problem is not None:
        n_tracks = int(problem.track.max()) + 1
        lim = np.append(np.full(C, 0.5), 1.0)  # trigger offsets +-half a period, a readout of 1

        def fun(p):
            Rw, c = timed_views(problem, motion, p[:C], p[C], heights)
            return problem.residuals(Rw, c)

        p = robust_fit(fun, C + 1, lim, loss_scale, x0=np.append(np.clip(dt, -0.49, 0.49), 0))
        dt, readout = p[:C], float(p[C])
    extra = {"dt_frames": dt.tolist(), "readout_frames": readout, "tracks": n_tracks}
    if frame_period_s:
        extra["dt_ms"] = (1000.0 * frame_period_s * dt).tolist()
        extra["readout_ms"] = 1000.0 * frame_period_s * readout
    k = C + (problem is not None)
    return k, TimedPoses(g, motion, dt, readout, heights), extra


def decide_timing(g: SceneGraph, check, timing: dict, cfg, notes: list[str]) -> dict:
    """Whether the time model's trigger offsets are applied (`timing` its explained.models
    entry): under the rotations' rule, when the held-out tracks that see depth prefer each
    image moved along its camera's trajectory by its offset to the stated poses (the paired
    sign test at `chi2_quantile`), and no offset sits at its bound of half a frame period. The
    rolling shutter's readout is reported, not applied: triangulate places whole images."""
    from scipy.special import ndtri  # the normal quantile, without scipy.stats' 0.5 s import

    dt = np.asarray(timing["dt_frames"], np.float64)
    threshold = float(ndtri(cfg.chi2_quantile))
    z = (
        check.prefers(trigger_poses(g, camera_motion(g), dt), g.world_from_cam)
        if check.sees_depth
        else float("nan")
    )
    bound = bool(np.abs(dt).max(initial=0) >= 0.49)
    applied = bool(np.isfinite(z) and z > threshold and not bound)
    out = {
        "applied": applied,
        "dt_frames": dt.tolist(),
        "held_out_z": num(z),
        "held_out_z_threshold": threshold,
        "readout_frames": timing.get("readout_frames", 0.0),
        "readout_applied": False,
    }
    if "dt_ms" in timing:
        out["dt_ms"] = timing["dt_ms"]
    if applied:
        notes.append(
            "the time model's trigger offsets are applied (each image moved along its camera's "
            f"trajectory; held-out sign test z = {z:.1f}), its rolling-shutter readout is not"
        )
    else:
        why = (
            "an offset reached half a frame period"
            if bound
            else (
                f"the held-out tracks do not prefer them (z = {z:.1f}, needs {threshold:.2f})"
                if np.isfinite(z)
                else "no held-out track sees depth"
            )
        )
        notes.append(f"the time model's trigger offsets are not applied: {why}")
    return out
