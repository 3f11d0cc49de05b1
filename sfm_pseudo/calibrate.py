"""Stage `calibrate`: the scene verifies its own rig calibration and corrects its rotations.

Real rigs are off by a fraction of a degree. Such an error moves every match of a pair off
its epipolar line by a nearly constant offset, and slides points along it, which biases
depth by z * error / baseline. From all spatial and temporal correspondences of the scene
(the tracks of `tracks.py`) this stage re-orients each camera about its own centre by a
small rotation, in a robust bundle adjustment in which

- the manifest's world poses (metric: they carry the scale) stay fixed,
- the camera centres stay at their calibrated positions (the baselines are the scale),
- the 3D points are free and eliminated: first a robust least squares of the Sampson errors
  of every spatial and temporal match of a consistent track (smooth in the poses), then the
  reprojection bundle adjustment of the multi-view tracks, each re-triangulated in closed form
  at every step (3 unknowns a camera for the solver),
- a weak prior (`prior_deg`) on each correction fixes what the data cannot observe, and only
  the directions along which the fitted change is significant (`significance` sigma) are
  corrected: with one frame, a camera turning so that its points slide along their nearly
  parallel epipolar lines is barely observed, and fitted freely it follows the noise and
  biases depth.

Why not pycolmap's bundle adjuster (measured side by side on the same correspondences,
benchmarks/bench_calibration_ba.py): `refine_sensor_from_rig` refines rotation and translation
together, and a fixed metric baseline is not expressible there. Over 4 frames it recovers the
rotations as well as this solver (0.012-0.015 against 0.008-0.015 degrees), 1.2-2.6x faster,
but moves the camera centres by 2-6 mm, a 0.2-0.6% error of a 1 m baseline, i.e. of the
metric scale; with one frame the translations are unconstrained (its linear solver fails and
the centres move by metres).

The correction is checked on tracks held out of the fit: it is applied only when it lowers
their residual spread by `min_gain` (10%); otherwise the scene keeps the given calibration and
the file says so.

Output OUT/<scene>/calibration.json (`sfm-pseudo/calibration@1`): per camera the rotation
(rotvec, radians, camera frame: T_rig_from_cam' = T_rig_from_cam [R | 0]) and its angle in
degrees, the refined T_rig_from_cam, per pair the epipolar residual before/after, the
held-out check, warnings.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from . import __version__
from .atomic import write_json
from .cache import (MATCHES_FORMAT, calibration_path, canonical, check_made_for, check_ours, is_current, matches_path,
                    open_cache, same_release)
from .errors import CacheError
from .geometry import rotation_matrices
from .manifest import Manifest, load_manifest
from .tracks import (SPATIAL, TEMPORAL, SceneGraph, connected_tracks, epipolar_residuals, load_graph, matches_config,
                     robust_spread, rotate_cameras, SampsonResiduals, solve_normal,
                     triangulate_tracks)

CALIBRATION_FORMAT = "sfm-pseudo/calibration@1"
MAX_ROTATION_DEG = 30.0  # the largest bound a fit may have (the CLI's --calib-max-rotation range)
ALGORITHM = 3  # bump when the calibration's results change for the same inputs


@dataclass(frozen=True)
class CalibrateConfig:
    max_rotation_deg: float = 3.0  # bound on each camera's correction
    prior_deg: float = 1.0  # 1-sigma prior on each correction (weak: fixes only unobserved components)
    loss_scales: tuple[float, ...] = (3.0, 1.0)  # px, Cauchy scale of each round (coarse to fine)
    holdout: float = 0.2  # fraction of tracks kept out of the fit to verify it
    min_gain: float = 0.1  # applied only if it lowers the held-out residual spread by this fraction
    max_edges: int = 20000  # matches in the fit (a random subset beyond that)
    min_edges: int = 50  # fewer: no correction
    max_tracks: int = 1000  # multi-view tracks in the reprojection refinement
    observable_deg: float = 0.05  # correct the directions the scene measures to this 1-sigma...
    significance: float = 3.0  # ...and, with one frame, the others whose fitted change exceeds this many sigma
    min_pair_matches: int = 15  # fewer matches on a pair: warned as barely overlapping
    seed: int = 0

    def __post_init__(self):
        checks = {"max_rotation_deg": 0 < self.max_rotation_deg <= MAX_ROTATION_DEG, "prior_deg": self.prior_deg > 0,
                  "observable_deg": self.observable_deg > 0, "significance": self.significance >= 0,
                  "holdout": 0 < self.holdout < 1, "min_gain": 0 <= self.min_gain < 1, "max_edges": self.max_edges >= self.min_edges > 0,
                  "loss_scales": len(self.loss_scales) > 0 and all(s > 0 for s in self.loss_scales)}
        for name, ok in checks.items():
            value = getattr(self, name)
            if not ok or (isinstance(value, float) and not np.isfinite(value)):
                raise ValueError(f"calibrate: invalid {name} = {value}")

    def to_dict(self) -> dict:
        return {**asdict(self), "loss_scales": list(self.loss_scales), "algorithm": ALGORITHM}


def calibrate(manifest_path: Path, out_dir: Path, cfg: CalibrateConfig = CalibrateConfig(), *,
              overwrite: bool = False) -> tuple[str, Path, dict]:
    """Calibrate one scene from OUT/<scene>/matches.h5. Returns (status, path, stats)."""
    m = load_manifest(manifest_path, check_images=False)
    src = matches_path(out_dir, m.scene)
    path = calibration_path(out_dir, m.scene)
    with open_cache(src, MATCHES_FORMAT, manifest=m) as mf:
        match_cfg = matches_config(mf)
        config = {"calibrate": cfg.to_dict(), "matches_config": match_cfg}
        if not overwrite and is_current(path, fmt=CALIBRATION_FORMAT, config=config, manifest_sha256=m.sha256):
            return "skipped", path, json.loads(path.read_text())["summary"]
        g = load_graph(mf, m, use_world_poses=match_cfg.get("use_world_poses", True))
    t0 = time.perf_counter()
    band = match_cfg["match"].get("guided_band", 0.0)
    doc = solve(g, m, cfg, band=band or None)
    doc["seconds"] = time.perf_counter() - t0
    check_ours(path)
    write_json(path, {"format": CALIBRATION_FORMAT, "version": __version__, "manifest_sha256": m.sha256,
                      "config": canonical(config), "scene": m.scene, **doc})
    return "done", path, doc["summary"]


def load_rotations(path: Path, m: Manifest) -> np.ndarray:
    """The applied corrections of a calibration.json as (C, 3, 3) in ring order (identity where
    the correction was refused): the one reader of the file, for triangulate, training and the
    COLMAP export. CacheError naming the file and the field unless it is of this format and
    release, made for this scene and manifest version, and every correction finite and within
    the bound it was fitted under (at most MAX_ROTATION_DEG)."""
    try:
        doc = json.loads(Path(path).read_text())
        if not isinstance(doc, dict) or doc.get("format") != CALIBRATION_FORMAT:
            found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
            raise CacheError(path, "format", f"expected '{CALIBRATION_FORMAT}', found '{found}'")
        if not same_release(doc.get("version")):
            raise CacheError(path, "version", f"written by sfm-pseudo {doc.get('version')}, this is {__version__}: "
                             "rerun calibrate")
        check_made_for(path, doc, m)
        bound = json.loads(doc["config"])["calibrate"]["max_rotation_deg"]
        rotvec = np.array([doc["cameras"][name]["rotvec"] if doc["applied"] else [0.0, 0.0, 0.0] for name in m.ring],
                          np.float64)
    except (OSError, ValueError) as exc:
        raise CacheError(path, "", f"not a readable calibration ({exc})") from None
    except (KeyError, TypeError) as exc:
        raise CacheError(path, f"{exc}", "missing or malformed") from None
    if rotvec.shape != (len(m.ring), 3) or not np.all(np.isfinite(rotvec)):
        raise CacheError(path, "cameras.*.rotvec", "not a finite 3-vector per camera")
    if not isinstance(bound, (int, float)) or not 0 < bound <= MAX_ROTATION_DEG:
        raise CacheError(path, "config.calibrate.max_rotation_deg", f"{bound!r} is not in (0, {MAX_ROTATION_DEG:g}]")
    angles = np.degrees(np.linalg.norm(rotvec, axis=1))
    if np.any(angles > bound + 1e-6):
        worst = int(np.argmax(angles))
        raise CacheError(path, f"cameras.{m.ring[worst]}.rotvec", f"a correction of {angles[worst]:.2f} deg, over "
                         f"the {bound:g} deg bound of its own fit")
    return rotation_matrices(rotvec)


# --------------------------------------------------------------------------------------
# The solver
# --------------------------------------------------------------------------------------


def solve(g: SceneGraph, m: Manifest, cfg: CalibrateConfig, *, band: float | None = None) -> dict:
    """Fit, verify on held-out tracks, and describe the correction (the calibration.json body)."""
    C = len(m.ring)
    keep = np.ones(len(g.edges), bool) if band is None else np.all(epipolar_residuals(g, g.world_from_cam) <= band, 1)
    track = connected_tracks(g, keep)
    T = int(track.max()) + 1 if track.size and track.max() >= 0 else 0
    edge_track = np.where(keep, track[g.edges[:, 0]], -1)  # both ends share it (or it is -1)
    rng = np.random.default_rng(cfg.seed)
    held_of_track = rng.random(T) < cfg.holdout
    held = np.append(held_of_track, False)[edge_track]  # -1 -> the appended False
    fit = np.flatnonzero((edge_track >= 0) & ~held)
    if len(fit) > cfg.max_edges:
        fit = np.sort(rng.choice(fit, cfg.max_edges, replace=False))
    test = np.flatnonzero((edge_track >= 0) & held & (g.kind == SPATIAL))
    identity = np.zeros((C, 3))
    warnings = []
    if len(g.frame_ids) > 1 and not (g.kind == TEMPORAL).any():
        warnings.append("no temporal matches (extract-matches --no-temporal, the paper preset, or a manifest "
                        "without world poses): calibrated from the spatial ring alone, as for one frame")
    rotvec, fit_info = identity, {"rounds": []}
    if len(fit) >= cfg.min_edges:
        rotvec, fit_info = _fit(g, g.edges[fit], cfg)
        fit_tracks = np.where(track >= 0, np.append(~held_of_track, False)[np.where(track >= 0, track, T)], False)
        rotvec, fit_info["tracks"] = _refine_tracks(g, np.where(fit_tracks, track, -1), rotvec, cfg, rng)
    else:
        warnings.append(f"only {len(fit)} consistent matches: calibration not corrected")
    weak = fit_info.get("unobserved_sigma_deg", [])
    if fit_info.get("spatial_only") and weak:
        spread = f"{min(weak):.2f}" + (f"-{max(weak):.2f}" if max(weak) > min(weak) + 0.005 else "")
        warnings.append(f"spatial ring only: {len(weak)} direction(s) of the correction are measured only to "
                        f"{spread} deg (1-sigma) and stay at the given calibration; "
                        "they slide points along their epipolar lines, so the depths may carry their error "
                        "(calibrate from several frames to observe them)")
    # The check: held-out multi-view tracks (several frames), whose reprojection sees a turn
    # that slides points along their epipolar lines; else the held-out spatial matches.
    held_tracks = np.where(track >= 0, np.append(held_of_track, False)[np.where(track >= 0, track, T)], False)
    check = _HeldOut(g, np.where(held_tracks, track, -1), g.edges[test], cfg.min_edges)
    before, after = check.spread(identity), check.spread(rotvec)
    bound = np.degrees(np.linalg.norm(rotvec, axis=1)).max(initial=0) >= 0.999 * cfg.max_rotation_deg
    # Noise alone moves the held-out spread by a few percent (pure mismatches: up to 7%).
    gained = np.isfinite(after) and after <= (1 - cfg.min_gain) * before
    applied = bool(len(fit) >= cfg.min_edges and gained and not bound)
    if len(fit) >= cfg.min_edges and not applied:
        why = (f"it reached the bound of {cfg.max_rotation_deg} degrees" if bound else
               f"held-out residual spread {after:.3f} px is not {cfg.min_gain:.0%} below {before:.3f} px")
        warnings.append(f"correction refused: {why}; the given calibration is kept")
    used = rotvec if applied else identity
    pairs = _pair_health(g, m, used, band, cfg, warnings)
    cameras = {}
    R = rotation_matrices(rotvec)
    for c, name in enumerate(m.ring):
        refined = m.cameras[name].rig_from_cam.copy()
        refined[:3, :3] = refined[:3, :3] @ R[c]
        cameras[name] = {"rotvec": rotvec[c].tolist(), "degrees": float(np.degrees(np.linalg.norm(rotvec[c]))),
                         "T_rig_from_cam": (refined if applied else m.cameras[name].rig_from_cam).tolist()}
    summary = {"applied": applied, "matches_fit": int(len(fit)), "matches_held_out": int(len(test)),
               "held_out_spread_px": [_num(before), _num(after)],
               "max_correction_deg": float(max((c["degrees"] for c in cameras.values()), default=0.0)),
               "warnings": len(warnings)}
    return {"applied": applied, "cameras": cameras, "pairs": pairs, "held_out": {
        "matches": int(len(test)), "measured_on": check.kind, "spread_before_px": _num(before),
        "spread_after_px": _num(after)},
        "fit": fit_info, "warnings": warnings, "summary": summary}


def _num(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _poses(g: SceneGraph, rotvec: np.ndarray) -> np.ndarray:
    return rotate_cameras(g.world_from_cam, g.camera, rotation_matrices(rotvec))


class _HeldOut:
    """The residual spread (px) of what was held out of the fit, under a correction: the
    reprojection errors of the held-out tracks of 3+ views when there are min_tracks of them,
    else the Sampson errors of the held-out spatial matches."""

    def __init__(self, g: SceneGraph, track: np.ndarray, spatial: np.ndarray, min_tracks: int):
        self.g, self.spatial = g, spatial
        pts = triangulate_tracks(g, track, g.world_from_cam)
        multi = np.flatnonzero((pts.views >= 3) & (pts.cameras >= 2))
        self.track = None
        if len(multi) >= min_tracks:
            lut = np.full(len(pts.X) + 1, -1)
            lut[multi] = np.arange(len(multi))
            self.track = np.where(track >= 0, lut[np.where(track >= 0, track, len(pts.X))], -1)
        self.kind = "multi-view tracks" if self.track is not None else "spatial matches"

    def spread(self, rotvec: np.ndarray) -> float:
        poses = _poses(self.g, rotvec)
        if self.track is not None:
            pts = triangulate_tracks(self.g, self.track, poses)
            return robust_spread(np.where(pts.depth > 0, pts.error, np.inf))
        if not len(self.spatial):
            return float("nan")
        return robust_spread(np.abs(SampsonResiduals(self.g, self.spatial)(poses)))


def _fit(g: SceneGraph, edges: np.ndarray, cfg: CalibrateConfig) -> tuple[np.ndarray, dict]:
    """Robust least squares of the Sampson errors of `edges` over 3 rotation parameters a camera.

    The Sampson error is the reprojection error of the optimal two-view point to first order,
    so minimising it over every spatial and temporal match of a track is the bundle adjustment
    with the points eliminated; unlike explicit points it stays smooth when a far point's rays
    turn parallel."""
    from scipy.optimize import least_squares  # here, not above: a 0.45 s import every command (--help too) paid

    C = int(g.camera.max()) + 1
    prior = 1.0 / np.radians(cfg.prior_deg)
    lim = np.radians(cfg.max_rotation_deg)
    x = np.zeros(3 * C)
    rounds = []
    sampson = SampsonResiduals(g, edges)
    for scale in cfg.loss_scales:
        def fun(p, scale=scale):
            # The prior is in units of the loss scale, so it weighs like one inlier residual per axis.
            return np.concatenate([sampson(_poses(g, p.reshape(C, 3))), scale * prior * p])

        def jac(p, scale=scale):
            # d/d delta of the re-orientation; at these angles (<= a few degrees) the rotation
            # vector's own Jacobian is the identity to 1%, and it leaves the optimum unchanged.
            return np.vstack([sampson.jacobian(_poses(g, p.reshape(C, 3)), C), scale * prior * np.eye(3 * C)])

        sol = least_squares(fun, x, jac=jac, loss="cauchy", f_scale=scale, bounds=(-lim, lim), x_scale=1e-3,
                            max_nfev=100, ftol=1e-6, xtol=1e-6)
        x = sol.x
        r = sol.fun[:-3 * C]
        rounds.append({"loss_scale_px": scale, "evaluations": int(sol.nfev),
                       "median_abs_residual_px": float(np.median(np.abs(r)))})
    # Correct only what the scene measures: along each principal direction of the 3C
    # corrections, the 1-sigma (residual spread / sqrt(information)) must be at most
    # observable_deg; the other directions stay at the given calibration and the rest is
    # fitted again. With several frames the weak directions are the rig's common rotation
    # about the direction of travel, which no depth depends on. With one frame they are the
    # turns that slide a camera's points along their nearly parallel epipolar lines, which do
    # bias depth: fitted freely they follow the noise (twice the depth error of a 0.3-degree
    # miscalibration), so they move only when the fitted change exceeds `significance` sigma
    # (a large error, such as a 1.5-degree one).
    J = sol.jac[:-3 * C]
    info, basis = np.linalg.eigh(J.T @ J)
    std_deg = np.degrees(robust_spread(np.abs(r)) / np.sqrt(np.maximum(info, 1e-30)))
    observed = std_deg <= cfg.observable_deg
    # One frame, or several without temporal matches: the same spatial ring, seen again.
    spatial_only = bool(np.all(g.frame[g.image[edges[:, 0]]] == g.frame[g.image[edges[:, 1]]]))
    if spatial_only:
        observed |= np.abs(np.degrees(basis.T @ x)) >= cfg.significance * std_deg
    if not observed.all():
        B = basis[:, observed]
        sol = least_squares(lambda y: fun(B @ y), B.T @ x, jac=lambda y: jac(B @ y) @ B, loss="cauchy",
                            f_scale=cfg.loss_scales[-1], x_scale=1e-3, max_nfev=100, ftol=1e-6, xtol=1e-6)
        x = np.clip(B @ sol.x, -lim, lim)
    return x.reshape(C, 3), {"rounds": rounds, "matches": int(len(edges)),
                             "spatial_only": spatial_only,
                             "direction_sigma_deg": sorted(float(v) for v in std_deg),
                             "unobserved_directions": int((~observed).sum()),
                             "unobserved_sigma_deg": sorted(float(v) for v in std_deg[~observed])}


class _TrackProblem:
    """Reprojection residuals of multi-view tracks as a function of the corrections.

    Rays are fixed in each camera's frame; a correction rotates them, the points are
    re-triangulated (weighted midpoint, weights from the starting calibration), and the
    residual is the projection error in every view: the bundle adjustment with the points
    eliminated in closed form. Only tracks of 3+ views with a wide angle enter, so that no
    point flips through infinity while the cameras turn."""

    def __init__(self, g: SceneGraph, track: np.ndarray, rotvec: np.ndarray):
        node = np.flatnonzero(track >= 0)
        node = node[np.argsort(track[node], kind="stable")]
        self.track = track[node]
        self.starts = np.searchsorted(self.track, np.arange(int(self.track.max()) + 1))
        img = g.image[node]
        self.cam = g.camera[img]
        self.R0 = g.world_from_cam[img, :3, :3]
        self.c = g.world_from_cam[img, :3, 3]
        K = g.K[img]
        self.f = K[:, [0, 1], [0, 1]]
        self.pp = K[:, [0, 1], [2, 2]]
        self.uv = g.uv[node]
        self.rays = np.concatenate([(self.uv - self.pp) / self.f, np.ones((len(node), 1))], 1)
        self.w = np.ones(len(node))
        X, _ = self.points(rotvec)
        self.w = (self.f[:, 0] / np.maximum(np.linalg.norm(X[self.track] - self.c, axis=1), 1e-3)) ** 2

    def points(self, rotvec: np.ndarray):
        Rw = self.R0 @ rotation_matrices(rotvec)[self.cam]
        d = np.einsum("oij,oj->oi", Rw, self.rays)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        P = (np.eye(3) - d[:, :, None] * d[:, None, :]) * self.w[:, None, None]
        A = np.add.reduceat(P, self.starts, axis=0)
        b = np.add.reduceat(np.einsum("oij,oj->oi", P, self.c), self.starts, axis=0)
        return solve_normal(A, b), Rw

    def residuals(self, rotvec: np.ndarray) -> np.ndarray:
        X, Rw = self.points(rotvec)
        Xc = np.einsum("oji,oj->oi", Rw, X[self.track] - self.c)
        z = Xc[:, 2:3]
        with np.errstate(divide="ignore", invalid="ignore"):
            res = self.f * Xc[:, :2] / np.maximum(z, 1e-3) + self.pp - self.uv
        return res.ravel()


def _refine_tracks(g: SceneGraph, track: np.ndarray, rotvec: np.ndarray, cfg: CalibrateConfig,
                   rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """From the Sampson fit, the reprojection bundle adjustment over the multi-view tracks (3+
    views, angle >= 1 degree): the trifocal consistency that pairwise epipolar errors see only
    in part. Returns the corrections unchanged when there are too few such tracks."""
    from scipy.optimize import least_squares  # here, not above: a 0.45 s import every command (--help too) paid

    C = rotvec.shape[0]
    pts = triangulate_tracks(g, track, _poses(g, rotvec))
    good = (pts.views >= 3) & (pts.angle >= 1.0) & (pts.cameras >= 2)
    ok = np.zeros(len(pts.X), bool)
    np.logical_or.at(ok, pts.track, pts.error > 4 * cfg.loss_scales[-1])
    ids = np.flatnonzero(good & ~ok)
    if len(ids) < cfg.min_edges // 2:
        return rotvec, {"tracks": int(len(ids))}
    if len(ids) > cfg.max_tracks:
        ids = np.sort(rng.choice(ids, cfg.max_tracks, replace=False))
    lut = np.full(len(pts.X) + 1, -1)
    lut[ids] = np.arange(len(ids))
    problem = _TrackProblem(g, np.where(track >= 0, lut[track], -1), rotvec)
    prior = 1.0 / np.radians(cfg.prior_deg)
    lim = np.radians(cfg.max_rotation_deg)
    scale = cfg.loss_scales[-1]
    sol = least_squares(lambda p: np.concatenate([problem.residuals(p.reshape(C, 3)), scale * prior * p]),
                        rotvec.ravel(), loss="cauchy", f_scale=scale, bounds=(-lim, lim), x_scale=1e-3,
                        diff_step=1e-5, max_nfev=30, ftol=1e-8, xtol=1e-8)
    return sol.x.reshape(C, 3), {"tracks": int(len(ids)), "evaluations": int(sol.nfev)}


def _pair_health(g: SceneGraph, m: Manifest, rotvec: np.ndarray, band: float | None, cfg: CalibrateConfig,
                 warnings: list[str]) -> dict:
    """Per ring pair: matches, robust residual spread and median before/after the correction."""
    R = rotation_matrices(rotvec)
    before = epipolar_residuals(g, g.world_from_cam).max(1)
    after = epipolar_residuals(g, rotate_cameras(g.world_from_cam, g.camera, R)).max(1)
    out = {}
    for k, (src, dst) in enumerate(m.pairs()):
        sel = (g.kind == SPATIAL) & (g.group == k)
        if band is not None:
            sel &= before <= band
        b, a = before[sel], after[sel]
        sb, sa = robust_spread(b), robust_spread(a)
        out[str(k)] = {"pair": [src, dst], "matches": int(sel.sum()),
                       "median_before_px": _num(np.median(b)) if len(b) else None,
                       "median_after_px": _num(np.median(a)) if len(a) else None,
                       "spread_before_px": _num(sb), "spread_after_px": _num(sa)}
        if sel.sum() < cfg.min_pair_matches * max(1, len(g.frame_ids)):
            warnings.append(f"pair {k} ({src}-{dst}) has {int(sel.sum())} matches over {len(g.frame_ids)} frames: "
                            "it barely overlaps, its geometry is weakly checked")
    temporal = (g.kind == TEMPORAL)
    out["temporal"] = {"matches": int(temporal.sum()),
                       "median_before_px": _num(np.median(before[temporal])) if temporal.any() else None,
                       "median_after_px": _num(np.median(after[temporal])) if temporal.any() else None}
    return out
