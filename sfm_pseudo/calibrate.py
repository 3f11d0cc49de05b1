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
from pathlib import Path

import numpy as np

from .cache import MATCHES_FORMAT, calibration_path, is_current, matches_path, open_cache
from .calibration.evidence import positions
from .calibration.file import CALIBRATION_FORMAT, write_calibration
from .calibration.fit import fit_rotations, reference_cameras, refine_tracks
from .calibration.held_out import HeldOut
from .calibration.report import document, explain, fit_warnings, pair_health, scene_evidence
from .calibration.timing import TIMING, decide_timing
from .calibration.verify import decide, split_tracks
from .config import CalibrateConfig
from .manifest import Manifest, load_manifest
from .tracks import TEMPORAL, SceneGraph, epipolar_residuals, load_graph, matches_config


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
    write_calibration(path, m, config, doc)
    return "done", path, doc["summary"]


def solve(
    g: SceneGraph,
    m: Manifest,
    cfg: CalibrateConfig,
    *,
    band: float | None = None,
    timing: bool = True,
) -> dict:
    """Fit, verify on held-out tracks, and describe the correction (the calibration.json body).
    `timing` False: the time model is judged but its offsets are never applied (a rig's pooled
    file carries rotations only).

    The no-harm rule: a correction is applied only when a check that sees depth confirms it.
    With held-out tracks seen from three positions or more (a moving rig over several frames),
    more of them must reproject better under it than under the given calibration than noise
    explains (a sign test at `chi2_quantile`). Without them (one frame, a two-camera rig, a car
    standing still) only the depth-neutral part of the correction may be applied, and only when
    re-triangulating the held-out matches shows each ring pair's depths within
    `neutral_tolerance` noise sigma of where they were, and the held-out matches' Sampson
    errors prefer it by the same sign test. Either way the correction must be
    significant against the matching noise (`chi2_quantile`) and inside its bound."""
    reference = reference_cameras(m, cfg)
    keep = (
        np.ones(len(g.edges), bool)
        if band is None
        else np.all(epipolar_residuals(g, g.world_from_cam) <= band, 1)
    )
    warnings: list[str] = []
    evidence, keep = scene_evidence(g, keep, warnings)
    pos = positions(g, tolerance=evidence["same_place_m"])
    rng = np.random.default_rng(cfg.seed)
    split = split_tracks(g, keep, cfg, rng)
    if len(g.frame_ids) > 1 and not (g.kind == TEMPORAL).any():
        warnings.append(
            "no temporal matches (extract-matches --no-temporal, the paper preset, or a manifest "
            "without world poses): calibrated from the spatial ring alone, as for one frame"
        )
    check = HeldOut(g, split.held_track, g.edges[split.test], cfg.min_edges, pos)
    fitted, fit_info, directions = np.zeros((len(m.ring), 3)), {"rounds": []}, None
    enough = len(split.fit) >= cfg.min_edges
    if enough:
        fitted, fit_info, directions = fit_rotations(
            g, g.edges[split.fit], cfg, reference=reference
        )
        fitted, fit_info["tracks"] = refine_tracks(
            g, split.fit_track, fitted, cfg, rng, pos, directions, check, reference
        )
    else:
        warnings.append(f"only {len(split.fit)} consistent matches: calibration not corrected")
    notes: list[str] = []
    fitted_from = g.edges[split.fit] if enough else None
    explained = explain(g, m, cfg, fitted, fitted_from, check, tracks=(split.fit_track, pos))
    rotvec, decision, applied, spread = decide(
        g, m, cfg, band, split, check, fitted, directions, warnings, notes,
        verdict=explained.get("verdict"),
    )  # fmt: skip
    applied_timing = None
    if timing and explained.get("verdict") == TIMING:
        applied_timing = decide_timing(g, check, explained["models"][TIMING], cfg, notes)
    warnings += fit_warnings(m, cfg, fit_info, check)
    pairs = pair_health(g, m, rotvec if applied else 0 * rotvec, band, cfg, warnings)
    doc = document(
        g,
        m,
        cfg,
        split=split,
        check=check,
        corrections=(rotvec, fitted),
        explained=explained,
        applied=applied,
        spread=spread,
        report={"pairs": pairs, "decision": decision, "evidence": evidence, "fit": fit_info},
        warnings=warnings,
        notes=notes,
    )
    doc["timing"] = applied_timing or {"applied": False}
    doc["summary"]["timing_applied"] = doc["timing"]["applied"]
    return doc
