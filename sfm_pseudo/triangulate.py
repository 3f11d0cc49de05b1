"""Stage `triangulate`: metric sparse pseudo depths from the matches, in the scene's own
calibration.

Default flow for one scene:

1. `calibrate` (its own stage and module) re-orients the cameras so that the scene's
   spatial and temporal tracks agree (OUT/<scene>/calibration.json, computed here when it
   is missing or stale; `calibrate=False` keeps the manifest's calibration).
2. Two-pass gating: the matches were made with a wide gate (the guided band); here every
   match's epipolar distance is recomputed in the corrected geometry and each ring pair (and
   each camera's temporal matches) gets its own gamma: `gate_sigmas` times the robust spread
   of that pair's residuals, at least `gate_floor` px, at most the band. `gamma` forces a
   fixed value instead.
3. Multi-view tracks (`tracks=True`): the matches that pass are joined into tracks (a point
   seen by camera i and its neighbour at t and again at t+1 is one track), each triangulated
   from all its views with sigma from all of them; each image gets the track's depth in that
   image. Views whose reprojection error exceeds the gate (adaptive like gamma) are dropped
   and the track re-triangulated; a track that still disagrees is rejected. A track whose
   depth rests on the world poses alone (`motion_points`: seen by one camera only, motion
   stereo, or by two cameras only at different times, the pairs across time) keeps its depth in
   each image where its sigma / depth is at most `motion_max_rel_sigma`; its depth is wrong
   where the object moved between the frames, which no check here sees (docs/pipeline.md).
   `tracks=False` triangulates each ring pair's matches on their own (the paper).
4. A point is kept when it lies in front of its cameras with a depth in [min_depth,
   max_depth], reprojects within the gate in every view and has a triangulation angle of at
   least `min_angle` degrees (optionally sigma / depth <= max_rel_sigma, in each image it is
   written to).

Output `OUT/<scene>/pseudo_depth.h5`, format `sfm-pseudo/pseudo-depth@1` (docs/formats.md):

    /<frame_id>/<camera>/    attrs: width, height
        uv (N, 2) float32, depth, sigma, angle, reproj (N,) float32, partner (N,) int16
        track (N,) int32   scene-wide track id (tracks=True); the same id in every image of it
        views (N,) uint8   number of views the point was triangulated from
        inlier_prob (N,) float32  its chance of being right (sfm_pseudo.inlier)

`partner` is the ring index of the other camera for a two-view point (its own for a motion
stereo point), -1 for more views.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from . import geometry as geo
from .cache import (
    MATCHES_FORMAT,
    PSEUDO_DEPTH_FORMAT,
    calibration_path,
    image_key,
    is_current,
    matches_path,
    open_cache,
    pseudo_depth_path,
    write_cache,
)
from .calibrate import calibrate as run_calibration
from .calibration.file import load_calibration, load_rig_calibration, load_timing
from .calibration.timing import camera_motion, trigger_poses
from .config import CalibrateConfig, TriangulateConfig
from .errors import CacheError, InputError
from .inlier import inlier_prob
from .manifest import Manifest, load_manifest
from .robust import robust_spread
from .tracks import (
    CROSS,
    SPATIAL,
    TEMPORAL,
    SceneGraph,
    cameras_per_track,
    connected_tracks,
    epipolar_residuals,
    load_graph,
    matches_config,
    rig_seen_tracks,
    rotate_cameras,
    triangulate_tracks,
)


def triangulate(
    manifest_path: Path,
    out_dir: Path,
    cfg: TriangulateConfig = TriangulateConfig(),
    *,
    overwrite: bool = False,
    calibration: CalibrateConfig = CalibrateConfig(),
) -> tuple[str, Path, dict]:
    """Triangulate one scene from OUT/<scene>/matches.h5. Returns (status, path, stats)."""
    m = load_manifest(manifest_path, check_images=False)
    src_path = matches_path(out_dir, m.scene)
    path = pseudo_depth_path(out_dir, m.scene)
    with open_cache(src_path, MATCHES_FORMAT, manifest=m) as mf:
        match_cfg = matches_config(mf)
    stats: dict = {}
    rotations = np.repeat(np.eye(3)[None], len(m.ring), 0)
    config = {"triangulate": cfg.to_dict(), "matches_config": match_cfg}
    if cfg.calibrate or cfg.rig_calibration:
        rotations, worse, stats["calibration"] = _calibration(
            manifest_path, m, out_dir, cfg, calibration, overwrite
        )
        config["calibration"] = np.round(rotations, 12).tolist()
        if worse:
            config["dropped_pairs"] = worse
        timing = _timing(out_dir, m, stats["calibration"])
        if timing is not None:
            config["timing"] = np.round(timing, 12).tolist()
            stats["timing"] = {"applied": True, "dt_frames": config["timing"]}
    if not overwrite and is_current(
        path, fmt=PSEUDO_DEPTH_FORMAT, config=config, manifest_sha256=m.sha256
    ):
        return "skipped", path, {}
    band = match_cfg["match"].get("guided_band", 0.0)
    if band and cfg.gamma is not None and cfg.gamma > band:
        raise CacheError(
            src_path,
            "config.match.guided_band",
            f"holds only matches within {band:g} px of their epipolar lines, below gamma "
            f"{cfg.gamma:g} px; rerun extract-matches with --guided-band >= "
            f"{cfg.gamma:g}",
        )
    with open_cache(src_path, MATCHES_FORMAT) as mf:
        g = load_graph(mf, m, use_world_poses=match_cfg.get("use_world_poses", True))
    poses = rotate_cameras(g.world_from_cam, g.camera, rotations)
    if config.get("timing"):  # each image where its camera was when it fired
        poses = trigger_poses(g, camera_motion(g), np.asarray(config["timing"]))
    keep, stats["gates"] = gate_matches(g, m, poses, cfg, band or np.inf)
    # pairs that fit worse under the correction (calibration.json says which)
    if config.get("dropped_pairs"):
        dropped = config["dropped_pairs"]
        keep &= ~((g.kind == SPATIAL) & np.isin(g.group, dropped))
        keep &= ~((g.kind == CROSS) & np.isin(g.group // 2, dropped))
        stats["dropped_pairs"] = dropped
    points = (
        _track_points(g, poses, keep, cfg, stats)
        if cfg.tracks
        else _pair_points(g, m, poses, keep, cfg, stats)
    )
    write_cache(
        path,
        fmt=PSEUDO_DEPTH_FORMAT,
        config=config,
        manifest_sha256=m.sha256,
        scene=m.scene,
        fill=lambda f: _fill(f, g, m, points, stats),
    )
    return "done", path, stats


def check_rig_calibration(m: Manifest, cfg: TriangulateConfig) -> None:
    """InputError naming the manifest and `rig_calibration` when the rig calibration is not one
    of m's rig (checked at the door, before any scene runs)."""
    if cfg.rig_calibration:
        try:
            load_rig_calibration(Path(cfg.rig_calibration), m)
        except CacheError as exc:
            raise InputError(m.file, "rig_calibration", str(exc)) from None


def _calibration(
    manifest_path: Path,
    m: Manifest,
    out_dir: Path,
    cfg: TriangulateConfig,
    calibration: CalibrateConfig,
    overwrite: bool,
) -> tuple[np.ndarray, list[int], dict]:
    """The rotations to triangulate with, the pairs to drop and the calibration's summary, with
    `used` where a rig calibration is given: which one and why. The scene's own is used where a
    check that sees depth confirmed it (its held-out tracks); otherwise the rig's, which the
    held-out tracks of the rig's scenes confirmed, if they did."""
    rotations, worse, summary = np.repeat(np.eye(3)[None], len(m.ring), 0), [], {}
    if cfg.calibrate:
        _, cal_path, summary = run_calibration(
            manifest_path, out_dir, calibration, overwrite=overwrite
        )
        rotations, worse = load_calibration(cal_path, m)
    if not cfg.rig_calibration:
        return rotations, worse, summary
    rig_rotations, rig_worse, info = load_rig_calibration(Path(cfg.rig_calibration), m)
    used = {
        "rig": info["rig"],
        "file": str(cfg.rig_calibration),
        "rig_applied": info["applied"],
        "rig_max_correction_deg": info["max_correction_deg"],
    }
    own = summary.get("applied") and summary.get("part") == "all"
    if own or not info["applied"]:
        source = "scene" if summary.get("applied") else "given"
        why = (
            "the scene's held-out tracks confirm its own correction"
            if own
            else "the rig's held-out tracks did not confirm its correction"
        )
        return rotations, worse, {**summary, "used": {**used, "source": source, "why": why}}
    why = "the scene cannot confirm a correction itself; the rig's held-out tracks confirmed it"
    return rig_rotations, rig_worse, {**summary, "used": {**used, "source": "rig", "why": why}}


def _timing(out_dir: Path, m: Manifest, summary: dict) -> np.ndarray | None:
    """The trigger offsets (C,) the scene's own calibration applied (calibration.file.
    load_timing), None where it applied none or a rig calibration's rotations are used (that
    rig's scenes judged its rotations, not this scene's timing)."""
    if not summary.get("timing_applied") or summary.get("used", {}).get("source") == "rig":
        return None
    return load_timing(calibration_path(out_dir, m.scene), m)


def gate_matches(
    g: SceneGraph, m: Manifest, poses: np.ndarray, cfg: TriangulateConfig, band: float
) -> tuple[np.ndarray, dict]:
    """The second gate: per edge True when both epipolar distances in the (corrected) poses are
    within its group's gamma. Returns (keep (E,), {group: gamma, inliers, spread})."""
    epi = epipolar_residuals(g, poses).max(1)
    keep = np.zeros(len(epi), bool)
    report = {}
    groups = [(f"pair {k}", SPATIAL, k) for k in range(len(m.pairs()))]
    groups += [(f"temporal {name}", TEMPORAL, c) for c, name in enumerate(m.ring)]
    groups += [
        (f"cross {k}{'r' * flip}", CROSS, 2 * k + flip)
        for k in range(len(m.pairs()))
        for flip in (0, 1)
    ]
    for label, kind, group in groups:
        sel = (g.kind == kind) & (g.group == group)
        if not sel.any():
            continue
        d = epi[sel]
        spread = robust_spread(d[d <= band])
        gamma = cfg.gamma if cfg.gamma is not None else _adaptive(spread, cfg, band)
        keep[sel] = d <= gamma
        report[label] = {
            "gamma_px": float(gamma),
            "spread_px": float(spread) if np.isfinite(spread) else None,
            "matches": int(sel.sum()),
            "inliers": int(keep[sel].sum()),
        }
    return keep, report


def _adaptive(spread: float, cfg: TriangulateConfig, cap: float = np.inf) -> float:
    if not np.isfinite(spread):
        return cfg.gate_floor
    return float(min(max(cfg.gate_sigmas * spread, cfg.gate_floor), cap))


def _track_points(
    g: SceneGraph, poses: np.ndarray, keep: np.ndarray, cfg: TriangulateConfig, stats: dict
) -> dict:
    """Per observation arrays (node, depth, sigma, angle, reproj, partner, track, views)."""
    track = connected_tracks(g, keep)
    pts = triangulate_tracks(g, track, poses, pixel_sigma=cfg.pixel_sigma)
    gate = (
        cfg.max_reproj
        if cfg.max_reproj is not None
        else _adaptive(robust_spread(pts.error[pts.depth > 0]), cfg)
    )
    # Drop the views that disagree with the rest of their track, then triangulate again.
    track[pts.node[~(pts.error <= gate) | ~(pts.depth > 0)]] = -1
    track = _renumber(track)
    pts = triangulate_tracks(g, track, poses, pixel_sigma=cfg.pixel_sigma)
    T = len(pts.X)
    bad = np.zeros(T, bool)
    with np.errstate(invalid="ignore"):
        obs_bad = (
            ~(pts.error <= gate) | ~(pts.depth >= cfg.min_depth) | ~(pts.depth <= cfg.max_depth)
        )
        # The sigma bounds hold for each depth written: a track keeps the views that meet
        # them (its point is seen from farther there, the same sigma a smaller share of the
        # depth) and is dropped where none does. Depths that rest on the world poses alone
        # (no two cameras at one time) are held to motion_max_rel_sigma.
        posed = ~_rig_seen(g, pts.node, pts.track, T)
        loose = posed[pts.track] & ~(pts.sigma <= cfg.motion_max_rel_sigma * pts.depth)
        if cfg.max_rel_sigma is not None:
            loose |= ~(pts.sigma <= cfg.max_rel_sigma * pts.depth)
    np.logical_or.at(bad, pts.track, obs_bad)
    bad |= np.bincount(pts.track[~loose], minlength=T) == 0
    if not cfg.motion_points:
        bad |= posed
    bad |= ~(pts.angle >= cfg.min_angle) | ~np.all(np.isfinite(pts.X), 1)
    ok = ~bad[pts.track] & ~loose
    reproj = np.zeros(T)
    np.maximum.at(reproj, pts.track, pts.error)
    ids = _renumber(np.where(bad, -1, np.arange(T)))
    node = pts.node[ok]
    two_view = (pts.views[pts.track] == 2)[ok]
    other = _other_camera(pts, g)[ok]
    # the kinds as the written depths show them (evaluate-pseudo reads those): a bound can
    # take all of a camera's views, or (max_rel_sigma) the rig's
    written_posed = ~_rig_seen(g, node, pts.track[ok], T)
    motion = cameras_per_track(pts.track[ok], g.camera[g.image[node]], T) == 1
    stats.update(
        reproj_gate_px=float(gate),
        tracks=int((~bad).sum()),
        multi_view_tracks=int(((~bad) & (pts.views > 2)).sum()),
        motion_tracks=int(((~bad) & motion).sum()),
        cross_time_tracks=int(((~bad) & written_posed & ~motion).sum()),
    )
    return {
        "node": node,
        "depth": pts.depth[ok],
        "sigma": pts.sigma[ok],
        "angle": pts.angle[pts.track][ok],
        "reproj": reproj[pts.track][ok],
        "partner": np.where(two_view, other, -1),
        "track": ids[pts.track][ok],
        "views": pts.views[pts.track][ok],
    }


def _rig_seen(g: SceneGraph, node: np.ndarray, track: np.ndarray, T: int) -> np.ndarray:
    """(T,) bool: among the views (node, track) of T tracks, two by different cameras at one
    frame."""
    img = g.image[node]
    out = np.zeros(T, bool)
    out[rig_seen_tracks(track, g.frame[img], g.camera[img])] = True
    return out


def _renumber(track: np.ndarray) -> np.ndarray:
    out = track.copy()
    valid = out >= 0
    _, out[valid] = np.unique(out[valid], return_inverse=True)
    return out


def _other_camera(pts, g: SceneGraph) -> np.ndarray:
    """Per observation: the ring index of the other view's camera (meaningful for 2 views)."""
    cam = g.camera[g.image[pts.node]]
    total = np.zeros(len(pts.X), np.int64)
    np.add.at(total, pts.track, cam)
    return total[pts.track] - cam


def _pair_points(
    g: SceneGraph,
    m: Manifest,
    poses: np.ndarray,
    keep: np.ndarray,
    cfg: TriangulateConfig,
    stats: dict,
) -> dict:
    """Each ring pair's kept matches triangulated on their own, two points per match."""
    parts = []
    gate = cfg.max_reproj if cfg.max_reproj is not None else None
    for k in range(len(m.pairs())):
        for t in range(len(g.frame_ids)):
            sel = np.flatnonzero(
                keep & (g.kind == SPATIAL) & (g.group == k) & (g.frame[g.image[g.edges[:, 0]]] == t)
            )
            if len(sel):
                parts.append(_two_view(g, poses, g.edges[sel], cfg, gate))
    if gate is None and parts:  # adaptive: the gate from all pairs' errors, then filter
        gate = _adaptive(robust_spread(np.concatenate([p["error"] for p in parts])), cfg)
    out: dict[str, list] = {
        key: [] for key in ("node", "depth", "sigma", "angle", "reproj", "partner")
    }
    for p in parts:
        ok = p["ok"] & (p["error"] <= gate)
        for side, other in ((0, 1), (1, 0)):
            out["node"].append(p["nodes"][ok, side])
            out["depth"].append(p["z"][side][ok])
            out["sigma"].append(p["s"][side][ok])
            out["angle"].append(p["angle"][ok])
            out["reproj"].append(p["error"][ok])
            out["partner"].append(np.full(ok.sum(), p["cams"][other], np.int16))
    stats.update(reproj_gate_px=float(gate) if gate is not None else None, tracks=None)
    res = {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}
    res["node"] = res["node"].astype(np.int64)
    res["track"] = np.full(len(res["node"]), -1)
    res["views"] = np.full(len(res["node"]), 2)
    return res


def _two_view(
    g: SceneGraph, poses: np.ndarray, edges: np.ndarray, cfg: TriangulateConfig, gate
) -> dict:
    ia, ib = g.image[edges[0, 0]], g.image[edges[0, 1]]
    T = geo.relative_pose(poses[ia], poses[ib])
    K_i, K_j = g.K[ia], g.K[ib]
    uv_i, uv_j = g.uv[edges[:, 0]], g.uv[edges[:, 1]]
    X = geo.TRIANGULATORS[cfg.method](K_i, K_j, T, uv_i, uv_j)
    z_i, z_j = geo.depths_in_both(X, T)
    e_i, e_j = geo.reprojection_errors(K_i, K_j, T, X, uv_i, uv_j)
    s_i, s_j = geo.depth_sigma(
        K_i, K_j, T, uv_i, uv_j, pixel_sigma=cfg.pixel_sigma, method=cfg.method
    )
    angle = geo.triangulation_angle(X, T)
    with np.errstate(invalid="ignore"):
        ok = np.all(np.isfinite(X), axis=1) & (angle >= cfg.min_angle)
        ok &= (
            (z_i >= cfg.min_depth)
            & (z_j >= cfg.min_depth)
            & (z_i <= cfg.max_depth)
            & (z_j <= cfg.max_depth)
        )
        if cfg.max_rel_sigma is not None:
            ok &= (s_i <= cfg.max_rel_sigma * z_i) & (s_j <= cfg.max_rel_sigma * z_j)
    return {
        "nodes": edges,
        "z": (z_i, z_j),
        "s": (s_i, s_j),
        "angle": angle,
        "error": np.maximum(e_i, e_j),
        "ok": ok,
        "cams": (g.camera[ia], g.camera[ib]),
    }


def _fill(f: h5py.File, g: SceneGraph, m: Manifest, points: dict, stats: dict) -> dict:
    image = g.image[points["node"]]
    order = np.argsort(image, kind="stable")
    image = image[order]
    bounds = np.searchsorted(image, np.arange(g.n_images + 1))
    dtypes = {
        "uv": np.float32,
        "depth": np.float32,
        "sigma": np.float32,
        "angle": np.float32,
        "reproj": np.float32,
        "partner": np.int16,
        "track": np.int32,
        "views": np.uint8,
        "inlier_prob": np.float32,
    }
    # each point's chance of being right, from its sigma and its image neighbours' depths
    points["inlier_prob"] = inlier_prob(
        g.image[points["node"]], g.raw_uv[points["node"]], points["depth"], points["sigma"]
    )
    stats.update(points=0, images=0)
    for i in range(g.n_images):
        name = m.ring[g.camera[i]]
        cam = m.cameras[name]
        grp = f.create_group(image_key(g.frame_ids[g.frame[i]], name))
        grp.attrs.update(_camera_attrs(cam))
        rows = order[bounds[i] : bounds[i + 1]]
        for field, dt in dtypes.items():
            # uv in the raw image's pixels (the geometry ran in ideal-pinhole ones)
            data = g.raw_uv[points["node"][rows]] if field == "uv" else points[field][rows]
            grp.create_dataset(
                field, data=np.asarray(data).astype(dt).reshape((-1, 2) if field == "uv" else (-1,))
            )
        stats["points"] += len(rows)
        stats["images"] += 1
    for frame in m.frames:  # an image of the manifest without keypoints still gets its empty group
        for name in m.ring:
            if name in frame.images and image_key(frame.id, name) not in f:
                grp = f.create_group(image_key(frame.id, name))
                grp.attrs.update(_camera_attrs(m.cameras[name]))
                for field, dt in dtypes.items():
                    grp.create_dataset(field, data=np.zeros((0, 2) if field == "uv" else (0,), dt))
                stats["images"] += 1
    return stats


def _camera_attrs(cam) -> dict:
    """An image group's attrs: the camera its uv are pixels of (size, K, lens), so that a
    reader needs no manifest to use them."""
    return {
        "width": cam.width,
        "height": cam.height,
        "K": cam.K,
        "model": cam.lens.model,
        "coeffs": np.asarray(cam.lens.coeffs, np.float64),
    }
