"""The no-harm decision: whether a fitted correction may be applied (docs/pipeline.md).

The correction is checked on tracks held out of the fit (`split_tracks`, `held_out.HeldOut`): it is
applied only when they prefer it to the given calibration by a paired sign test, when it is
significant against the matching noise and inside its bound, and, where no check in the scene
sees depth, only its depth-neutral part, when re-triangulating the held-out matches leaves each
ring pair's depths where they were (`depth_neutral`, `depth_change`).

Shapes: I images, E edges, C ring cameras, N nodes (keypoints).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import CalibrateConfig
from ..manifest import Manifest
from ..robust import robust_spread
from ..tracks import (
    SPATIAL,
    SampsonResiduals,
    SceneGraph,
    connected_tracks,
)
from .evidence import (
    corrected_poses,
    depth_jacobian,
    depth_sensitivity,
    edge_depths,
    kinds_agreement,
    num,
)
from .held_out import HeldOut
from .report import pair_health
from .timing import TIMING


@dataclass(frozen=True)
class Split:
    """The matches that fit the correction and the held-out tracks that check it. fit: (F,)
    edge indices (every kind, `max_edges` at most); test: (E,) spatial edge indices of the
    held-out tracks; fit_track, held_track: (N,) each node's track, -1 outside that side."""

    fit: np.ndarray
    test: np.ndarray
    fit_track: np.ndarray
    held_track: np.ndarray


def split_tracks(g: SceneGraph, keep: np.ndarray, cfg: CalibrateConfig, rng) -> Split:
    """Hold out a random `holdout` share of the tracks of the `keep` (E,) bool matches."""
    track = connected_tracks(g, keep)
    T = int(track.max()) + 1 if track.size and track.max() >= 0 else 0
    edge_track = np.where(keep, track[g.edges[:, 0]], -1)  # both ends share it (or it is -1)
    held_of_track = np.append(rng.random(T) < cfg.holdout, False)  # -1 -> the appended False
    held = held_of_track[edge_track]
    fit = np.flatnonzero((edge_track >= 0) & ~held)
    if len(fit) > cfg.max_edges:
        fit = np.sort(rng.choice(fit, cfg.max_edges, replace=False))
    held_node = held_of_track[track]
    return Split(
        fit=fit,
        test=np.flatnonzero((edge_track >= 0) & held & (g.kind == SPATIAL)),
        fit_track=np.where((track >= 0) & ~held_node, track, -1),
        held_track=np.where(held_node, track, -1),
    )


def decide(
    g: SceneGraph,
    m: Manifest,
    cfg: CalibrateConfig,
    band: float | None,
    split: Split,
    check: HeldOut,
    fitted: np.ndarray,
    directions: tuple | None,
    warnings: list[str],
    notes: list[str],
    *,
    verdict: str | None = None,
) -> tuple[np.ndarray, dict, bool, list]:
    """The correction (C, 3) (the fitted one, or its depth-neutral part when no check sees
    depth; `directions` None: too few matches to fit), the decision's tests, whether it is
    applied, and the held-out spread (px) under the given calibration and under it. verdict:
    the model that explains the scene (models.compare_models); trigger offsets refuse it."""
    from scipy.special import ndtri  # the normal quantile, without scipy.stats' 0.5 s import

    identity = np.zeros_like(fitted)
    enough = directions is not None
    rotvec, decision = fitted, {"sees_depth": check.sees_depth, "part": "all", "model": verdict}
    if enough and not check.sees_depth:
        rotvec, decision = depth_neutral(
            g, g.edges[split.fit], g.edges[split.test], fitted, directions, cfg
        )
        # Without a depth check a pair that the given calibration fits better is evidence
        # against the correction itself, not a pair to drop.
        decision["pairs_worse"] = [
            k
            for k, p in pair_health(g, m, rotvec, band, cfg, []).items()
            if k.isdigit() and p["worse"]
        ]
    before, after = check.spread(identity), check.spread(rotvec)
    bound = (
        max(np.degrees(np.linalg.norm(x, axis=1)).max(initial=0) for x in (fitted, rotvec))
        >= 0.999 * cfg.max_rotation_deg
    )
    # A paired sign test, not a drop of the spread: the spread of a scene's residuals is
    # diluted by its matching noise, so a fixed relative gain refuses real corrections as the
    # noise grows (a whole rig turned 0.3 deg in pitch at 0.3 px: 8-10%), where each held-out
    # track still sees the difference.
    preferred = check.preference(rotvec, identity) if enough else float("nan")
    decision["held_out_z"] = num(preferred)
    decision["held_out_z_threshold"] = float(ndtri(cfg.chi2_quantile))
    gained = bool(np.isfinite(preferred) and preferred > decision["held_out_z_threshold"])
    significant = _significant(fitted, directions, cfg, decision)
    # Motion stereo's depth rests on the world poses, the rig's on its rotations: a turn that
    # moves the rig's depths away from the motion's on the keypoints both see fits the residuals
    # by the wrong model, whatever the reprojection says. Only where the car moves (the check
    # sees depth): a standing car's temporal matches have no baseline and no depth.
    agree = float("nan")
    if enough and check.sees_depth and np.any(rotvec != 0):
        agree, _ = kinds_agreement(g, corrected_poses(g, rotvec), g.world_from_cam)
    decision["rig_motion_z"] = num(agree)
    decision["rig_motion_apart"] = bool(
        np.isfinite(agree) and agree < -decision["held_out_z_threshold"]
    )
    applied = bool(
        enough
        and verdict != TIMING  # the turn would mimic a timing error, not correct it
        and gained
        and significant
        and not bound
        and not decision["rig_motion_apart"]
        and decision.get("depth_unchanged", True)
        and decision.get("within_fit", True)
        and not decision.get("pairs_worse")
        and np.any(rotvec != 0)
    )
    if enough and not applied:
        why = _why(bound, gained, significant, before, after, decision, cfg)
        # where the scene checks itself and finds nothing worth changing, keeping the given
        # calibration is the normal outcome: a note, not a warning
        nothing_to_gain = (
            decision["sees_depth"]
            and not bound
            and not decision["rig_motion_apart"]
            and not (gained and significant)
        )
        if nothing_to_gain and decision.get("depth_unchanged", True):
            notes.append(f"the given calibration is kept: {why}")
        else:
            warnings.append(f"correction refused: {why}; the given calibration is kept")
    return rotvec, decision, applied, [num(before), num(after)]


def _significant(x: np.ndarray, directions, cfg: CalibrateConfig, decision: dict) -> bool:
    """Whether the correction stands out of the matching noise: its squared Mahalanobis length
    over the corrected directions (sigma from the residual spread and the information) above
    the chi-square quantile of that many degrees of freedom."""
    from scipy.special import chdtri  # the chi-square quantile, without scipy.stats' 0.5 s import

    if directions is None:
        return False
    basis, std, observed = directions
    k = int(observed.sum())
    if k == 0:
        return False
    z2 = float(np.sum((basis[:, observed].T @ x.ravel() / std[observed]) ** 2))
    decision["chi2"], decision["chi2_threshold"] = z2, float(chdtri(k, 1 - cfg.chi2_quantile))
    return z2 > decision["chi2_threshold"]


def _why(bound, gained, significant, before, after, decision, cfg) -> str:
    if decision.get("model") == TIMING:
        return "the held-out check prefers per-camera trigger offsets to rotations (timing)"
    if bound:
        return f"it reached the bound of {cfg.max_rotation_deg} degrees"
    if decision.get("rig_motion_apart"):
        return (
            "it moves the rig's depths away from the car's motion's on the keypoints both see "
            f"(sign test z = {decision['rig_motion_z']:.1f}): it would fit the residuals by the "
            "wrong model"
        )
    if not decision["sees_depth"] and not decision.get("directions"):
        return (
            "no check in this scene sees depth (one frame, two cameras or a rig standing still: no "
            "track "
            "is seen from three positions) and too few matches to fit a depth-neutral part"
        )
    if decision.get("pairs_worse"):
        return (
            f"no check in this scene sees depth, and its depth-neutral part makes ring pair(s) "
            f"{', '.join(decision['pairs_worse'])} fit worse than the given calibration"
        )
    if not decision.get("within_fit", True):
        return (
            "no check in this scene sees depth, and its depth-neutral part outgrew the fitted "
            "correction (a turn that neither depths nor residuals pin down)"
        )
    if not decision.get("depth_unchanged", True):
        return (
            "its depth-neutral part moved the held-out depths"
            + (f" of {decision['depth_moved_group']}" if decision.get("depth_moved_group") else "")
            + f" by {decision['depth_moved_sigma'] or float('inf'):.2f} noise sigma "
            f"(at most {cfg.neutral_tolerance:g})"
        )
    if not significant:
        return "it is not significant against the matching noise"
    what = (
        ""
        if decision["sees_depth"]
        else (
            "no check in this scene sees depth (one frame, two cameras or a rig "
            "standing still: no track is seen from three positions), and the "
            "depth-neutral part of the correction does not help: "
        )
    )
    return (
        f"{what}the held-out {'tracks' if decision['sees_depth'] else 'matches'} do not prefer it "
        f"(sign test z = {decision['held_out_z'] or 0.0:.1f}, needs "
        f"{decision['held_out_z_threshold']:.2f}; residual spread {before:.3f} -> {after:.3f} px)"
    )


def depth_neutral(
    g: SceneGraph,
    fit: np.ndarray,
    test: np.ndarray,
    x: np.ndarray,
    directions,
    cfg: CalibrateConfig,
) -> tuple[np.ndarray, dict]:
    """The depth-neutral part of a correction, for a scene with no check that sees depth.

    The robust Sampson fit again, from the given calibration, with a penalty on the depths it
    moves: each match's two-view log depth (`edge_depths`, which depends on where the match sits
    along its epipolar lines only) changes by D x, and a change of one pixel along the line
    (log depth s, the median sensitivity) costs as much as 1 / neutral_ratio pixels of residual.
    What is left turns matches across their epipolar lines and leaves depths where they were
    (a stereo pair's relative pitch). The outcome is checked on the held-out matches:
    re-triangulated, no ring pair's depths may move by more than `neutral_tolerance` times the
    depth noise of the matching error (`depth_change`). Should the penalised fit outgrow the
    full fit x, the part judged is x itself along the well-measured directions it moves
    significantly."""
    C = x.shape[0]
    zero = np.zeros_like(x)
    scale = cfg.loss_scales[-1]
    sampson = SampsonResiduals(g, fit)
    inl = fit[np.abs(sampson(corrected_poses(g, x))) <= 3 * scale]
    if len(inl) > 4000:
        inl = np.sort(np.random.default_rng(cfg.seed + 1).choice(inl, 4000, replace=False))
    out = {"sees_depth": False, "part": "depth-neutral", "directions": 0}
    D = depth_jacobian(g, inl, zero)
    sens = depth_sensitivity(g, inl, g.world_from_cam)
    ok = np.all(np.isfinite(D), 1) & np.isfinite(sens)
    if ok.sum() < cfg.min_edges:
        return zero, out
    inl, D = inl[ok], D[ok]
    s = float(np.median(sens[ok]))
    mu = 1.0 / (cfg.neutral_ratio * s) ** 2 if cfg.neutral_ratio > 0 else 1e30
    prior = (scale / np.radians(cfg.prior_deg)) ** 2
    res = SampsonResiduals(g, inl)
    # Only the directions the scene measures well (1-sigma <= observable_deg): with one frame a
    # camera's roll and pitch move its matches, which sit at the image's side, nearly alike, and
    # their weakly measured difference would otherwise take degrees of roll that move no depth.
    basis, std, _ = directions
    measured = np.degrees(std) <= cfg.observable_deg
    B = basis[:, measured]
    if B.shape[1] == 0:
        return zero, out
    xn = _penalised_fit(g, inl, res, D, B, mu=mu, prior=prior, loss_scales=cfg.loss_scales)
    judged = test if len(test) >= cfg.min_edges else inl
    moved, group = depth_change(g, judged, xn, cfg)
    # A part of the correction is no larger than the correction: a turn that grows beyond the
    # full fit is one the depths and residuals barely see (a stereo rig's common roll, which
    # tilts both epipolar lines and can mimic a pitch where the matches sit on one side).
    part, whole = np.degrees(np.linalg.norm(xn)), np.degrees(np.linalg.norm(x))  # over all cameras
    if part > 1.5 * whole + 0.05:
        # The penalised fit wandered along a weak direction. The other candidate is the fit
        # itself along the directions that it measures well and moves by `significance` sigma
        # (a stereo pair's relative pitch, which its vertical offsets give to 1e-3 degrees);
        # the held-out depths judge it as they would have judged the first.
        along = B.T @ x.ravel()
        strong = np.abs(along) >= cfg.significance * std[measured]
        xn = (B[:, strong] @ along[strong]).reshape(C, 3)
        moved, group = depth_change(g, judged, xn, cfg)
        part = np.degrees(np.linalg.norm(xn))
        out["candidate"] = "the fit along its well-measured directions"
    out.update(
        directions=3 * C,
        line_depth_per_px=s,
        depth_moved_sigma=num(moved),
        depth_moved_group=group,
        depth_unchanged=bool(moved <= cfg.neutral_tolerance),
        within_fit=bool(part <= 1.5 * whole + 0.05),
    )
    return xn, out


def _penalised_fit(g, inl, res, D, B, *, mu: float, prior: float, loss_scales) -> np.ndarray:
    """(C, 3): the Sampson fit of the `inl` matches within the columns of B, from the given
    calibration, with mu x the squared log depth it moves (D, at the given calibration) and
    a prior: Gauss-Newton under Cauchy weights, coarse to fine."""
    C = B.shape[0] // 3
    xn = np.zeros(3 * C)
    log_z0 = np.log(edge_depths(g, inl, g.world_from_cam))
    for loss in np.repeat(loss_scales, 5):
        poses = corrected_poses(g, xn.reshape(C, 3))
        r, J = res(poses), res.jacobian(poses, C)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.log(edge_depths(g, inl, poses)) - log_z0  # the depth moved so far, exactly
        # D stays the one at the given calibration (recomputing it let the fit drift)
        use = np.isfinite(d)
        w = 1.0 / (1.0 + (r / loss) ** 2)
        A = (J * w[:, None]).T @ J + mu * D[use].T @ D[use] + prior * np.eye(3 * C)
        b = (J * w[:, None]).T @ (J @ xn - r) + mu * D[use].T @ (D[use] @ xn - d[use])
        xn = B @ np.linalg.solve(B.T @ A @ B, B.T @ b)
    return xn.reshape(C, 3)


def depth_change(
    g: SceneGraph, edges: np.ndarray, x: np.ndarray, cfg: CalibrateConfig
) -> tuple[float, str | None]:
    """(the largest move of one match group's depths under x, in noise sigma; that group).

    A group's move is the median |change of log depth| of its `edges` (a ring pair's, a
    camera's temporal ones) over its depth noise: its median sensitivity times the matching
    noise of all the corrected residuals. Per group, because a turn that moves one pair's depths
    and leaves the others' is not depth-neutral, and a median over every match does not see it
    (PandaSet: the back camera's depths moved 5% while the median over all held-out matches
    moved 0.007 sigma). Groups under min_pair_matches are judged with the rest as one."""
    poses = corrected_poses(g, x)
    z0, z1 = (edge_depths(g, edges, w, on_lines=False) for w in (g.world_from_cam, poses))
    sens = depth_sensitivity(g, edges, poses)
    noise = robust_spread(np.abs(SampsonResiduals(g, edges)(poses)))
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.abs(np.log(z1) - np.log(z0))
    ok = np.isfinite(d) & np.isfinite(sens)
    if not ok.any():
        return float("inf"), None
    C = len(g.ring)
    ca, cb = (g.camera[g.image[edges[:, i]]] for i in (0, 1))
    # a ring pair's key is its first camera (manifest.pairs), a camera's temporal matches C + it
    first = np.where(cb == (ca + 1) % C, ca, cb) if C > 2 else np.zeros_like(ca)
    key = np.where(ca == cb, C + ca, first)[ok]
    d, sens = d[ok], sens[ok]
    groups, count = np.unique(key, return_counts=True)
    key = np.where(np.isin(key, groups[count < cfg.min_pair_matches]), -1, key)  # small: as one
    worst, which = 0.0, None
    for k in np.unique(key):
        sel = key == k
        noise_depth = float(np.median(sens[sel]) * noise)
        moved = float(np.median(d[sel])) / noise_depth if noise_depth > 0 else float("inf")
        if moved >= worst:
            worst, which = moved, None if k < 0 else _group_name(g, int(k))
    return worst, which


def _group_name(g: SceneGraph, key: int) -> str:
    """'pair K (CAM_A-CAM_B)' for a ring pair (K its first camera, as in manifest.pairs),
    'CAM over frames' for a camera's temporal matches (key C + camera)."""
    C = len(g.ring)
    if key >= C:
        return f"{g.ring[key - C]} over frames"
    return f"pair {key} ({g.ring[key]}-{g.ring[(key + 1) % C]})"
