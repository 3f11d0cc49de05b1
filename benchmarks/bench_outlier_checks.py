"""Checks against the gross errors of pseudo depth (issue 50, step 2), measured on real rigs
against LiDAR: for each thing a point carries that could predict its failure, drop the worst
share of the points by it (and, apart, the points of fewer than three views); one check looks
at a third view, the point's SIFT descriptor against the one where its 3D point projects into
an image that does not hold its track. Reported: what is kept, the median error and the share
off by more than 10%, with and without the ground truth's edge class
(sfm_pseudo/outlier_causes.py: outliers whose depth agrees with a LiDAR return a few pixels
away, at an occluding edge).

    .venv/bin/python benchmarks/bench_outlier_checks.py [--realdata ../shared/realdata]
                     [--scenes ddad pandaset] [--drop 0.1 0.25]
                     [--markdown benchmarks/results/outlier_checks.md]

A check is adopted only where it pays: a lower outlier share at no more than a tenth of the
points (the issue's floor of 0.9x). The predictors are ranked by quantile, so each row drops the
same share of points and the rows compare at equal cost.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from bench_outlier_causes import PREDICTORS, moving_scenes, observations

from common import real_rig_parser, use_realdata, write_markdown
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.inlier import neighbour_gap
from sfm_pseudo.outlier_causes import EDGE, classify, measured_tolerance
from sfm_pseudo.outliers import GROSS
from sfm_pseudo.triangulate import triangulate


def neighbour_disagreement(obs: dict) -> np.ndarray:
    """(N,) |log depth - the median log depth of the image's nearest points|: a local robust
    check against the neighbouring depths (sfm_pseudo.inlier.neighbour_gap, per image)."""
    out = np.zeros(len(obs["depth"]))
    for i in np.unique(obs["image"]):
        sel = np.flatnonzero(obs["image"] == i)
        out[sel] = neighbour_gap(obs["uv"][sel], obs["depth"][sel])
    return out


PATCH = 16.0  # px, the SIFT support a third view's descriptor is computed over (at the source)
MARGIN = 20  # px from the border, where a projection is looked at


def _descriptors(sift, image, uv: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(K, 128) unit SIFT descriptors at uv (K, 2) (upright, of diameter size (K,)); NaN rows
    where OpenCV drops a keypoint."""
    import cv2

    kps = [cv2.KeyPoint(float(u), float(v), float(d), 0) for (u, v), d in zip(uv, size)]
    got, desc = sift.compute(image, kps)
    out = np.full((len(uv), 128), np.nan, np.float32)
    where = {(round(k.pt[0], 2), round(k.pt[1], 2)): i for i, k in enumerate(got)}
    for a, (u, v) in enumerate(uv):
        i = where.get((round(float(u), 2), round(float(v), 2)))
        if i is not None:
            out[a] = desc[i] / max(float(np.linalg.norm(desc[i])), 1e-6)
    return out


def third_view_distance(manifest: Path, obs: dict) -> np.ndarray:
    """(N,) a third view for each point: its 3D point projected into every image that does not
    hold its track (in front, inside), the SIFT descriptor there (scaled by the depth ratio)
    against the one at the point's own keypoint; the smallest distance over those images, NaN
    where there is none. A right depth lands on the same surface in some other view."""
    import cv2

    from sfm_pseudo.manifest import load_manifest
    from sfm_pseudo.outlier_causes import lift

    m = load_manifest(manifest, check_images=False)
    K, poses = obs["image_K"], obs["image_pose"]  # the order of observations' image index
    images = [
        cv2.imread(str(m.image_root / frame.images[name]), cv2.IMREAD_GRAYSCALE)
        for frame in m.frames
        for name in m.ring
    ]
    sift, n = cv2.SIFT_create(), len(obs["depth"])
    X, source = np.zeros((n, 3)), np.full((n, 128), np.nan, np.float32)
    for i in range(len(images)):
        sel = np.flatnonzero(obs["image"] == i)
        X[sel] = lift(obs["uv"][sel], obs["depth"][sel], K[i], poses[i])
        source[sel] = _descriptors(sift, images[i], obs["uv"][sel], np.full(len(sel), PATCH))
    holds = set(zip(obs["track"].tolist(), obs["image"].tolist()))
    best = np.full(n, np.inf)
    for j, image in enumerate(images):
        H, W = image.shape
        cam_from_world = np.linalg.inv(poses[j])
        Xc = X @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        z = Xc[:, 2]
        uv = (Xc[:, :2] / np.maximum(z, 1e-6)[:, None]) @ K[j][:2, :2].T + K[j][:2, 2]
        inside = (uv[:, 0] > MARGIN) & (uv[:, 0] < W - MARGIN)
        inside &= (uv[:, 1] > MARGIN) & (uv[:, 1] < H - MARGIN)
        ok = (z > 0.5) & inside & (obs["image"] != j) & np.isfinite(source[:, 0])
        sel = np.array([p for p in np.flatnonzero(ok) if (obs["track"][p], j) not in holds], int)
        if not len(sel):
            continue
        size = np.clip(PATCH * obs["depth"][sel] / z[sel], 4.0, 64.0)
        there = _descriptors(sift, image, uv[sel], size)
        dist = np.linalg.norm(there - source[sel], axis=1)
        best[sel] = np.fmin(best[sel], np.where(np.isfinite(dist), dist, np.inf))
    return np.where(np.isfinite(best), best, np.nan)


# 1 / views is integer and mostly tied: its check is the explicit one below
CHECKS = {
    **{k: v for k, v in PREDICTORS.items() if k != "1 / views"},
    "log-depth gap to the image neighbours (inlier.neighbour_gap)": neighbour_disagreement,
}


def scene_rows(manifest: Path, out: Path, drops: list[float]) -> list[dict]:
    extract_matches(manifest, out)
    triangulate(manifest, out, overwrite=True)
    obs = observations(manifest, out)
    gt, depth = obs["gt"], obs["depth"]
    with np.errstate(invalid="ignore"):
        rel = np.abs(depth - gt) / gt
    tolerance = measured_tolerance(depth, gt, obs["gt_reproj"])
    cls = classify(depth, gt, obs["near"], obs["gt_reproj"], tolerance_px=tolerance)
    scored, bad = np.isfinite(rel), np.isfinite(rel) & (rel > GROSS)
    not_edge = bad & (cls != EDGE)

    def row(name: str, keep: np.ndarray) -> dict:
        s = scored & keep
        return {
            "check": name,
            "points": float(keep.mean()),
            "median": float(np.median(rel[s])),
            "gross": float(bad[s].mean()),
            "gross_not_edge": float(not_edge[s].mean()),
        }

    rows = [
        row("none (the default)", np.ones(len(depth), bool)),
        row("three views or more", obs["views"] >= 3),
    ]
    scores = {name: f(obs) for name, f in CHECKS.items()}
    # a point without a third view is never dropped by that check (NaN: kept)
    scores["third-view descriptor distance"] = third_view_distance(manifest, obs)
    for name, score in scores.items():
        tested = np.isfinite(score)
        for drop in drops:
            cut = np.quantile(score[tested], max(0.0, 1 - drop / tested.mean()))
            keep = ~tested | (score <= cut)
            rows.append(row(f"{name}: worst {drop:.0%} dropped", keep))
    return rows


def table(name: str, rows: list[dict]) -> list[str]:
    base = rows[0]
    lines = [
        f"**{name}**",
        "",
        "| check | points kept | median abs rel | off by >10% | the same, edge class left out | "
        "outlier share / the default's |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['check']} | {r['points']:.0%} | {r['median']:.4f} | {r['gross']:.1%} | "
            f"{r['gross_not_edge']:.1%} | {r['gross'] / base['gross']:.2f}x |"
        )
    return lines + [""]


def main() -> None:
    ap = real_rig_parser(__doc__)
    ap.add_argument("--drop", type=float, nargs="+", default=[0.1, 0.25])
    args = ap.parse_args()
    use_realdata(args)
    with tempfile.TemporaryDirectory() as d:
        results = {
            name: scene_rows(manifest, out, args.drop)
            for name, (manifest, out) in moving_scenes(args, Path(d)).items()
        }
    lines = []
    for name, rows in results.items():
        lines += table(name, rows)
    text = "\n".join(lines)
    print(text)
    if args.markdown:
        title = "Checks against the gross errors: real rigs against LiDAR"
        write_markdown(args.markdown, title, text)


if __name__ == "__main__":
    main()
