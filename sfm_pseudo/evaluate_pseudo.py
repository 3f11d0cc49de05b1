"""Stage `evaluate-pseudo`: score pseudo depths against LiDAR or dense ground truth.

Protocol: LiDAR is rasterised into each camera with a z-buffer; a point at (u, v)
is scored against the median of the valid LiDAR depths in the (2r+1)^2 window around
(round(u), round(v)), r = 2, and left unscored when there are none. Dense GT is read at
(round(u), round(v)). Writes OUT/<scene>/pseudo_eval.json and, with matplotlib, PNG pictures.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .atomic import write_json
from .cache import (
    PSEUDO_DEPTH_FORMAT,
    calibration_path,
    open_cache,
    pseudo_depth_path,
    read_pseudo_depth,
)
from .calibration.diagnosis import diagnose, json_part, save_residual_picture
from .calibration.file import load_rotations, used_rotations
from .config import EvalConfig
from .errors import CacheError
from .gt import gt_depth_image, require_ground_truth
from .manifest import load_manifest
from .outlier_causes import TrackViews, cause_table, edge_chance, window_near
from .outliers import outlier_table, summary_line, views_per_point
from .tracks import rig_seen_tracks


def gt_at(gt: np.ndarray, uv: np.ndarray, radius: int) -> np.ndarray:
    """GT depth (N,) for points uv (N, 2): window median of valid values (radius > 0) or the
    pixel value (radius 0); NaN where there is none."""
    H, W = gt.shape
    u = np.round(uv[:, 0]).astype(np.int64)
    v = np.round(uv[:, 1]).astype(np.int64)
    off = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(off, off)
    uu = u[:, None] + du.ravel()[None]
    vv = v[:, None] + dv.ravel()[None]
    inside = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
    vals = np.where(inside, gt[np.clip(vv, 0, H - 1), np.clip(uu, 0, W - 1)], 0.0).astype(
        np.float64
    )
    vals[vals <= 0] = np.nan
    out = np.full(len(uv), np.nan)
    has = ~np.all(np.isnan(vals), axis=1)
    out[has] = np.nanmedian(vals[has], axis=1)
    return out


def metrics(
    pred: np.ndarray, gt: np.ndarray, *, images: int = 0, sigma: np.ndarray | None = None
) -> dict:
    """Point-wise errors of pred (N,) against gt (N,) (NaN = unscored). With the points' depth
    sigma (N,), also error_over_sigma: the median of abs rel / (sigma / pred), how honest the
    sigma is (0.674, the median of |N(0, 1)|, where sigma is the error's standard deviation;
    below it, sigma overstates the error)."""
    scored = np.isfinite(gt) & (gt > 0)
    p, g = pred[scored], gt[scored]
    out = {"points": int(len(pred)), "scored": int(scored.sum())}
    if images:
        out["points_per_image"] = round(len(pred) / images, 1)
    if len(p) == 0:
        return out
    rel = np.abs(p - g) / g
    out.update(
        median_abs_rel=float(np.median(rel)),
        mean_abs_rel=float(rel.mean()),
        p95_abs_rel=float(np.percentile(rel, 95)),
        rmse=float(np.sqrt(np.mean((p - g) ** 2))),
        delta_1_25=float(np.mean(np.maximum(p / g, g / p) < 1.25)),
        frac_abs_rel_gt_0_1=float(np.mean(rel > 0.1)),
    )
    if sigma is not None:
        rel_sigma = sigma[scored] / p
        has = rel_sigma > 0
        if has.any():
            out["error_over_sigma"] = float(np.median(rel[has] / rel_sigma[has]))
    return out


def evaluate_pseudo(
    manifest_path: Path, out_dir: Path, cfg: EvalConfig = EvalConfig()
) -> tuple[str, Path, dict]:
    """Score one scene's pseudo_depth.h5; returns (status, path of pseudo_eval.json, report)."""
    m = load_manifest(manifest_path, check_images=False)
    require_ground_truth(m)
    src = pseudo_depth_path(out_dir, m.scene)
    pairs = m.pairs()
    pair_of = {frozenset(p): f"{p[0]}-{p[1]}" for p in pairs}
    # (pair key, camera, depth, gt, sigma, track, image, near, inlier_prob or None) of the images
    # with GT
    rows = []
    seen = []  # (track, ring index) of every image
    views_of = TrackViews(m, used_rotations(out_dir, m))  # for the outliers' causes
    source = None
    with open_cache(src, PSEUDO_DEPTH_FORMAT, manifest=m) as f:
        images = 0
        samples = []
        for t, frame in enumerate(m.frames):
            for name in m.ring:
                if f"{frame.id}/{name}" not in f:
                    continue
                cam = m.cameras[name]
                pts = read_pseudo_depth(f, frame.id, name, size=(cam.width, cam.height))
                track = pts.get("track")
                image = views_of.add(frame, name, pts)
                seen.append(
                    (
                        track,
                        None if track is None else np.full(len(track), m.ring.index(name)),
                        None if track is None else np.full(len(track), t),
                    )
                )
                gt_img, kind = gt_depth_image(frame, m.cameras[name])
                source = source or kind
                images += 1
                if gt_img is None:
                    continue
                gt_img = np.where(gt_img <= cfg.max_depth, gt_img, 0)
                gt = gt_at(gt_img, pts["uv"], cfg.window_radius if kind == "lidar" else 0)
                keys = np.array(
                    [
                        pair_of.get(frozenset((name, m.ring[p])), "?") if p >= 0 else MULTI_VIEW
                        for p in pts["partner"]
                    ],
                    dtype=object,
                )
                # (N, 2): a ground-truth value near the point agrees with it; by chance
                radius = cfg.edge_radius if kind == "lidar" else 0
                near = np.stack(
                    [
                        window_near(gt_img, pts["uv"], pts["depth"], radius),
                        edge_chance(gt_img, pts["uv"], pts["depth"], gt, radius),
                    ],
                    1,
                )
                rows.append(
                    (keys, name, pts["depth"], gt, pts["sigma"], track, image, near)
                    + (pts.get("inlier_prob"),)
                )
                if len(samples) < len(m.ring):
                    samples.append((frame, name, pts, gt))
    views = None
    if seen and all(t is not None for t, _, _ in seen):  # tracks=True: which rest on the poses
        track, camera, frame = (np.concatenate(x) for x in zip(*seen))
        motion = one_camera_tracks(track, camera)
        rig = rig_seen_tracks(track, frame, camera)
        for r in rows:
            r[0][~np.isin(r[5], rig)] = ACROSS
            r[0][np.isin(r[5], motion)] = MOTION
        views = [views_per_point(r[5], track) for r in rows]
    report = _report(m, rows, images, source, cfg)
    report["outliers"] = _outliers(rows, views)
    if report["outliers"] is not None:
        report["outliers"]["by_cause"] = _causes(views_of, rows, cfg)
    report["calibration"] = calibration_health(out_dir, m)
    diagnosis = diagnose(out_dir, m)
    report["residual_model"] = json_part(diagnosis)
    out = Path(out_dir) / m.scene / "pseudo_eval.json"
    write_json(out, report)
    if cfg.pictures:
        report["pictures"] = _pictures(out.parent, samples, report["calibration"], diagnosis)
        write_json(out, report)
    return "done", out, report["scene_metrics"]


MULTI_VIEW = "multi-view"  # points of the rig's tracks with more than two views (partner -1)
RIG = "rig"  # points of tracks that two cameras see at one frame: the pairs' and multi-view
MOTION = "motion stereo"  # points of tracks that one camera sees over frames
ACROSS = "across time"  # points of tracks that two or more cameras see, never two at one frame


def one_camera_tracks(track: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """The ids among track (N,) whose observations all come from one camera (N,): the motion
    stereo points, as triangulate counts them (TrackPoints.cameras < 2)."""
    valid = track >= 0
    pairs = np.unique(np.stack([track[valid], camera[valid]], 1), axis=0)
    ids, n = np.unique(pairs[:, 0], return_counts=True)
    return ids[n == 1]


def calibration_health(out_dir: Path, m) -> dict | None:
    """The calibration beside the caches, condensed: applied, degrees per camera, per pair the
    residual median before/after and the matches, warnings. None when there is none; {"error":
    why} when it does not pass calibration.file.load_rotations (another scene's, damaged, ...)."""
    path = calibration_path(out_dir, m.scene)
    if not path.is_file():
        return None
    try:
        load_rotations(path, m)
        doc = json.loads(path.read_text())
        return _health(doc)
    except CacheError as exc:
        return {"error": str(exc)}
    except (KeyError, TypeError, AttributeError) as exc:
        return {"error": f"{path}: malformed ({type(exc).__name__}: {exc})"}


def _health(doc: dict) -> dict:
    return {
        "applied": doc.get("applied"),
        "cameras_deg": {n: c["degrees"] for n, c in doc.get("cameras", {}).items()},
        "pairs": {
            v["pair"][0] + "-" + v["pair"][1]: {
                k: v.get(k) for k in ("matches", "median_before_px", "median_after_px")
            }
            for key, v in doc.get("pairs", {}).items()
            if key != "temporal"
        },
        "held_out": doc.get("held_out"),
        "timing_applied": (doc.get("timing") or {}).get("applied", False),
        "warnings": doc.get("warnings", []),
        "notes": doc.get("notes", []),
    }


def _report(m, rows, images, source, cfg) -> dict:
    if not rows:
        return {
            "scene": m.scene,
            "source": source,
            "config": cfg.to_dict(),
            "scene_metrics": {"points": 0},
            "pairs": {},
            "cameras": {},
            "kinds": {},
            "sigma_quartiles": [],
        }
    keys = np.concatenate([r[0] for r in rows])
    cams = np.concatenate([np.full(len(r[2]), r[1], dtype=object) for r in rows])
    depth = np.concatenate([r[2] for r in rows]).astype(np.float64)
    gt = np.concatenate([r[3] for r in rows])
    sigma = np.concatenate([r[4] for r in rows]).astype(np.float64)
    per_image = images / max(len(m.frames), 1)

    def metrics_of(sel: np.ndarray, images: int) -> dict:
        return metrics(depth[sel], gt[sel], images=images, sigma=sigma[sel])

    pairs = {f"{a}-{b}": metrics_of(keys == f"{a}-{b}", 2 * len(m.frames)) for a, b in m.pairs()}
    for key in (MULTI_VIEW, MOTION, ACROSS):
        if np.any(keys == key):
            pairs[key] = metrics_of(keys == key, images)
    cameras = {c: metrics_of(cams == c, len(m.frames)) for c in m.ring}
    # by what sees a point: the rig's (its pairs' and multi-view points, pooled) and the two
    # kinds that rest on the world poses
    kinds = {RIG: metrics_of(~np.isin(keys, [MOTION, ACROSS]), images)}
    kinds.update({k: pairs[k] for k in (MOTION, ACROSS) if k in pairs})
    return {
        "scene": m.scene,
        "source": source,
        "config": cfg.to_dict(),
        "scene_metrics": metrics_of(np.ones(len(depth), bool), images),
        "images": images,
        "cameras_per_frame": per_image,
        "pairs": pairs,
        "cameras": cameras,
        "kinds": kinds,
        "sigma_quartiles": sigma_quartiles(depth, gt, sigma),
    }


def _causes(views: TrackViews, rows, cfg: EvalConfig) -> dict | None:
    """outlier_causes.cause_table of the scored points; None where it cannot class them."""
    if not views.ok or not rows:
        return None
    parts = [
        (d.astype(np.float64), g, near[:, 0], views.reprojection(i, g), near[:, 1])
        for _, _, d, g, _, _, i, near, _ in rows
    ]
    depth, gt, near, reprojection, chance = (np.concatenate(x) for x in zip(*parts))
    return cause_table(depth, gt, near, reprojection, chance=chance, edge_radius=cfg.edge_radius)


def _outliers(rows, views) -> dict | None:
    """The outlier table (sfm_pseudo.outliers) of every scored point, a point's kind being the
    row key's family: a ring pair, multi-view, motion stereo or across time."""
    if not rows:
        return None
    keys = np.concatenate([r[0] for r in rows])
    # a cache written before sfm_pseudo.inlier has no inlier_prob: no doubt ranking
    prob = None if any(r[8] is None for r in rows) else np.concatenate([r[8] for r in rows])
    family = np.where(np.isin(keys, [MULTI_VIEW, MOTION, ACROSS]), keys, "rig pair")
    return outlier_table(
        np.concatenate([r[2] for r in rows]).astype(np.float64),
        np.concatenate([r[3] for r in rows]),
        np.concatenate([r[4] for r in rows]).astype(np.float64),
        family,
        None if views is None else np.concatenate(views),
        prob,
    )


def sigma_quartiles(depth: np.ndarray, gt: np.ndarray, sigma: np.ndarray) -> list[dict]:
    """Median abs rel of the scored points in each quartile of relative sigma (sigma / depth)."""
    ok = np.isfinite(gt) & (gt > 0)
    if ok.sum() < 8:
        return []
    rel_sigma = sigma[ok] / depth[ok]
    rel = np.abs(depth[ok] - gt[ok]) / gt[ok]
    edges = np.quantile(rel_sigma, [0, 0.25, 0.5, 0.75, 1.0])
    out = []
    for q in range(4):
        sel = (rel_sigma >= edges[q]) & (
            (rel_sigma < edges[q + 1]) if q < 3 else (rel_sigma <= edges[q + 1])
        )
        out.append(
            {
                "quartile": q + 1,
                "rel_sigma_range": [float(edges[q]), float(edges[q + 1])],
                "points": int(sel.sum()),
                "median_abs_rel": float(np.median(rel[sel])) if sel.any() else None,
                "median_predicted_rel_sigma": float(np.median(rel_sigma[sel]))
                if sel.any()
                else None,
            }
        )
    return out


def _pictures(folder: Path, samples, calibration: dict | None, diagnosis: dict | None) -> list[str]:
    try:
        from .plots import save_calibration_picture, save_pictures
    except ImportError:  # matplotlib is the optional `viz` extra
        return []
    health = calibration if calibration and "error" not in calibration else None
    return (
        save_pictures(folder, samples)
        + ([save_calibration_picture(folder, health)] if health else [])
        + ([save_residual_picture(folder, diagnosis)] if diagnosis else [])
    )


COLUMNS = [
    ("points", "points", "{:d}"),
    ("scored", "scored", "{:d}"),
    ("median_abs_rel", "med absrel", "{:.4f}"),
    ("mean_abs_rel", "mean absrel", "{:.4f}"),
    ("rmse", "rmse m", "{:.3f}"),
    ("delta_1_25", "d<1.25", "{:.4f}"),
    ("frac_abs_rel_gt_0_1", ">10%", "{:.4f}"),
    ("points_per_image", "pts/img", "{:.1f}"),
    ("error_over_sigma", "err/sigma", "{:.3f}"),  # 0.674 where sigma is honest
]


def format_table(out_dir: Path, manifest_path: Path) -> str:
    """A text table of one scene's pseudo_eval.json: one row per pair and one for the scene."""
    m = load_manifest(manifest_path, check_images=False)
    path = Path(out_dir) / m.scene / "pseudo_eval.json"
    if not path.is_file():
        return f"{m.scene}: no evaluation"
    report = json.loads(path.read_text())
    head = f"{'pair':<34}" + "".join(f"{title:>12}" for _, title, _ in COLUMNS)
    lines = [f"{m.scene} (ground truth: {report['source']})", head]
    for name, row in list(report["pairs"].items()) + [("scene", report["scene_metrics"])]:
        cells = [
            fmt.format(row[key]) if row.get(key) is not None else "-" for key, _, fmt in COLUMNS
        ]
        lines.append(f"{name:<34}" + "".join(f"{c:>12}" for c in cells))
    if report.get("outliers"):
        lines.append(summary_line(report["outliers"]))
    cal = report.get("calibration")
    if cal and "error" in cal:
        lines.append(f"calibration not shown: {cal['error']}")
    elif cal:
        degs = ", ".join(f"{n} {d:.3f}" for n, d in cal["cameras_deg"].items())
        lines.append(
            f"calibration {'applied' if cal['applied'] else 'not applied'}: correction (deg) {degs}"
        )
        for pair, row in cal["pairs"].items():
            before, after = row["median_before_px"], row["median_after_px"]
            lines.append(
                f"  {pair:<32} matches {row['matches']:>6}  epipolar median "
                f"{'-' if before is None else f'{before:.2f}'} -> "
                f"{'-' if after is None else f'{after:.2f}'} px"
            )
        lines += [f"  note: {w}" for w in cal.get("notes", [])]
        lines += [f"  warning: {w}" for w in cal["warnings"]]
    return "\n".join(lines)
