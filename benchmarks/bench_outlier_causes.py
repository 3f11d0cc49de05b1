"""Where the gross errors of pseudo depth come from (issue 50, step 1), on real rigs against
LiDAR: each point off by more than 10% is classed by what its track's other views say of the
LiDAR's 3D point (sfm_pseudo/outlier_causes.py).

    .venv/bin/python benchmarks/bench_outlier_causes.py [--realdata ../shared/realdata]
                     [--scenes ddad pandaset] [--markdown benchmarks/results/outlier_causes.md]

Scenes: the DDAD sample's scene_02 (3 frames, moving), PandaSet 002 frames 30-38 (moving), and
its frames 00-09 (standing) triangulated with the moving frames' rig calibration. The tolerance
that tells a right match from a wrong one is measured, not set: the 95th percentile of the same
reprojection over the points within 10% of their ground truth.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from common import REPO, real_rig_parser, use_realdata, write_markdown
from sfm_pseudo.cache import PSEUDO_DEPTH_FORMAT, open_cache, pseudo_depth_path, read_pseudo_depth
from sfm_pseudo.calibration.file import used_rotations
from sfm_pseudo.calibration.rig import calibrate_rig
from sfm_pseudo.config import EvalConfig, TriangulateConfig
from sfm_pseudo.evaluate_pseudo import gt_at, one_camera_tracks
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.gt import gt_depth_image
from sfm_pseudo.inlier import NEIGHBOURS, SUPPORT, inlier_prob
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.outlier_causes import (
    CLASSES,
    EDGE,
    EDGE_CHANCE_SCALE,
    TrackViews,
    classify,
    edge_chance,
    measured_tolerance,
    window_near,
)
from sfm_pseudo.outliers import DEPTH_BINS, GROSS, quartile_of
from sfm_pseudo.tracks import rig_seen_tracks
from sfm_pseudo.triangulate import triangulate

RADIUS = EvalConfig().window_radius  # evaluate-pseudo's LiDAR window
EDGE_RADIUS = EvalConfig().edge_radius  # the edge class's
FLOATS = ("depth", "sigma", "angle", "reproj", "inlier_prob")
# what a point carries that could predict its failure, oriented so that larger is worse
PREDICTORS = {
    "sigma / depth": lambda o: o["sigma"] / o["depth"],
    "1 / angle": lambda o: 1.0 / np.maximum(o["angle"], 1e-6),
    "reprojection px": lambda o: o["reproj"],
    "1 / views": lambda o: 1.0 / np.maximum(o["views"], 1),
    "1 - inlier_prob": lambda o: 1.0 - o["inlier_prob"],
}


def observations(manifest: Path, out: Path) -> dict:
    """Every written point of the scene: image index, camera, frame, uv, partner, track, depth,
    sigma, angle, reproj, views; its ground truth, whether its window holds a return at its
    depth, and how far its ground truth's point reprojects from its track's other keypoints;
    and per image (frames x ring) its K and the pose triangulate used (image_K, image_pose)."""
    m = load_manifest(manifest, check_images=False)
    views = TrackViews(m, used_rotations(out, m))
    cols: dict[str, list] = {
        k: [] for k in ("image", "camera", "frame", "uv", "partner", "track", *FLOATS, "views")
    }
    gts, nears, windows, chances = [], [], [], []
    with open_cache(pseudo_depth_path(out, m.scene), PSEUDO_DEPTH_FORMAT, manifest=m) as f:
        for t, frame in enumerate(m.frames):
            for c, name in enumerate(m.ring):
                cam = m.cameras[name]
                pts = read_pseudo_depth(f, frame.id, name, size=(cam.width, cam.height))
                i = views.add(frame, name, pts)
                img = gt_depth_image(frame, cam)[0]
                n = len(pts["depth"])
                gt = np.full(n, np.nan) if img is None else gt_at(img, pts["uv"], RADIUS)
                gts.append(gt)
                none = np.zeros(n, bool)
                for found, radius in ((nears, EDGE_RADIUS), (windows, RADIUS)):
                    found.append(
                        none if img is None else window_near(img, pts["uv"], pts["depth"], radius)
                    )
                chances.append(
                    none
                    if img is None
                    else edge_chance(img, pts["uv"], pts["depth"], gt, EDGE_RADIUS)
                )
                for key, value in (("image", i), ("camera", c), ("frame", t)):
                    cols[key].append(np.full(n, value))
                for key in ("uv", "partner", "track", *FLOATS, "views"):
                    kind = np.float64 if key in ("uv", *FLOATS) else np.int64
                    cols[key].append(np.asarray(pts[key], kind))
        reprojs = [views.reprojection(i, gt) for i, gt in enumerate(gts)]
    obs = {k: np.concatenate(v) for k, v in cols.items()}
    obs.update(
        gt=np.concatenate(gts),
        near=np.concatenate(nears),
        in_window=np.concatenate(windows),
        chance=np.concatenate(chances),
        gt_reproj=np.concatenate(reprojs),
        # per image (frames x ring), the camera triangulate used
        image_K=np.array(views.K),
        image_pose=np.array(views.pose),
    )
    return obs


def run(manifest: Path, out: Path, cfg: TriangulateConfig = TriangulateConfig()) -> dict:
    extract_matches(manifest, out)
    triangulate(manifest, out, cfg, overwrite=True)
    obs = observations(manifest, out)
    n, gt, reproj = len(obs["depth"]), obs["gt"], obs["gt_reproj"]
    rel = np.abs(obs["depth"] - gt) / gt
    tolerance = measured_tolerance(obs["depth"], gt, reproj)
    cls = classify(obs["depth"], gt, obs["near"], reproj, tolerance_px=tolerance)
    motion = one_camera_tracks(obs["track"], obs["camera"])
    rig = rig_seen_tracks(obs["track"], obs["frame"], obs["camera"])
    kind = np.where(obs["partner"] >= 0, "rig pair", "multi-view").astype(object)
    kind[~np.isin(obs["track"], rig)] = "across time"
    kind[np.isin(obs["track"], motion)] = "motion stereo"
    scored = np.isfinite(rel)
    bad = cls != None  # noqa: E711 (an object array)
    return {
        "edge": {
            "in_window": int((bad & obs["in_window"]).sum()),
            "chance": int((bad & obs["chance"]).sum()),
        },
        "points": n,
        "scored": int(scored.sum()),
        "outliers": int((cls != None).sum()),  # noqa: E711 (an object array)
        "tolerance_px": tolerance,
        "classes": cls[scored].tolist(),
        "kinds": kind[scored].tolist(),
        "gt": gt[scored].tolist(),
        "angle": obs["angle"][scored].tolist(),
        "depth": obs["depth"][scored].tolist(),
        "ranking": {
            name: ranking(f(obs)[scored], rel[scored] > GROSS) for name, f in PREDICTORS.items()
        },
        # the same against the outliers the edge class does not explain
        "ranking_not_edge": {
            name: ranking(f(obs)[scored], (rel > GROSS)[scored] & (cls[scored] != EDGE))
            for name, f in PREDICTORS.items()
        },
        "reprojection": reproj[scored].tolist(),
        "neighbours": neighbour_sweep(obs, rel, cls),
    }


# inlier_prob's gap, measured to k image neighbours with s of them agreeing (s = k: no support
# term, the gap to the neighbours' median alone)
SWEEP = {
    **{f"k = {k}": (k, SUPPORT) for k in (4, 8, 16, 32)},
    **{f"support {s}": (NEIGHBOURS, s) for s in (1, 2, 4)},
    "no support": (NEIGHBOURS, NEIGHBOURS),
}


def neighbour_sweep(obs: dict, rel: np.ndarray, cls: np.ndarray) -> dict:
    """name -> (ranking of 1 - inlier_prob with SWEEP's gap against all the outliers, the same
    against those the edge class leaves)."""
    scored = np.isfinite(rel)
    bad = (rel > GROSS)[scored]
    out = {}
    for name, (k, s) in SWEEP.items():
        prob = inlier_prob(obs["image"], obs["uv"], obs["depth"], obs["sigma"], k=k, support=s)
        doubt = 1.0 - prob
        out[name] = [ranking(doubt[scored], b) for b in (bad, bad & (cls[scored] != EDGE))]
    return out


def sweep_table(results: dict) -> list[str]:
    lines = [
        f"inlier_prob's gap (sfm_pseudo/inlier.py, NEIGHBOURS = {NEIGHBOURS}, SUPPORT = "
        f"{SUPPORT}): the highest quartile of 1 - inlier_prob over the lowest, against all the "
        "outliers / against those the edge class leaves, with the gap measured to k image "
        "neighbours, or with another number of them that must agree with a depth to make it a "
        "surface (no support: the gap to the neighbours' median alone, which doubts the right "
        "points of small objects; tests/test_moving_object.py).",
        "",
        "| scene | " + " | ".join(SWEEP) + " |",
        "|---|" + "---|" * len(SWEEP),
    ]
    ratio = lambda w: "-" if w["ratio"] is None else f"{w['ratio']:.1f}x"  # noqa: E731
    for name, r in results.items():
        cells = [" / ".join(ratio(w) for w in r["neighbours"][k]) for k in SWEEP]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines + [""]


def ranking(score: np.ndarray, bad: np.ndarray) -> dict:
    """The outlier share in each quartile of `score` (outliers.quartile_of: ties split by
    rank), and the highest quartile's over the lowest's."""
    q = quartile_of(score)
    shares = [float(bad[q == k].mean()) for k in range(4)]
    return {"quartiles": shares, "ratio": shares[3] / shares[0] if shares[0] > 0 else None}


def ranking_table(results: dict) -> list[str]:
    lines = [
        "How well what each point carries ranks the outliers: the share off by more than 10% in "
        "each quartile of the predictor (lowest to highest), and the highest over the lowest "
        "(the issue's target for a sigma or inlier probability: 4x); then the same against the "
        "outliers that the ground truth's edge class leaves.",
        "",
        "| scene | predictor | quartile shares | highest / lowest | quartile shares, edge class "
        "left out | highest / lowest |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        for pred, v in r["ranking"].items():
            cells = []
            for w in (v, r["ranking_not_edge"][pred]):
                cells.append(", ".join(f"{s:.1%}" for s in w["quartiles"]))
                cells.append("-" if w["ratio"] is None else f"{w['ratio']:.1f}x")
            lines.append(f"| {name} | {pred} | " + " | ".join(cells) + " |")
    return lines + [""]


def table(name: str, r: dict) -> list[str]:
    cls, kind = np.array(r["classes"], object), np.array(r["kinds"], object)
    gt, angle, depth = np.array(r["gt"]), np.array(r["angle"]), np.array(r["depth"])
    reproj = np.array(r["reprojection"])
    bad = cls != None  # noqa: E711
    lines = [
        f"**{name}**: {r['points']} points, {r['scored']} scored, {r['outliers']} off by more than "
        f"{GROSS:.0%} ({r['outliers'] / r['scored']:.1%}); right and wrong matches told apart at "
        f"{r['tolerance_px']:.2f} px (the 95th percentile over the points within {GROSS:.0%}).",
        "",
        f"Ground truth at an edge: {(cls == EDGE).sum()} outliers "
        f"({(cls == EDGE).sum() / bad.sum():.0%}) "
        f"agree with a LiDAR return within {EDGE_RADIUS} px, {r['edge']['in_window']} "
        f"({r['edge']['in_window'] / bad.sum():.0%}) within the scorer's {RADIUS} px; by chance "
        f"(the depth moved as far again from the ground truth, x{EDGE_CHANCE_SCALE:g}) "
        f"{r['edge']['chance'] / bad.sum():.0%} would. Without the edge class "
        f"{(bad & (cls != EDGE)).sum() / r['scored']:.1%} of the scored points are off by more "
        f"than {GROSS:.0%}.",
        "",
    ]
    kinds = sorted(set(kind[bad].tolist()))
    bins = list(zip(DEPTH_BINS[:-1], DEPTH_BINS[1:]))
    head = [
        "class",
        "outliers",
        "share",
        "median angle deg",
        "median GT reprojection px",
        "nearer than GT",
        *kinds,
        *(f"{lo:g}-{hi:g} m" for lo, hi in bins),
    ]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in CLASSES:
        sel = cls == c
        if not sel.any():
            continue
        row = [
            c,
            str(int(sel.sum())),
            f"{sel.sum() / bad.sum():.0%}",
            f"{np.median(angle[sel]):.2f}",
            f"{np.nanmedian(reproj[sel]):.1f}" if np.isfinite(reproj[sel]).any() else "-",
            f"{(depth[sel] < gt[sel]).mean():.0%}",
        ]
        row += [
            f"{(sel & (kind == k)).sum() / max((bad & (kind == k)).sum(), 1):.0%}" for k in kinds
        ]
        in_bin = [(gt >= lo) & (gt < hi) for lo, hi in bins]
        row += [f"{(sel & b).sum() / max((bad & b).sum(), 1):.0%}" for b in in_bin]
        lines.append("| " + " | ".join(row) + " |")
    totals = ["all outliers", str(int(bad.sum())), "100%", f"{np.median(angle[bad]):.2f}"]
    totals += [f"{np.nanmedian(reproj[bad]):.1f}", f"{(depth[bad] < gt[bad]).mean():.0%}"]
    totals += [f"{int((bad & (kind == k)).sum())}" for k in kinds]
    totals += [f"{int((bad & (gt >= lo) & (gt < hi)).sum())}" for lo, hi in bins]
    lines.append("| " + " | ".join(totals) + " |")
    return lines + [""]


DDAD = "DDAD scene_02 (3 frames, moving), default"
PANDASET = "PandaSet 002 frames 30-38 (moving), default"


def moving_scenes(args, tmp: Path) -> dict[str, tuple[Path, Path]]:
    """name -> (manifest, output folder) of the moving real scenes that --scenes names."""
    found = {}
    if "ddad" in args.scenes:
        found[DDAD] = (REPO / "data_manifests" / "ddad_sample" / "scene_02.json", tmp / "ddad")
    if "pandaset" in args.scenes:
        from sfm_pseudo.adapters.pandaset import convert_pandaset

        (moving,) = convert_pandaset(args.realdata / "pandaset_002_moving", tmp / "manifests")
        found[PANDASET] = (moving, tmp / "pandaset")
    return found


def main() -> None:
    ap = real_rig_parser(__doc__)
    args = ap.parse_args()
    use_realdata(args)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        scenes = moving_scenes(args, tmp)
        results = {name: run(manifest, out) for name, (manifest, out) in scenes.items()}
        if PANDASET in scenes:  # the standing frames, with the moving frames' rig calibration
            from sfm_pseudo.adapters.pandaset import convert_pandaset

            moving, out = scenes[PANDASET]
            (head,) = convert_pandaset(args.realdata / "pandaset_002_head", tmp / "manifests")
            _, rig, _ = calibrate_rig([moving], out, name="pandaset_002")
            with_rig = TriangulateConfig(rig_calibration=str(rig))
            results["PandaSet 002 frames 00-09 (standing), the moving frames' rig calibration"] = (
                run(head, out, with_rig)
            )
    lines = []
    for name, r in results.items():
        lines += table(name, r)
    lines += ranking_table(results)
    lines += sweep_table(results)
    text = "\n".join(lines)
    print(text)
    if args.markdown:
        write_markdown(
            args.markdown,
            "Where the gross errors come from: real rigs against LiDAR",
            CAVEAT + "\n\n" + text,
        )


CAVEAT = (
    "Classes (sfm_pseudo/outlier_causes.py): *ground truth at an edge*, a LiDAR return within "
    f"{EDGE_RADIUS} px of the point lies within 10% of the pseudo depth (at an occluding edge the "
    "LiDAR, mounted apart from the camera, sees background the camera does not, and the scorer's "
    "window median mixes depths); "
    "*right match, geometry*, the LiDAR point reprojects onto the track's keypoints in every other "
    "view, so the match is right and the poses, the calibration or a small angle put the depth "
    "elsewhere; *wrong match*, some view matched another point (a look-alike on its epipolar line, "
    "or, over time, an object that moved; where most of a class lies nearer than its LiDAR depth, "
    "it also holds thin structures in front of the background that the sparse LiDAR misses in the "
    "window, whose ground truth is the background); *no other view*, nothing to check. Columns by "
    "kind give "
    "each class's share of that kind's outliers, the depth columns its share by LiDAR depth; the "
    "last row counts the outliers."
)


if __name__ == "__main__":
    main()
