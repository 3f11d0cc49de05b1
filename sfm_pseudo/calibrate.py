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
  at every step (3 unknowns a camera for the solver); along a direction that pairs and tracks
  together barely measure, its move is kept only if the held-out tracks prefer it,
- a weak prior (`prior_deg`) on each correction fixes what the data cannot observe, and only
  the directions along which the fitted change is significant (`significance` sigma) are
  corrected: with one frame, a camera turning so that its points slide along their nearly
  parallel epipolar lines is barely observed, and fitted freely it follows the noise and
  biases depth.

Why not pycolmap's bundle adjuster (measured side by side on the same correspondences,
benchmarks/bench_calibration_ba.py): `refine_sensor_from_rig` refines rotation and translation
together, and a fixed metric baseline is not expressible there. Over 4 frames it recovers the
rotations better than this solver (0.012-0.015 against 0.022-0.027 degrees: this one holds the
direction those rigs barely measure unless held-out tracks confirm the move), 1.2-2.6x faster,
but moves the camera centres by 2-6 mm, a 0.2-0.6% error of a 1 m baseline, i.e. of the
metric scale; with one frame the translations are unconstrained (its linear solver fails and
the centres move by metres).

The correction is checked on tracks held out of the fit: it is applied only when they prefer it
to the given calibration, by a paired sign test at `chi2_quantile` (more of them reproject
better than noise would make); otherwise the scene keeps the given calibration and the file
says so.

Output OUT/<scene>/calibration.json (`sfm-pseudo/calibration@1`): per camera the rotation
(rotvec, radians, camera frame: T_rig_from_cam' = T_rig_from_cam [R | 0]) and its angle in
degrees, the refined T_rig_from_cam, per pair the epipolar residual before/after, the
held-out check, warnings.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__
from .atomic import write_json
from .cache import (
    MATCHES_FORMAT,
    calibration_path,
    canonical,
    check_made_for,
    check_ours,
    is_current,
    matches_path,
    open_cache,
    same_release,
)
from .calibration_evidence import (
    SAME_PLACE,
    common_rotation,
    depth_jacobian,
    depth_sensitivity,
    distinct_positions,
    edge_depths,
    positions,
    ring_baseline,
    temporal_baselines,
)
from .calibration_models import compare_models
from .config import MAX_ROTATION_DEG, CalibrateConfig
from .errors import CacheError, InputError
from .geometry import rotation_matrices
from .manifest import Manifest, load_manifest
from .tracks import (
    SPATIAL,
    TEMPORAL,
    SampsonResiduals,
    SceneGraph,
    connected_tracks,
    epipolar_residuals,
    load_graph,
    matches_config,
    robust_spread,
    rotate_cameras,
    solve_normal,
    triangulate_tracks,
)

CALIBRATION_FORMAT = "sfm-pseudo/calibration@1"


def calibrate(
    manifest_path: Path,
    out_dir: Path,
    cfg: CalibrateConfig = CalibrateConfig(),
    *,
    overwrite: bool = False,
) -> tuple[str, Path, dict]:
    """Calibrate one scene from OUT/<scene>/matches.h5. Returns (status, path, stats)."""
    m = load_manifest(manifest_path, check_images=False)
    src = matches_path(out_dir, m.scene)
    path = calibration_path(out_dir, m.scene)
    with open_cache(src, MATCHES_FORMAT, manifest=m) as mf:
        match_cfg = matches_config(mf)
        config = {"calibrate": cfg.to_dict(), "matches_config": match_cfg}
        if not overwrite and is_current(
            path, fmt=CALIBRATION_FORMAT, config=config, manifest_sha256=m.sha256
        ):
            return "skipped", path, json.loads(path.read_text())["summary"]
        # the rig's evidence: motion stereo's one-camera matches say nothing of the rig's
        # relative rotations, and would outweigh the matches that do
        g = load_graph(mf, m, use_world_poses=match_cfg.get("use_world_poses", True), motion=False)
    t0 = time.perf_counter()
    band = match_cfg["match"].get("guided_band", 0.0)
    doc = solve(g, m, cfg, band=band or None)
    doc["seconds"] = time.perf_counter() - t0
    check_ours(path)
    write_json(
        path,
        {
            "format": CALIBRATION_FORMAT,
            "version": __version__,
            "manifest_sha256": m.sha256,
            "config": canonical(config),
            "scene": m.scene,
            **doc,
        },
    )
    return "done", path, doc["summary"]


def load_rotations(path: Path, m: Manifest) -> np.ndarray:
    """The applied corrections of a calibration.json as (C, 3, 3) in ring order (identity where
    the correction was refused), for training and the COLMAP export (see load_calibration)."""
    return load_calibration(path, m)[0]


def load_calibration(path: Path, m: Manifest) -> tuple[np.ndarray, list[int]]:
    """(the applied corrections (C, 3, 3) in ring order, the ring pairs that fit worse under
    them and are not triangulated): the one reader of calibration.json. CacheError naming the
    file and the field unless it is of this format and release, made for this scene and
    manifest version, and every correction finite and within the bound it was fitted under (at
    most MAX_ROTATION_DEG)."""
    try:
        doc = json.loads(Path(path).read_text())
        if not isinstance(doc, dict) or doc.get("format") != CALIBRATION_FORMAT:
            found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
            raise CacheError(path, "format", f"expected '{CALIBRATION_FORMAT}', found '{found}'")
        if not same_release(doc.get("version")):
            raise CacheError(
                path,
                "version",
                f"written by sfm-pseudo {doc.get('version')}, this is {__version__}: "
                "rerun calibrate",
            )
        check_made_for(path, doc, m)
        bound = json.loads(doc["config"])["calibrate"]["max_rotation_deg"]
        rotvec = np.array(
            [
                doc["cameras"][name]["rotvec"] if doc["applied"] else [0.0, 0.0, 0.0]
                for name in m.ring
            ],
            np.float64,
        )
        worse = sorted(
            int(k)
            for k, p in doc["pairs"].items()
            if k.isdigit() and isinstance(p, dict) and p.get("worse") is True
        )
    except (OSError, ValueError) as exc:
        raise CacheError(path, "", f"not a readable calibration ({exc})") from None
    except (KeyError, TypeError) as exc:
        raise CacheError(path, f"{exc}", "missing or malformed") from None
    if rotvec.shape != (len(m.ring), 3) or not np.all(np.isfinite(rotvec)):
        raise CacheError(path, "cameras.*.rotvec", "not a finite 3-vector per camera")
    if not isinstance(bound, (int, float)) or not 0 < bound <= MAX_ROTATION_DEG:
        raise CacheError(
            path,
            "config.calibrate.max_rotation_deg",
            f"{bound!r} is not in (0, {MAX_ROTATION_DEG:g}]",
        )
    angles = np.degrees(np.linalg.norm(rotvec, axis=1))
    if np.any(angles > bound + 1e-6):
        worst = int(np.argmax(angles))
        raise CacheError(
            path,
            f"cameras.{m.ring[worst]}.rotvec",
            f"a correction of {angles[worst]:.2f} deg, over the {bound:g} deg bound of its own fit",
        )
    if any(k >= len(m.pairs()) for k in worse):
        raise CacheError(
            path, "pairs", f"names pair {max(worse)}; the manifest has {len(m.pairs())} ring pairs"
        )
    return rotation_matrices(rotvec), (worse if doc["applied"] else [])


# --------------------------------------------------------------------------------------
# The solver
# --------------------------------------------------------------------------------------


def solve(g: SceneGraph, m: Manifest, cfg: CalibrateConfig, *, band: float | None = None) -> dict:
    """Fit, verify on held-out tracks, and describe the correction (the calibration.json body).

    The no-harm rule: a correction is applied only when a check that sees depth confirms it.
    With held-out tracks seen from three positions or more (a moving rig over several frames),
    more of them must reproject better under it than under the given calibration than noise
    explains (a sign test at `chi2_quantile`). Without them (one frame, a two-camera rig, a car
    standing still) only the depth-neutral part of the correction may be applied, and only when
    re-triangulating the held-out matches shows each ring pair's depths within
    `neutral_tolerance` noise sigma of where they were, and the held-out matches' Sampson
    errors prefer it by the same sign test. Either way the correction must be
    significant against the matching noise (`chi2_quantile`) and inside its bound."""
    reference = _reference(m, cfg)
    keep = (
        np.ones(len(g.edges), bool)
        if band is None
        else np.all(epipolar_residuals(g, g.world_from_cam) <= band, 1)
    )
    warnings: list[str] = []
    evidence, keep = _evidence(g, keep, warnings)
    pos = positions(g, tolerance=evidence["same_place_m"])
    rng = np.random.default_rng(cfg.seed)
    split = _split(g, keep, cfg, rng)
    if len(g.frame_ids) > 1 and not (g.kind == TEMPORAL).any():
        warnings.append(
            "no temporal matches (extract-matches --no-temporal, the paper preset, or a manifest "
            "without world poses): calibrated from the spatial ring alone, as for one frame"
        )
    check = _HeldOut(g, split.held_track, g.edges[split.test], cfg.min_edges, pos)
    fitted, fit_info, directions = np.zeros((len(m.ring), 3)), {"rounds": []}, None
    enough = len(split.fit) >= cfg.min_edges
    if enough:
        fitted, fit_info, directions = _fit(g, g.edges[split.fit], cfg, reference=reference)
        fitted, fit_info["tracks"] = _refine_tracks(
            g, split.fit_track, fitted, cfg, rng, pos, directions, check, reference
        )
    else:
        warnings.append(f"only {len(split.fit)} consistent matches: calibration not corrected")
    notes: list[str] = []
    rotvec, decision, applied, spread = _decide(
        g, m, cfg, band, split, check, fitted, directions, warnings, notes
    )
    warnings += _fit_warnings(m, cfg, fit_info, check)
    pairs = _pair_health(g, m, rotvec if applied else 0 * rotvec, band, cfg, warnings)
    return _document(
        g,
        m,
        cfg,
        split=split,
        check=check,
        corrections=(rotvec, fitted),
        fitted_from=g.edges[split.fit] if enough else None,
        applied=applied,
        spread=spread,
        report={"pairs": pairs, "decision": decision, "evidence": evidence, "fit": fit_info},
        warnings=warnings,
        notes=notes,
    )


@dataclass(frozen=True)
class _Split:
    """The matches that fit the correction and the held-out tracks that check it. fit: (F,)
    edge indices (every kind, `max_edges` at most); test: (E,) spatial edge indices of the
    held-out tracks; fit_track, held_track: (N,) each node's track, -1 outside that side."""

    fit: np.ndarray
    test: np.ndarray
    fit_track: np.ndarray
    held_track: np.ndarray


def _split(g: SceneGraph, keep: np.ndarray, cfg: CalibrateConfig, rng) -> _Split:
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
    return _Split(
        fit=fit,
        test=np.flatnonzero((edge_track >= 0) & held & (g.kind == SPATIAL)),
        fit_track=np.where((track >= 0) & ~held_node, track, -1),
        held_track=np.where(held_node, track, -1),
    )


def _decide(
    g: SceneGraph,
    m: Manifest,
    cfg: CalibrateConfig,
    band: float | None,
    split: _Split,
    check: _HeldOut,
    fitted: np.ndarray,
    directions: tuple | None,
    warnings: list[str],
    notes: list[str],
) -> tuple[np.ndarray, dict, bool, list]:
    """The correction (C, 3) (the fitted one, or its depth-neutral part when no check sees
    depth; `directions` None: too few matches to fit), the decision's tests, whether it is
    applied, and the held-out spread (px) under the given calibration and under it."""
    from scipy.special import ndtri  # the normal quantile, without scipy.stats' 0.5 s import

    identity = np.zeros_like(fitted)
    enough = directions is not None
    rotvec, decision = fitted, {"sees_depth": check.sees_depth, "part": "all"}
    if enough and not check.sees_depth:
        rotvec, decision = _depth_neutral(
            g, g.edges[split.fit], g.edges[split.test], fitted, directions, cfg
        )
        # Without a depth check a pair that the given calibration fits better is evidence
        # against the correction itself, not a pair to drop.
        decision["pairs_worse"] = [
            k
            for k, p in _pair_health(g, m, rotvec, band, cfg, []).items()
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
    decision["held_out_z"] = _num(preferred)
    decision["held_out_z_threshold"] = float(ndtri(cfg.chi2_quantile))
    gained = bool(np.isfinite(preferred) and preferred > decision["held_out_z_threshold"])
    significant = _significant(fitted, directions, cfg, decision)
    applied = bool(
        enough
        and gained
        and significant
        and not bound
        and decision.get("depth_unchanged", True)
        and decision.get("within_fit", True)
        and not decision.get("pairs_worse")
        and np.any(rotvec != 0)
    )
    if enough and not applied:
        why = _why(bound, gained, significant, before, after, decision, cfg)
        # where the scene checks itself and finds nothing worth changing, keeping the given
        # calibration is the normal outcome: a note, not a warning
        nothing_to_gain = decision["sees_depth"] and not bound and not (gained and significant)
        if nothing_to_gain and decision.get("depth_unchanged", True):
            notes.append(f"the given calibration is kept: {why}")
        else:
            warnings.append(f"correction refused: {why}; the given calibration is kept")
    return rotvec, decision, applied, [_num(before), _num(after)]


def _fit_warnings(m: Manifest, cfg: CalibrateConfig, fit_info: dict, check: _HeldOut) -> list:
    """What the fit leaves at the given calibration: the cameras no multi-view track confirms,
    and the directions only the spatial ring measures, too weakly."""
    out = []
    refined = fit_info.get("tracks", {})
    for c, deg, n in zip(
        refined.get("unseen_cameras", []),
        refined.get("unseen_fit_deg", []),
        refined.get("unseen_misfit_tracks", []),
    ):
        out.append(
            f"{m.ring[c]}: the {n} tracks seen from three positions or more that reach it "
            f"reproject over {4 * cfg.loss_scales[-1]:g} px under its fitted correction "
            f"({deg:.2f} deg): they contradict it, and it is not applied"
            if n
            else f"{m.ring[c]}: no track seen from three positions or more reaches it, so no "
            f"check sees its depth: its fitted correction ({deg:.2f} deg) is not applied"
        )
    weak = fit_info.get("unobserved_sigma_deg", [])
    if fit_info.get("spatial_only") and weak and check.sees_depth:
        spread = f"{min(weak):.2f}" + (f"-{max(weak):.2f}" if max(weak) > min(weak) + 0.005 else "")
        out.append(
            f"{len(weak)} direction(s) of the correction are measured only to {spread} deg "
            "(1-sigma) and stay at the given calibration"
        )
    return out


def _document(
    g: SceneGraph,
    m: Manifest,
    cfg: CalibrateConfig,
    *,
    split: _Split,
    check: _HeldOut,
    corrections: tuple[np.ndarray, np.ndarray],
    fitted_from: np.ndarray | None,
    applied: bool,
    spread: list,
    report: dict,
    warnings: list[str],
    notes: list[str],
) -> dict:
    """The calibration.json body (docs/formats.md): the correction (C, 3) and the fitted one,
    what they explain (the models compared on the matches they were `fitted_from` (F, 2),
    None: too few to fit), and the `report`'s pairs, decision, evidence and fit."""
    rotvec, fitted = corrections
    before, after = spread
    R = rotation_matrices(rotvec)
    cameras = {}
    for c, name in enumerate(m.ring):
        refined = m.cameras[name].rig_from_cam.copy()
        refined[:3, :3] = refined[:3, :3] @ R[c]
        cameras[name] = {
            "rotvec": rotvec[c].tolist(),
            "degrees": float(np.degrees(np.linalg.norm(rotvec[c]))),
            "fitted_rotvec": fitted[c].tolist(),
            "T_rig_from_cam": (refined if applied else m.cameras[name].rig_from_cam).tolist(),
        }
    rigs = np.stack([m.cameras[n].rig_from_cam for n in m.ring])
    explained = common_rotation(fitted, rigs)
    if fitted_from is not None:
        explained.update(
            compare_models(
                g,
                rigs,
                fitted_from,
                check,
                fitted,
                loss_scale=cfg.loss_scales[-1],
                frame_period_s=_frame_period(m),
            )
        )
    summary = {
        "applied": applied,
        "part": report["decision"]["part"] if applied else None,
        "matches_fit": int(len(split.fit)),
        "matches_held_out": int(len(split.test)),
        "held_out_spread_px": [before, after],
        "max_correction_deg": float(max((c["degrees"] for c in cameras.values()), default=0.0)),
        "warnings": len(warnings),
        "notes": len(notes),
    }
    return {
        "applied": applied,
        "cameras": cameras,
        "pairs": report["pairs"],
        "held_out": {
            "matches": int(len(split.test)),
            "measured_on": check.kind,
            "spread_before_px": before,
            "spread_after_px": after,
        },
        "decision": report["decision"],
        "evidence": report["evidence"],
        "explained": explained,
        "fit": report["fit"],
        "warnings": warnings,
        "notes": notes,
        "summary": summary,
    }


def _evidence(g: SceneGraph, keep: np.ndarray, warnings: list[str]) -> tuple[dict, np.ndarray]:
    """What the scene offers: the ring's baseline, the temporal baselines; temporal matches of
    cameras that did not move (no epipolar geometry, no information on the rig) leave `keep`."""
    baseline = ring_baseline(g)
    same_place = SAME_PLACE * baseline if np.isfinite(baseline) else 0.0
    moved = temporal_baselines(g)
    temporal = g.kind == TEMPORAL
    still = temporal & (moved <= same_place)
    doc = {
        "ring_baseline_m": _num(baseline),
        "same_place_m": same_place,
        "temporal_matches": int(temporal.sum()),
        "temporal_baseline_m": _num(np.median(moved[temporal])) if temporal.any() else None,
        "temporal_without_baseline": int(still.sum()),
    }
    if still.any():
        warnings.append(
            f"{int(still.sum())} temporal matches come from cameras that moved "
            f"{1000 * np.median(moved[still]):.0f} mm (under {SAME_PLACE:.0%} of the ring's "
            f"{baseline:.2f} m baseline): without a baseline they say nothing of the rig's "
            "rotations "
            "and are left out of the calibration"
        )
    return doc, keep & ~still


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
    if bound:
        return f"it reached the bound of {cfg.max_rotation_deg} degrees"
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
            "correction "
            "(a turn that neither depths nor residuals pin down)"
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


def _frame_period(m: Manifest) -> float | None:
    times = [f.timestamp for f in m.frames if f.timestamp is not None]
    return float(np.median(np.diff(sorted(times)))) if len(times) == len(m.frames) > 1 else None


def _num(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _poses(g: SceneGraph, rotvec: np.ndarray) -> np.ndarray:
    return rotate_cameras(g.world_from_cam, g.camera, rotation_matrices(rotvec))


class _HeldOut:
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
            lut = np.full(len(pts.X) + 1, -1)
            lut[multi] = np.arange(len(multi))
            self.track = np.where(track >= 0, lut[np.where(track >= 0, track, len(pts.X))], -1)
        self.sees_depth = self.track is not None
        self.kind = "multi-view tracks" if self.sees_depth else "spatial matches"

    def spread(self, rotvec: np.ndarray) -> float:
        return self.spread_of(_poses(self.g, rotvec))

    def preference(self, a: np.ndarray, b: np.ndarray) -> float:
        """Sign test, as a z-score, that correction a fits what was held out better than b:
        each held-out track's RMS reprojection error or, without such tracks, each held-out
        spatial match's Sampson error (ties left out). NaN with nothing held out."""
        ea, eb = (self._errors(_poses(self.g, x)) for x in (a, b))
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


def _depth_neutral(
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
    depth noise of the matching error (`_depth_change`). Should the penalised fit outgrow the
    full fit x, the part judged is x itself along the well-measured directions it moves
    significantly."""
    C = x.shape[0]
    zero = np.zeros_like(x)
    scale = cfg.loss_scales[-1]
    sampson = SampsonResiduals(g, fit)
    inl = fit[np.abs(sampson(_poses(g, x))) <= 3 * scale]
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
    xn = np.zeros(3 * C)
    log_z0 = np.log(edge_depths(g, inl, g.world_from_cam))
    for loss in np.repeat(cfg.loss_scales, 5):  # Gauss-Newton, Cauchy weights, coarse to fine
        poses = _poses(g, xn.reshape(C, 3))
        r, J = res(poses), res.jacobian(poses, C)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.log(edge_depths(g, inl, poses)) - log_z0  # the depth moved so far, exactly
        # D stays the one at the given calibration (recomputing it let the fit drift)
        use = np.isfinite(d)
        w = 1.0 / (1.0 + (r / loss) ** 2)
        A = (J * w[:, None]).T @ J + mu * D[use].T @ D[use] + prior * np.eye(3 * C)
        b = (J * w[:, None]).T @ (J @ xn - r) + mu * D[use].T @ (D[use] @ xn - d[use])
        xn = B @ np.linalg.solve(B.T @ A @ B, B.T @ b)
    xn = xn.reshape(C, 3)
    judged = test if len(test) >= cfg.min_edges else inl
    moved, group = _depth_change(g, judged, xn, cfg)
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
        moved, group = _depth_change(g, judged, xn, cfg)
        part = np.degrees(np.linalg.norm(xn))
        out["candidate"] = "the fit along its well-measured directions"
    out.update(
        directions=3 * C,
        line_depth_per_px=s,
        depth_moved_sigma=_num(moved),
        depth_moved_group=group,
        depth_unchanged=bool(moved <= cfg.neutral_tolerance),
        within_fit=bool(part <= 1.5 * whole + 0.05),
    )
    return xn, out


def _depth_change(
    g: SceneGraph, edges: np.ndarray, x: np.ndarray, cfg: CalibrateConfig
) -> tuple[float, str | None]:
    """(the largest move of one match group's depths under x, in noise sigma; that group).

    A group's move is the median |change of log depth| of its `edges` (a ring pair's, a
    camera's temporal ones) over its depth noise: its median sensitivity times the matching
    noise of all the corrected residuals. Per group, because a turn that moves one pair's depths
    and leaves the others' is not depth-neutral, and a median over every match does not see it
    (PandaSet: the back camera's depths moved 5% while the median over all held-out matches
    moved 0.007 sigma). Groups under min_pair_matches are judged with the rest as one."""
    poses = _poses(g, x)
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


def _objective(
    g: SceneGraph, sampson: SampsonResiduals, cfg: CalibrateConfig, scale: float, C: int
):
    """(fun, jac) of the robust Sampson fit over the 3C corrections, with the prior in units of
    the loss scale (so that it weighs like one inlier residual per axis)."""
    prior = 1.0 / np.radians(cfg.prior_deg)

    def fun(p):
        return np.concatenate([sampson(_poses(g, p.reshape(C, 3))), scale * prior * p])

    def jac(p):
        # d/d delta of the re-orientation; at these angles (<= a few degrees) the rotation
        # vector's own Jacobian is the identity to 1%, and it leaves the optimum unchanged.
        return np.vstack(
            [sampson.jacobian(_poses(g, p.reshape(C, 3)), C), scale * prior * np.eye(3 * C)]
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


def _fit(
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


def _reference(m: Manifest, cfg: CalibrateConfig) -> np.ndarray:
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
        self.w = (
            self.f[:, 0] / np.maximum(np.linalg.norm(X[self.track] - self.c, axis=1), 1e-3)
        ) ** 2

    def points(self, rotvec: np.ndarray):
        Rw = self.R0 @ rotation_matrices(rotvec)[self.cam]
        d = np.einsum("oij,oj->oi", Rw, self.rays)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        P = (np.eye(3) - d[:, :, None] * d[:, None, :]) * self.w[:, None, None]
        A = np.add.reduceat(P, self.starts, axis=0)
        b = np.add.reduceat(np.einsum("oij,oj->oi", P, self.c), self.starts, axis=0)
        return solve_normal(A, b), Rw

    def information(self, rotvec: np.ndarray, scale: float) -> np.ndarray:
        """(3C, 3C) Gauss-Newton information of the corrections, rad^-2: J^T W J over the
        residuals' robust spread squared, W the Cauchy weights at `scale` px (forward
        differences, as the adjustment's own Jacobian)."""
        x = rotvec.ravel()
        r = self.residuals(rotvec)
        step = 1e-5
        J = np.stack(
            [
                (self.residuals((x + step * e).reshape(rotvec.shape)) - r) / step
                for e in np.eye(len(x))
            ],
            1,
        )
        ok = np.isfinite(r) & np.isfinite(J).all(1)
        w = 1.0 / (1.0 + (r[ok] / scale) ** 2)
        return (J[ok] * w[:, None]).T @ J[ok] / robust_spread(np.abs(r[ok])) ** 2

    def residuals(self, rotvec: np.ndarray) -> np.ndarray:
        X, Rw = self.points(rotvec)
        Xc = np.einsum("oji,oj->oi", Rw, X[self.track] - self.c)
        z = Xc[:, 2:3]
        with np.errstate(divide="ignore", invalid="ignore"):
            res = self.f * Xc[:, :2] / np.maximum(z, 1e-3) + self.pp - self.uv
        return res.ravel()


def _refine_tracks(
    g: SceneGraph,
    track: np.ndarray,
    rotvec: np.ndarray,
    cfg: CalibrateConfig,
    rng: np.random.Generator,
    pos: np.ndarray,
    directions: tuple,
    check: _HeldOut,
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
    pts = triangulate_tracks(g, track, _poses(g, rotvec))
    good = (distinct_positions(g, track, pos) >= 3) & (pts.angle >= 1.0) & (pts.cameras >= 2)
    misfit = np.zeros(len(pts.X), bool)
    np.logical_or.at(misfit, pts.track, pts.error > 4 * cfg.loss_scales[-1])
    ids = np.flatnonzero(good & ~misfit)
    if len(ids) < cfg.min_edges // 2:
        return rotvec, {"tracks": int(len(ids))}
    if len(ids) > cfg.max_tracks:
        ids = np.sort(rng.choice(ids, cfg.max_tracks, replace=False))
    lut = np.full(len(pts.X) + 1, -1)
    lut[ids] = np.arange(len(ids))
    problem = _TrackProblem(g, np.where(track >= 0, lut[track], -1), rotvec)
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
        "tracks": int(len(ids)),
        "unseen_cameras": unseen.tolist(),
        "unseen_fit_deg": np.degrees(np.linalg.norm(rotvec[unseen], axis=1)).tolist(),
        "unseen_misfit_tracks": misfits[unseen].tolist(),
    }
    rotvec = np.where(seen[:, None], rotvec, 0.0)
    full, info["evaluations"] = _adjust(problem, rotvec, own, cfg)
    basis, std, _ = directions
    joint = (basis / std**2) @ basis.T + problem.information(rotvec, cfg.loss_scales[-1])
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
    info["weak_preferred_z"] = _num(z)
    keep = bool(np.isfinite(z) and z > ndtri(cfg.chi2_quantile))
    info["weak_part"] = "adjusted" if keep else "held at the fit"
    return (full if keep else held), info


def _adjust(
    problem: _TrackProblem, x0: np.ndarray, basis: np.ndarray, cfg: CalibrateConfig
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
        return np.concatenate([problem.residuals(p.reshape(C, 3)), scale * prior * p])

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


def _pair_health(
    g: SceneGraph,
    m: Manifest,
    rotvec: np.ndarray,
    band: float | None,
    cfg: CalibrateConfig,
    warnings: list[str],
) -> dict:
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
        # Worse: spread and median grow by worse_factor, and the median by more than the pair's
        # own residual spread (not a shift within its matching noise).
        worse = bool(
            len(b)
            and np.any(rotvec != 0)
            and sa > cfg.worse_factor * sb
            and np.median(a) > max(cfg.worse_factor * np.median(b), np.median(b) + sb)
        )
        out[str(k)] = {
            "pair": [src, dst],
            "matches": int(sel.sum()),
            "median_before_px": _num(np.median(b)) if len(b) else None,
            "median_after_px": _num(np.median(a)) if len(a) else None,
            "spread_before_px": _num(sb),
            "spread_after_px": _num(sa),
            "worse": worse,
        }
        if worse:
            warnings.append(
                f"pair {k} ({src}-{dst}) fits worse under the correction (residual spread {sb:.2f} "
                "-> "
                f"{sa:.2f} px, median {np.median(b):.2f} -> {np.median(a):.2f} px): its matches "
                "are "
                "not triangulated"
            )
        if sel.sum() < cfg.min_pair_matches * max(1, len(g.frame_ids)):
            warnings.append(
                f"pair {k} ({src}-{dst}) has {int(sel.sum())} matches over {len(g.frame_ids)} "
                "frames: "
                "it barely overlaps, its geometry is weakly checked"
            )
    temporal = g.kind == TEMPORAL
    out["temporal"] = {
        "matches": int(temporal.sum()),
        "median_before_px": _num(np.median(before[temporal])) if temporal.any() else None,
        "median_after_px": _num(np.median(after[temporal])) if temporal.any() else None,
    }
    return out
