"""Depth evaluation: abs rel, sq rel, RMSE, RMSE log, delta < 1.25^k per camera and averaged
over cameras, scale-aware (metric) or with per-image median scaling, against dense GT or LiDAR;
and SurroundDepth's multi-view consistency of the predictions themselves."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sfm_pseudo import geometry as geo
from sfm_pseudo.gt import gt_depth_image
from sfm_pseudo.images import read_image
from sfm_pseudo.manifest import load_manifest

METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def depth_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Standard metrics (Eigen et al.) over matching 1-D arrays of positive depths."""
    thresh = np.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": float(np.mean(np.abs(gt - pred) / gt)),
        "sq_rel": float(np.mean((gt - pred) ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean((gt - pred) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
    }


CONSISTENCY_METRICS = ("abs_rel", "sq_rel", "a1")


def depth_consistency(
    depth_i: np.ndarray,
    depth_j: np.ndarray,
    K_i: np.ndarray,
    K_j: np.ndarray,
    cam_j_from_cam_i: np.ndarray,
    *,
    min_depth: float = 0.1,
    max_depth: float = 200.0,
    stride: int = 4,
) -> dict | None:
    """How well view i's depth map agrees with view j's where they overlap (SurroundDepth,
    Table 5): every `stride`-th pixel of i is lifted with its depth, moved into camera j with
    the extrinsics and compared, as a depth in j, with j's own depth at the pixel it lands on
    (nearest). depth_i (H_i, W_i), depth_j (H_j, W_j) in metres. Returns abs_rel, sq_rel, a1
    and the number of pixels compared, or None when the views do not overlap.

    Scale-ambiguous depths fail this (the extrinsics are metric); depth errors and
    occlusions between the two views also count against it.
    """
    H, W = depth_i.shape
    v, u = np.mgrid[0:H:stride, 0:W:stride].reshape(2, -1)
    z = depth_i[v, u].astype(np.float64)
    ok = (z > min_depth) & (z < max_depth)
    X = geo.transform_points(
        cam_j_from_cam_i, geo.backproject(K_i, np.stack([u[ok], v[ok]], 1), z[ok])
    )
    uv, z_j = geo.project(K_j, X)
    Hj, Wj = depth_j.shape
    with np.errstate(invalid="ignore"):
        iu, iv = np.round(uv[:, 0]), np.round(uv[:, 1])
        seen = (z_j > min_depth) & (z_j < max_depth) & (iu >= 0) & (iu < Wj) & (iv >= 0) & (iv < Hj)
    if not seen.any():
        return None
    ref = depth_j[iv[seen].astype(int), iu[seen].astype(int)].astype(np.float64)
    good = (ref > min_depth) & (ref < max_depth)
    if not good.any():
        return None
    metrics = depth_metrics(z_j[seen][good], ref[good])
    return {**{k: metrics[k] for k in CONSISTENCY_METRICS}, "pixels": int(good.sum())}


def frame_consistency(
    depth: np.ndarray, manifest, frame, *, min_depth: float = 0.1, max_depth: float = 200.0
) -> dict[str, dict]:
    """depth_consistency of every ring pair of a frame, both ways: {"SRC->DST": metrics}."""
    out = {}
    ring = {name: k for k, name in enumerate(manifest.ring)}
    for a, b in manifest.pairs():
        for src, dst in ((a, b), (b, a)):
            T = manifest.cam_from_cam(frame, src=src, dst=dst)
            r = depth_consistency(
                depth[ring[src]],
                depth[ring[dst]],
                manifest.cameras[src].K,
                manifest.cameras[dst].K,
                T,
                min_depth=min_depth,
                max_depth=max_depth,
            )
            if r is not None:
                out[f"{src}->{dst}"] = r
    return out


def predict(model, manifest, frame) -> np.ndarray:
    """Metric depth (N, H, W) of every ring camera of one frame, at the original image size
    (the `predict` verb's forward pass, predict.predict_frames)."""
    from .predict import predict_frames

    return predict_frames(model, manifest, [frame])[0]


def evaluate(
    model,
    manifests: list[Path],
    *,
    median_scaling: bool = False,
    min_depth: float = 0.1,
    max_depth: float = 200.0,
) -> dict:
    """Per-camera and mean metrics over every frame of the manifests, plus the median scale
    ratio pred / GT (1.0 means the network has the real-world scale)."""
    per_cam: dict[str, list[dict]] = {}
    per_pair: dict[str, list[dict]] = {}
    ratios = []
    for path in manifests:
        m = load_manifest(path, check_images=False)
        for frame in m.frames:
            depth = predict(model, m, frame)
            for pair, r in frame_consistency(
                depth, m, frame, min_depth=min_depth, max_depth=max_depth
            ).items():
                per_pair.setdefault(pair, []).append(r)
            for name, pred in zip(m.ring, depth):
                cam = m.cameras[name]
                gt, _ = gt_depth_image(frame, cam)
                if gt is None:
                    continue
                ok = (gt > min_depth) & (gt < max_depth)
                if ok.sum() == 0:
                    continue
                p, g = pred[ok], gt[ok].astype(np.float64)
                ratio = float(np.median(p) / np.median(g))
                ratios.append(ratio)
                if median_scaling:
                    p = p / ratio
                p = np.clip(p, min_depth, max_depth)
                per_cam.setdefault(name, []).append(depth_metrics(p, g))
    cameras = {
        c: {k: float(np.mean([r[k] for r in rows])) for k in METRICS} for c, rows in per_cam.items()
    }
    mean = {k: float(np.mean([c[k] for c in cameras.values()])) for k in METRICS} if cameras else {}
    pairs = {
        p: {k: float(np.mean([r[k] for r in rows])) for k in CONSISTENCY_METRICS}
        for p, rows in per_pair.items()
    }
    consistency = {
        "pairs": pairs,
        "mean": {k: float(np.mean([p[k] for p in pairs.values()])) for k in CONSISTENCY_METRICS}
        if pairs
        else {},
    }
    return {
        "median_scaling": median_scaling,
        "max_depth": max_depth,
        "cameras": cameras,
        "mean": mean,
        "scale_ratio_median": float(np.median(ratios)) if ratios else None,
        "images": len(ratios),
        "consistency": consistency,
    }


def save_depth_strip(
    model, manifest_path: Path, path: Path, *, frame_index: int = 0, max_depth: float = 80.0
) -> Path | None:
    """The N predicted depth maps of one frame under their images, as one PNG (needs the `viz`
    extra; returns None without matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    from sfm_pseudo.atomic import atomic_path

    m = load_manifest(manifest_path, check_images=False)
    frame = m.frames[frame_index]
    depth = predict(model, m, frame)
    n = len(m.ring)
    fig, axes = plt.subplots(2, n, figsize=(3.2 * n, 4.2), squeeze=False)
    for k, name in enumerate(m.ring):
        axes[0, k].imshow(read_image(frame.images[name]))
        axes[0, k].set_title(name, fontsize=8)
        im = axes[1, k].imshow(
            np.clip(depth[k], 0, max_depth), cmap="turbo_r", vmin=0, vmax=max_depth
        )
        for ax in axes[:, k]:
            ax.axis("off")
    fig.colorbar(im, ax=axes[1].tolist(), fraction=0.01, label="depth (m)")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)
    return path


def evaluate_checkpoint(
    checkpoint: Path,
    manifests: list[Path],
    *,
    median_scaling: bool = False,
    max_depth: float = 200.0,
    out: Path | None = None,
) -> tuple[dict, Path]:
    """The `evaluate` verb: every manifest checked for GT first (InputError, nothing written),
    the metrics of the checkpoint, a depth strip PNG and the JSON report (default: beside the
    checkpoint, <name>_eval.json). Returns (report, its path)."""
    from sfm_pseudo.atomic import write_json
    from sfm_pseudo.gt import require_ground_truth
    from sfm_pseudo.lock import output_lock
    from sfm_pseudo.owned import check_apart, check_replaceable, record
    from sfm_pseudo.run import check_writable

    from .checkpoints import model_from_checkpoint
    from .checks import check_views

    loaded = [load_manifest(m) for m in manifests]
    for m in loaded:
        require_ground_truth(m)
    out = Path(out) if out else Path(checkpoint).with_name(Path(checkpoint).stem + "_eval.json")
    strip_path = out.with_name(out.stem + "_depth.png")
    check_writable(out.parent, "out")
    check_apart([out, strip_path], [*manifests, checkpoint], option="out")
    check_replaceable([out, strip_path], out.parent)
    model = model_from_checkpoint(checkpoint)
    check_views(model, loaded, checkpoint, "manifests")
    report = evaluate(model, manifests, median_scaling=median_scaling, max_depth=max_depth)
    with output_lock(out.parent, "evaluate"):
        check_replaceable([out, strip_path], out.parent)  # again: the folder is ours only now
        strip = save_depth_strip(model, manifests[0], strip_path, max_depth=min(max_depth, 80))
        report["depth_strip"] = str(strip) if strip else None
        record([write_json(out, report), *([strip] if strip else [])], out.parent)
    return report, out
