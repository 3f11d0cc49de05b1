"""Which model of the rig's error explains a scene: calibrate's per-camera rotations against one
rotation of the whole rig and against per-camera trigger-time offsets, each fitted to the same
matches and scored on the same held-out check (`explained.models` in calibration.json).

- `per-camera rotations` (3 parameters a camera): calibrate's own fit.
- `rig rotation` (3): one rotation of every camera about its own centre, the same in the rig
  frame (cameras mounted right among themselves, the rig turned against the poses).
- `trigger offsets` (1 a camera): each camera fires dt_c after its pose's time; its pose moves
  along its own trajectory by dt_c (the camera's motion to its next frame, or from its previous
  one, scaled by dt_c / frame period). A rig that does not move cannot show it.

The verdict is the model with the fewest parameters whose held-out spread is within 5% of the
best one's; without a check that sees depth the held-out spread is that of the spatial
matches, which the report says.
"""

from __future__ import annotations

import numpy as np

from ..geometry import rotation_matrices
from ..tracks import SampsonResiduals, SceneGraph, rotate_cameras
from .evidence import SAME_PLACE, ring_baseline
from .track_problem import TrackProblem, multi_view, renumber

TIMING = "trigger offsets"  # the model of a timing error
TIE = 1.05  # held-out spreads within 5% of the best count as explaining the scene as well
MAX_EDGES = 4000  # matches each model is fitted to
MAX_TRACKS = 5000  # multi-view tracks the time model's adjustment is fitted to
MIN_TRACKS = 50  # fewer: the time model is the Sampson fit's trigger offsets alone


def rig_rotation_poses(g: SceneGraph, rig_from_cam: np.ndarray, q: np.ndarray) -> np.ndarray:
    """world_from_cam with every camera turned by the rig-frame rotation vector q (3,)."""
    R = rig_from_cam[:, :3, :3]
    # the same turn, in each camera's frame
    per_cam = np.swapaxes(R, 1, 2) @ rotation_matrices(q[None])[0] @ R
    return rotate_cameras(g.world_from_cam, g.camera, per_cam)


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


def compare_models(
    g: SceneGraph,
    rig_from_cam: np.ndarray,
    fit: np.ndarray,
    check,
    per_camera: np.ndarray,
    *,
    loss_scale: float,
    frame_period_s: float | None,
    tracks: tuple[np.ndarray, np.ndarray] | None = None,
    heights: np.ndarray | None = None,
) -> dict:
    """Fit the rig rotation and the time model to the `fit` edges (and the time model's
    rolling shutter to the fit `tracks`: (track (M,), positions (I,))) and score every model,
    with the given calibration, on `check` (verify.HeldOut). heights: (C,) image rows."""
    C = rig_from_cam.shape[0]
    # a few thousand matches pin down 3 or C parameters; the check is the held-out set
    if len(fit) > MAX_EDGES:
        fit = fit[np.sort(np.random.default_rng(0).choice(len(fit), MAX_EDGES, replace=False))]
    sampson = SampsonResiduals(g, fit)
    q = _robust_fit(
        lambda q: sampson(rig_rotation_poses(g, rig_from_cam, q)), 3, np.radians(5.0), loss_scale
    )
    models = {
        "given calibration": (0, g.world_from_cam, {}),
        "rig rotation": (
            3,
            rig_rotation_poses(g, rig_from_cam, q),
            {"rotvec_rig": q.tolist(), "degrees": float(np.degrees(np.linalg.norm(q)))},
        ),
        "per-camera rotations": (
            3 * C,
            rotate_cameras(g.world_from_cam, g.camera, rotation_matrices(per_camera)),
            {},
        ),
    }
    motion = camera_motion(g)
    moved = float(np.median(np.linalg.norm(motion[1], axis=1)))
    if moved > SAME_PLACE * ring_baseline(g):  # a car that stands moves its cameras along nothing
        dt = _robust_fit(lambda d: sampson(trigger_poses(g, motion, d)), C, 0.5, loss_scale)
        models[TIMING] = _time_model(
            g, motion, dt, tracks, heights, loss_scale=loss_scale, frame_period_s=frame_period_s
        )
    out = {}
    for name, (k, poses, extra) in models.items():
        out[name] = {
            "parameters": k,
            "held_out_spread_px": _num(_held_out(check, poses)),
            "fit_spread_px": _num(_spread(sampson(_per_image(poses)))),
            **extra,
        }
    return {
        "models": out,
        "verdict": _verdict(out),
        "measured_on": check.kind,
        "camera_moved_m_per_frame": moved,
        **({} if TIMING in models else {TIMING: "not fitted: the rig does not move"}),
    }


def _verdict(out: dict) -> str | None:
    """The model with the fewest parameters whose held-out spread is within TIE of the best."""
    scored = {
        n: v["held_out_spread_px"] for n, v in out.items() if v["held_out_spread_px"] is not None
    }
    if not scored:
        return None
    best = min(scored.values())
    return min(
        (n for n, v in scored.items() if v <= TIE * best), key=lambda n: out[n]["parameters"]
    )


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


def _time_model(g, motion, dt, tracks, heights, *, loss_scale, frame_period_s) -> tuple:
    """(parameters, TimedPoses, report) of the time model: the trigger offsets dt (C,) of the
    Sampson fit, then, given fit tracks that see depth, the offsets and one rolling shutter's
    readout adjusted on their reprojection errors (as calibrate refines its rotations)."""
    C = len(dt)
    readout, n_tracks = 0.0, 0
    start = trigger_poses(g, motion, dt)
    problem = None if tracks is None else _fit_problem(g, tracks, start, 4 * loss_scale)
    if problem is not None:
        n_tracks = int(problem.track.max()) + 1
        lim = np.append(np.full(C, 0.5), 1.0)  # trigger offsets +-half a period, a readout of 1

        def fun(p):
            Rw, c = timed_views(problem, motion, p[:C], p[C], heights)
            return problem.residuals(Rw, c)

        p = _robust_fit(fun, C + 1, lim, loss_scale, x0=np.append(np.clip(dt, -0.49, 0.49), 0))
        dt, readout = p[:C], float(p[C])
    extra = {"dt_frames": dt.tolist(), "readout_frames": readout, "tracks": n_tracks}
    if frame_period_s:
        extra["dt_ms"] = (1000.0 * frame_period_s * dt).tolist()
        extra["readout_ms"] = 1000.0 * frame_period_s * readout
    k = C + (problem is not None)
    return k, TimedPoses(g, motion, dt, readout, heights), extra


def _fit_problem(g, tracks, poses, max_error: float) -> TrackProblem | None:
    """The fit tracks that see depth and fit `poses` within max_error px, as a TrackProblem;
    None with fewer than MIN_TRACKS (a handful would let the readout follow their noise)."""
    track, pos = tracks
    pts, good, misfit = multi_view(g, track, poses, pos, max_error)
    ids = np.flatnonzero(good & ~misfit)
    if len(ids) < MIN_TRACKS:
        return None
    if len(ids) > MAX_TRACKS:
        ids = np.sort(np.random.default_rng(0).choice(ids, MAX_TRACKS, replace=False))
    problem = TrackProblem(g, renumber(track, ids, len(pts.X)))
    return problem.weigh(poses[problem.img, :3, :3], poses[problem.img, :3, 3])


def _per_image(poses) -> np.ndarray:
    return poses.image_poses() if isinstance(poses, TimedPoses) else poses


def _held_out(check, poses) -> float:
    """The held-out spread (px) of a model's poses: per view where the check has tracks that
    see depth (a rolling shutter moves each row), else the check's own per-image one."""
    problem = check.problem()
    if problem is None:
        return check.spread_of(_per_image(poses))
    views = (
        poses.of(problem)
        if isinstance(poses, TimedPoses)
        else (poses[problem.img, :3, :3], poses[problem.img, :3, 3])
    )
    r = problem.residuals(*views).reshape(-1, 2)
    return _spread(np.linalg.norm(r, axis=1))


def _robust_fit(fun, n: int, lim, loss_scale: float, x0=None) -> np.ndarray:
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


def _spread(r: np.ndarray) -> float:
    from ..robust import robust_spread

    return robust_spread(np.abs(r))


def _num(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None
