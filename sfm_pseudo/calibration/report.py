"""What calibration.json says: the document (`document`), the warnings of the fit, each ring
pair's health under the correction, and the scene's evidence.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..config import CalibrateConfig
from ..geometry import rotation_matrices
from ..manifest import Manifest
from ..robust import robust_spread
from ..tracks import (
    SPATIAL,
    TEMPORAL,
    SceneGraph,
    epipolar_residuals,
    rotate_cameras,
)
from .evidence import (
    SAME_PLACE,
    common_rotation,
    num,
    ring_baseline,
    temporal_baselines,
)
from .models import compare_models

if TYPE_CHECKING:
    from .held_out import HeldOut
    from .verify import Split


def fit_warnings(m: Manifest, cfg: CalibrateConfig, fit_info: dict, check: HeldOut) -> list:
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


def explain(
    g: SceneGraph,
    m: Manifest,
    cfg: CalibrateConfig,
    fitted: np.ndarray,
    fitted_from: np.ndarray | None,
    check: HeldOut,
    *,
    tracks: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict:
    """What the fitted correction (C, 3) is (its common rotation of the rig) and which model of
    the rig's error explains the scene best (models.compare_models, on the matches it was
    `fitted_from` (F, 2); None: too few to fit; and the fit's `tracks`: (track (M,),
    positions (I,)))."""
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
                tracks=tracks,
                heights=np.array([m.cameras[n].height for n in m.ring], float),
            )
        )
    return explained


def document(
    g: SceneGraph,
    m: Manifest,
    cfg: CalibrateConfig,
    *,
    split: Split,
    check: HeldOut,
    corrections: tuple[np.ndarray, np.ndarray],
    explained: dict,
    applied: bool,
    spread: list,
    report: dict,
    warnings: list[str],
    notes: list[str],
) -> dict:
    """The calibration.json body (docs/formats.md): the correction (C, 3) and the fitted one,
    what they explain (`explain`), and the `report`'s pairs, decision, evidence and fit."""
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


def scene_evidence(g: SceneGraph, keep: np.ndarray, warnings: list[str]) -> tuple[dict, np.ndarray]:
    """What the scene offers: the ring's baseline, the temporal baselines; temporal matches of
    cameras that did not move (no epipolar geometry, no information on the rig) leave `keep`."""
    baseline = ring_baseline(g)
    same_place = SAME_PLACE * baseline if np.isfinite(baseline) else 0.0
    moved = temporal_baselines(g)
    temporal = g.kind == TEMPORAL
    still = temporal & (moved <= same_place)
    doc = {
        "ring_baseline_m": num(baseline),
        "same_place_m": same_place,
        "temporal_matches": int(temporal.sum()),
        "temporal_baseline_m": num(np.median(moved[temporal])) if temporal.any() else None,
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


def _frame_period(m: Manifest) -> float | None:
    times = [f.timestamp for f in m.frames if f.timestamp is not None]
    return float(np.median(np.diff(sorted(times)))) if len(times) == len(m.frames) > 1 else None


def pair_health(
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
            "median_before_px": num(np.median(b)) if len(b) else None,
            "median_after_px": num(np.median(a)) if len(a) else None,
            "spread_before_px": num(sb),
            "spread_after_px": num(sa),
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
        "median_before_px": num(np.median(before[temporal])) if temporal.any() else None,
        "median_after_px": num(np.median(after[temporal])) if temporal.any() else None,
    }
    return out
