"""Which model of the rig's error explains a scene: calibrate's per-camera rotations against one
rotation of the whole rig and against per-camera trigger-time offsets, each fitted to the same
matches and scored on the same held-out check (`explained.models` in calibration.json).

- `per-camera rotations` (3 parameters a camera): calibrate's own fit.
- `rig rotation` (3): one rotation of every camera about its own centre, the same in the rig
  frame (cameras mounted right among themselves, the rig turned against the poses).
- `trigger offsets`, the time model (1 a camera and a rolling shutter's readout, `timing.py`):
  each camera fires dt_c after its pose's time, each row later by its share of the readout;
  its pose moves along its own trajectory by that time (the camera's motion to its next frame,
  or from its previous one). A rig that does not move cannot show it.

The verdict is the model with the fewest parameters whose held-out spread is within 5% of the
best one's; without a check that sees depth the held-out spread is that of the spatial
matches, which the report says.
"""

from __future__ import annotations

import numpy as np

from ..geometry import rotation_matrices
from ..tracks import SampsonResiduals, SceneGraph, rotate_cameras
from .evidence import SAME_PLACE, ring_baseline
from .timing import TIMING, TimedPoses, camera_motion, fit_time_model, trigger_poses
from .track_problem import robust_fit

TIE = 1.05  # held-out spreads within 5% of the best count as explaining the scene as well
MAX_EDGES = 4000  # matches each model is fitted to


def rig_rotation_poses(g: SceneGraph, rig_from_cam: np.ndarray, q: np.ndarray) -> np.ndarray:
    """world_from_cam with every camera turned by the rig-frame rotation vector q (3,)."""
    R = rig_from_cam[:, :3, :3]
    # the same turn, in each camera's frame
    per_cam = np.swapaxes(R, 1, 2) @ rotation_matrices(q[None])[0] @ R
    return rotate_cameras(g.world_from_cam, g.camera, per_cam)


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
    q = robust_fit(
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
        dt = robust_fit(lambda d: sampson(trigger_poses(g, motion, d)), C, 0.5, loss_scale)
        models[TIMING] = fit_time_model(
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


def _spread(r: np.ndarray) -> float:
    from ..robust import robust_spread

    return robust_spread(np.abs(r))


def _num(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None
