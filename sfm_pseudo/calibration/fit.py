"""The fit: a re-orientation of each camera about its own centre (world poses and camera
centres fixed, points eliminated): a robust least squares of the Sampson errors of every
spatial and temporal match of a consistent track (`fit_rotations`), then the reprojection
adjustment of the multi-view tracks, each re-triangulated in closed form at every step
(`refine_tracks`); along a direction that pairs and tracks together barely measure, its move is
kept only if the held-out tracks prefer it.

Shapes: C ring cameras, E edges.
"""

from __future__ import annotations

import numpy as np

from ..config import CalibrateConfig
from ..errors import InputError
from ..manifest import Manifest
from ..robust import robust_spread
from ..tracks import SampsonResiduals, SceneGraph
from .evidence import corrected_poses, num
from .held_out import HeldOut
from .track_problem import TrackProblem, fit_problem, information


def _objective(
    g: SceneGraph, sampson: SampsonResiduals, cfg: CalibrateConfig, scale: float, C: int
):
    """(fun, jac) of the robust Sampson fit over the 3C corrections, with the prior in units of
    the loss scale (so that it weighs like one inlier residual per axis)."""
    prior = 1.0 / np.radians(cfg.prior_deg)

    def fun(p):
        return np.concatenate([sampson(corrected_poses(g, p.reshape(C, 3))), scale * prior * p])

    def jac(p):
        # d/d delta of the re-orientation; at these angles (<= a few degrees) the rotation
        # vector's own Jacobian is the identity to 1%, and it leaves the optimum unchanged.
        return np.vstack(
            [
                sampson.jacobian(corrected_poses(g, p.reshape(C, 3)), C),
                scale * prior * np.eye(3 * C),
            ]
        )

    return fun, jac


def _fit_in(
    g: SceneGraph,
    edges: np.ndarray,
    basis: np.ndarray,
    cfg: CalibrateConfig,
    x0: np.ndarray | None = None,
) -> np.ndarray:
    """The robust Sampson fit restricted to the span of `basis` (3C, k); returns (C, 3)."""
    from scipy.optimize import least_squares

    C = basis.shape[0] // 3
    lim = np.radians(cfg.max_rotation_deg)
    fun, jac = _objective(g, SampsonResiduals(g, edges), cfg, cfg.loss_scales[-1], C)
    y0 = np.zeros(basis.shape[1]) if x0 is None else basis.T @ x0.ravel()
    sol = least_squares(
        lambda y: fun(basis @ y),
        y0,
        jac=lambda y: jac(basis @ y) @ basis,
        loss="cauchy",
        f_scale=cfg.loss_scales[-1],
        x_scale=1e-3,
        max_nfev=100,
        ftol=1e-6,
        xtol=1e-6,
    )
    return np.clip(basis @ sol.x, -lim, lim).reshape(C, 3)


def fit_rotations(
    g: SceneGraph, edges: np.ndarray, cfg: CalibrateConfig, *, reference: np.ndarray | None = None
) -> tuple[np.ndarray, dict, tuple]:
    """Robust least squares of the Sampson errors of `edges` over 3 rotation parameters a camera
    (but the cameras `reference` (C,) bool, which keep the given calibration).

    The Sampson error is the reprojection error of the optimal two-view point to first order,
    so minimising it over every spatial and temporal match of a track is the bundle adjustment
    with the points eliminated; unlike explicit points it stays smooth when a far point's rays
    turn parallel. Returns (corrections (C, 3), the fit's report, (principal directions (3C,
    3C), their 1-sigma (rad), which are corrected))."""
    # here, not above: a 0.45 s import every command (--help too) paid
    from scipy.optimize import least_squares

    C = int(g.camera.max()) + 1
    lim = np.radians(cfg.max_rotation_deg)
    free = np.eye(3 * C)[:, ~np.repeat(np.zeros(C, bool) if reference is None else reference, 3)]
    y = np.zeros(free.shape[1])
    rounds = []
    sampson = SampsonResiduals(g, edges)
    for scale in cfg.loss_scales:
        fun, jac = _objective(g, sampson, cfg, scale, C)
        sol = least_squares(
            lambda y: fun(free @ y),
            y,
            jac=lambda y: jac(free @ y) @ free,
            loss="cauchy",
            f_scale=scale,
            bounds=(-lim, lim),
            x_scale=1e-3,
            max_nfev=100,
            ftol=1e-6,
            xtol=1e-6,
        )
        y = sol.x
        r = sol.fun[: -3 * C]
        rounds.append(
            {
                "loss_scale_px": scale,
                "evaluations": int(sol.nfev),
                "median_abs_residual_px": float(np.median(np.abs(r))),
            }
        )
    # Correct only what the scene measures: along each principal direction of the 3C
    # corrections, the 1-sigma (residual spread / sqrt(information)) must be at most
    # observable_deg; the other directions stay at the given calibration and the rest is
    # fitted again. With several frames the weak directions are the rig's common rotation
    # about the direction of travel, which no depth depends on. With one frame they are the
    # turns that slide a camera's points along their nearly parallel epipolar lines, which do
    # bias depth: fitted freely they follow the noise, so they move only when the fitted change
    # exceeds `significance` sigma (and then only what is depth-neutral is applied: solve()).
    J = sol.jac[: -3 * C]
    info, axes = np.linalg.eigh(J.T @ J)
    basis, x = free @ axes, free @ y  # (3C, k): the held cameras' rows are zero
    std = robust_spread(np.abs(r)) / np.sqrt(np.maximum(info, 1e-30))
    std_deg = np.degrees(std)
    observed = std_deg <= cfg.observable_deg
    # One frame, or several without temporal matches: the same spatial ring, seen again.
    spatial_only = bool(np.all(g.frame[g.image[edges[:, 0]]] == g.frame[g.image[edges[:, 1]]]))
    if spatial_only:
        observed |= np.abs(np.degrees(basis.T @ x)) >= cfg.significance * std_deg
    if not observed.all():
        x = _fit_in(g, edges, basis[:, observed], cfg, x.reshape(C, 3)).ravel()
    return (
        x.reshape(C, 3),
        {
            "rounds": rounds,
            "matches": int(len(edges)),
            "spatial_only": spatial_only,
            "direction_sigma_deg": sorted(float(v) for v in std_deg),
            "unobserved_directions": int((~observed).sum()),
            "unobserved_sigma_deg": sorted(float(v) for v in std_deg[~observed]),
        },
        (basis, std, observed),
    )


def reference_cameras(m: Manifest, cfg: CalibrateConfig) -> np.ndarray:
    """(C,) bool: the cameras that keep the given calibration (`reference_camera`). InputError
    naming the manifest and the field when the name is not one of its ring's cameras."""
    held = np.array([name == cfg.reference_camera for name in m.ring])
    if cfg.reference_camera and not held.any():
        raise InputError(
            m.file,
            "calibration.reference_camera",
            f"'{cfg.reference_camera}' is not a camera of the ring ({', '.join(m.ring)})",
        )
    return held


def refine_tracks(
    g: SceneGraph,
    track: np.ndarray,
    rotvec: np.ndarray,
    cfg: CalibrateConfig,
    rng: np.random.Generator,
    pos: np.ndarray,
    directions: tuple,
    check: HeldOut,
    reference: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """From the Sampson fit, the reprojection bundle adjustment over the multi-view tracks (3+
    positions, angle >= 1 degree): the trifocal consistency that pairwise epipolar errors see
    only in part; the `reference` cameras (C,) bool keep the given calibration. Returns the
    corrections unchanged when there are too few such tracks.

    Along a direction that the pairs and the tracks together measure only to worse than
    `observable_deg`, the adjustment can walk far on what the rotation model lacks (timing,
    rolling shutter): on DDAD it turned 0.4 degrees a camera into 1.4, one common turn, at the
    same held-out spread. Such directions keep the adjustment's move only when the held-out
    tracks prefer it (a sign test at `chi2_quantile`); otherwise they stay at the fit."""
    from scipy.special import ndtri  # the normal quantile, without scipy.stats' 0.5 s import

    C = rotvec.shape[0]
    problem, (pts, good, misfit) = fit_problem(
        g,
        track,
        corrected_poses(g, rotvec),
        pos,
        max_error=4 * cfg.loss_scales[-1],
        max_tracks=cfg.max_tracks,
        min_tracks=cfg.min_edges // 2,
        rng=rng,
    )
    if problem is None:
        return rotvec, {"tracks": int((good & ~misfit).sum())}
    # The adjustment moves the cameras its tracks see. One they do not see is seen by no
    # held-out track either: no check sees its depth, so it keeps the given calibration.
    seen = np.bincount(problem.cam, minlength=C) > 0
    free = np.repeat(seen & ~(np.zeros(C, bool) if reference is None else reference), 3)
    own = np.eye(3 * C)[:, free]
    # An unseen camera may still be reached by such tracks, each of them off by over 4 px
    # under the fit: then the tracks contradict its fitted correction (DDAD's CAMERA_06).
    rejected = (good & misfit)[pts.track]
    reach = np.unique(np.stack([pts.track, g.camera[g.image[pts.node]]], 1)[rejected], axis=0)
    misfits = np.bincount(reach[:, 1], minlength=C)  # (C,) rejected tracks that reach each
    unseen = np.flatnonzero(~seen)
    info = {
        "tracks": int(problem.track.max()) + 1,
        "unseen_cameras": unseen.tolist(),
        "unseen_fit_deg": np.degrees(np.linalg.norm(rotvec[unseen], axis=1)).tolist(),
        "unseen_misfit_tracks": misfits[unseen].tolist(),
    }
    rotvec = np.where(seen[:, None], rotvec, 0.0)
    full, info["evaluations"] = _adjust(problem, rotvec, own, cfg)
    basis, std, _ = directions
    joint = (basis / std**2) @ basis.T + information(
        lambda x: problem.residuals(*problem.rotated(x.reshape(C, 3))),
        rotvec.ravel(),
        cfg.loss_scales[-1],
    )
    value, axes = np.linalg.eigh(joint[np.ix_(free, free)])
    sigma = 1.0 / np.sqrt(np.maximum(value, 1e-30))  # rad, along each principal direction
    weak = np.degrees(sigma) > cfg.observable_deg
    info["weak_sigma_deg"] = [float(v) for v in np.degrees(sigma[weak])]
    if not weak.any():
        return full, info
    held, nfev = _adjust(problem, rotvec, own @ axes[:, ~weak], cfg)
    info["evaluations"] += nfev
    info["weak_move_deg"] = [
        float(v) for v in np.degrees(axes[:, weak].T @ (full - held).ravel()[free])
    ]
    # only tracks see a weak direction's depth: the matches' Sampson errors are blind to it
    z = check.preference(full, held) if check.sees_depth else float("nan")
    info["weak_preferred_z"] = num(z)
    keep = bool(np.isfinite(z) and z > ndtri(cfg.chi2_quantile))
    info["weak_part"] = "adjusted" if keep else "held at the fit"
    return (full if keep else held), info


def _adjust(
    problem: TrackProblem, x0: np.ndarray, basis: np.ndarray, cfg: CalibrateConfig
) -> tuple[np.ndarray, int]:
    """The robust reprojection adjustment from x0 (C, 3) within the span of basis (3C, k)."""
    # here, not above: a 0.45 s import every command (--help too) paid
    from scipy.optimize import least_squares

    C = x0.shape[0]
    prior = 1.0 / np.radians(cfg.prior_deg)
    lim = np.radians(cfg.max_rotation_deg)
    scale = cfg.loss_scales[-1]

    def fun(y):
        p = x0.ravel() + basis @ y
        r = problem.residuals(*problem.rotated(p.reshape(C, 3)))
        return np.concatenate([r, scale * prior * p])

    sol = least_squares(
        fun,
        np.zeros(basis.shape[1]),
        loss="cauchy",
        f_scale=scale,
        x_scale=1e-3,
        diff_step=1e-5,
        max_nfev=30,
        ftol=1e-8,
        xtol=1e-8,
    )
    return np.clip(x0.ravel() + basis @ sol.x, -lim, lim).reshape(C, 3), int(sol.nfev)
