"""Pictures of pseudo depth for people: points over the image by depth and by error, and
error against depth. Needs matplotlib (the `viz` extra)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .atomic import atomic_path  # noqa: E402
from .images import read_image  # noqa: E402
from .outliers import GROSS  # noqa: E402


def save_pictures(folder: Path, samples) -> list[str]:
    """samples: [(frame, camera, points dict, gt (N,))], one per camera of one frame."""
    if not samples:
        return []
    paths = [
        _overlay(folder / "pseudo_depth_points.png", samples, "depth"),
        _overlay(folder / "pseudo_depth_error.png", samples, "error"),
        _error_vs_depth(folder / "pseudo_depth_error_vs_depth.png", samples),
        _overlay(folder / "outliers.png", samples, "outliers"),
    ]
    return [str(p) for p in paths]


def _grid(n):
    cols = min(3, n)
    return (n + cols - 1) // cols, cols


def _overlay(path: Path, samples, what: str) -> Path:
    rows, cols = _grid(len(samples))
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 3.6 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (frame, cam, pts, gt) in zip(axes.ravel(), samples):
        ax.imshow(read_image(frame.images[cam]))
        uv = pts["uv"]
        title = f"{cam} frame {frame.id}: {len(uv)} points"
        if what == "depth":
            sc = ax.scatter(
                uv[:, 0],
                uv[:, 1],
                c=pts["depth"],
                s=4,
                cmap="turbo",
                vmin=0,
                vmax=max(float(np.percentile(pts["depth"], 95)) if len(uv) else 1.0, 1.0),
            )
            label = "depth (m)"
        elif what == "outliers":  # the points a network must not learn from, where they are
            ok = np.isfinite(gt)
            rel = np.full(len(uv), np.nan)
            rel[ok] = np.abs(pts["depth"][ok] - gt[ok]) / gt[ok]
            bad = rel > GROSS
            ax.scatter(uv[~bad, 0], uv[~bad, 1], c="white", s=1.5, alpha=0.4)
            sc = ax.scatter(
                uv[bad, 0], uv[bad, 1], c=np.minimum(rel[bad], 1.0), s=9, cmap="autumn_r",
                vmin=GROSS, vmax=1.0,
            )  # fmt: skip
            label = f"abs rel of the {int(bad.sum())} off by > 10%"
            if "inlier_prob" in pts:  # what the pipeline itself doubts: rings, to compare
                doubt = pts["inlier_prob"] < 0.5
                ax.scatter(
                    uv[doubt, 0], uv[doubt, 1], s=36, facecolors="none", edgecolors="cyan",
                    linewidths=0.7,
                )  # fmt: skip
                title += f", {int(doubt.sum())} doubted (cyan)"
        else:
            ok = np.isfinite(gt)
            rel = np.abs(pts["depth"][ok] - gt[ok]) / gt[ok]
            ax.scatter(uv[~ok, 0], uv[~ok, 1], c="white", s=2, alpha=0.5)
            sc = ax.scatter(uv[ok, 0], uv[ok, 1], c=rel, s=4, cmap="RdYlGn_r", vmin=0, vmax=0.2)
            label = "abs rel error (white: no GT)"
        ax.set_title(title, fontsize=9)
        fig.colorbar(sc, ax=ax, fraction=0.03, label=label)
    # A fixed layout (tight_layout measures every text's extent: 1-2 s of a 6-camera figure),
    # with 0.7 inch on the right for the last colour bar's ticks and label.
    fig.subplots_adjust(
        left=0.01,
        right=1 - 0.7 / fig.get_figwidth(),
        bottom=0.02,
        top=0.95,
        wspace=0.2,
        hspace=0.15,
    )
    return _save(fig, path)


def _error_vs_depth(path: Path, samples) -> Path:
    fig, ax = plt.subplots(figsize=(6, 4))
    errors = []
    for frame, cam, pts, gt in samples:
        ok = np.isfinite(gt)
        errors.append(np.abs(pts["depth"][ok] - gt[ok]) / gt[ok])
        ax.scatter(gt[ok], errors[-1], s=3, alpha=0.6, label=cam)
    ax.set_xlabel("ground-truth depth (m)")
    ax.set_ylabel("abs rel error")
    _log_scale(ax, np.concatenate(errors))
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, markerscale=3)
    ax.set_title("pseudo-depth error against depth")
    fig.tight_layout()
    return _save(fig, path)


def _log_scale(ax, values: np.ndarray) -> None:
    """A log y axis where there is a positive value to show (matplotlib refuses one without)."""
    if np.any(np.isfinite(values) & (values > 0)):
        ax.set_yscale("log")


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return path


def save_calibration_picture(folder: Path, calibration: dict) -> str:
    """Calibration health: per camera the applied correction (degrees), per pair the median
    epipolar residual before and after it (px, log scale) with the number of matches."""
    fig, (ax_c, ax_p) = plt.subplots(1, 2, figsize=(12, 4))
    names = list(calibration["cameras_deg"])
    ax_c.bar(
        range(len(names)),
        [calibration["cameras_deg"][n] for n in names],
        color="tab:blue" if calibration["applied"] else "tab:gray",
    )
    ax_c.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
    ax_c.set_ylabel("rotation correction, degrees")
    ax_c.set_title("per camera" + ("" if calibration["applied"] else " (refused: not applied)"))
    pairs = list(calibration["pairs"])
    x = np.arange(len(pairs))
    before = [calibration["pairs"][p]["median_before_px"] or np.nan for p in pairs]
    after = [calibration["pairs"][p]["median_after_px"] or np.nan for p in pairs]
    ax_p.bar(x - 0.2, before, 0.4, label="given calibration", color="tab:red")
    ax_p.bar(x + 0.2, after, 0.4, label="scene calibration", color="tab:green")
    for k, p in enumerate(pairs):
        ax_p.annotate(
            str(calibration["pairs"][p]["matches"]),
            (k, np.nanmax([before[k], after[k], 1e-3])),
            ha="center",
            va="bottom",
            fontsize=7,
        )
    _log_scale(ax_p, np.array(before + after, np.float64))
    ax_p.set_xticks(x, pairs, rotation=30, ha="right", fontsize=7)
    ax_p.set_ylabel("median epipolar residual, px")
    ax_p.set_title("per pair (numbers: matches)")
    ax_p.legend(fontsize=8)
    return str(_save(fig, folder / "calibration.png"))
