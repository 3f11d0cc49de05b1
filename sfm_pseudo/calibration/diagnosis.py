"""What a pair's epipolar residuals say about the rig: each residual against image row, image
column and inverse depth, and a robust linear model of the signed residual

    r = offset + per_row * (v - cy) / H + per_inverse_depth * (1 / z - median(1 / z))

(px; v the row in image b, z the match's depth; so the offset is the residual at the principal
row and the pair's median depth). A constant offset points to a rotation, a
term in 1 / depth to a translation or a camera firing at another time than its pose says (the
offset of a moved centre falls with depth), a term in the row to a rolling shutter (rows are
read at different times). evaluate-pseudo reports the model per ring pair in pseudo_eval.json
and draws the residuals in calibration_residuals.png.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..cache import MATCHES_FORMAT, calibration_path, matches_path, open_cache
from ..errors import CacheError
from ..manifest import Manifest
from ..robust import robust_spread
from ..tracks import (
    SPATIAL,
    SceneGraph,
    _fundamental,
    load_graph,
    matches_config,
    rotate_cameras,
)
from .evidence import edge_depths

MAX_POINTS = 4000  # per pair in the picture


def signed_residuals(g: SceneGraph, edges: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """(E,) signed distance (px) of each edge's keypoint in image b to its epipolar line
    F x_a, the line's normal pointing to +v (down) so that a sign means the same in every pair."""
    F = _fundamental(g, world_from_cam, g.image[edges[:, 0]], g.image[edges[:, 1]])
    xa = np.concatenate([g.uv[edges[:, 0]], np.ones((len(edges), 1))], 1)
    xb = np.concatenate([g.uv[edges[:, 1]], np.ones((len(edges), 1))], 1)
    line = np.einsum("eij,ej->ei", F, xa)
    line *= np.where(line[:, 1:2] < 0, -1.0, 1.0)
    return np.sum(xb * line, 1) / np.maximum(np.hypot(line[:, 0], line[:, 1]), 1e-300)


def residual_model(r: np.ndarray, row: np.ndarray, inv_depth: np.ndarray) -> dict:
    """Least squares of r on (1, row, 1 / z - its median) over the inliers (within 3 robust spreads
    of the median), px; None entries when there are fewer than 10."""
    ok = np.isfinite(r) & np.isfinite(row) & np.isfinite(inv_depth)
    med = np.median(r[ok]) if ok.any() else 0.0
    ok &= np.abs(r - med) <= 3 * robust_spread(np.abs(r[ok] - med)) if ok.sum() >= 5 else False
    if ok.sum() < 10:
        return {
            "matches": int(ok.sum()),
            "offset_px": None,
            "per_row_px": None,
            "per_inverse_depth_px_m": None,
            "residual_spread_px": None,
        }
    A = np.stack([np.ones(ok.sum()), row[ok], inv_depth[ok] - np.median(inv_depth[ok])], 1)
    coef, *_ = np.linalg.lstsq(A, r[ok], rcond=None)
    return {
        "matches": int(ok.sum()),
        "offset_px": float(coef[0]),
        "per_row_px": float(coef[1]),
        "per_inverse_depth_px_m": float(coef[2]),
        "residual_spread_px": robust_spread(np.abs(r[ok] - A @ coef)),
    }


def diagnose(out_dir: Path, m: Manifest) -> dict | None:
    """Per ring pair: the residual model under the given and under the applied calibration, and
    the samples for the picture ('_samples', not for JSON). None without matches.h5."""
    from .file import load_calibration

    src = matches_path(out_dir, m.scene)
    if not src.is_file():
        return None
    with open_cache(src, MATCHES_FORMAT, manifest=m) as mf:
        g = load_graph(mf, m, use_world_poses=matches_config(mf).get("use_world_poses", True))
    rotations = np.repeat(np.eye(3)[None], len(m.ring), 0)
    cal = calibration_path(out_dir, m.scene)
    if cal.is_file():
        try:
            rotations = load_calibration(cal, m)[0]
        except CacheError:
            pass  # evaluate-pseudo reports the file's problem itself (calibration_health)
    poses = {
        "given": g.world_from_cam,
        "calibrated": rotate_cameras(g.world_from_cam, g.camera, rotations),
    }
    rng = np.random.default_rng(0)
    out: dict = {}
    for k, (a, b) in enumerate(m.pairs()):
        e = g.edges[(g.kind == SPATIAL) & (g.group == k)]
        if len(e) > MAX_POINTS:
            e = e[np.sort(rng.choice(len(e), MAX_POINTS, replace=False))]
        H = m.cameras[b].height
        raw = g.raw_uv[e[:, 1]]  # rows of the raw image: rolling shutter reads those
        row = (raw[:, 1] - m.cameras[b].K[1, 2]) / H
        entry, samples = {}, {"row": raw[:, 1], "column": raw[:, 0]}
        for name, p in poses.items():
            r = signed_residuals(g, e, p)
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / edge_depths(g, e, p)
            entry[name] = residual_model(r, row, inv)
            samples[name], samples[f"{name}_inverse_depth"] = r, inv
        out[f"{a}-{b}"] = {**entry, "_samples": samples}
    return out


def save_residual_picture(folder: Path, diagnosis: dict) -> str:
    """calibration_residuals.png: a row per ring pair; the signed residual against row, column
    and inverse depth, given calibration (red) and calibrated (green), with binned medians."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..plots import _save

    pairs = list(diagnosis)
    fig, axes = plt.subplots(len(pairs), 3, figsize=(13, 2.4 * len(pairs) + 0.6), squeeze=False)
    for ax_row, pair in zip(axes, pairs):
        s = diagnosis[pair]["_samples"]
        for ax, (x_name, x_label) in zip(
            ax_row,
            (
                ("row", "image row (px)"),
                ("column", "image column (px)"),
                ("inverse_depth", "inverse depth (1/m)"),
            ),
        ):
            for name, color in (("given", "tab:red"), ("calibrated", "tab:green")):
                x = s[f"{name}_inverse_depth"] if x_name == "inverse_depth" else s[x_name]
                ax.scatter(x, s[name], s=2, alpha=0.25, color=color, rasterized=True)
                _binned_median(ax, x, s[name], color)
            spread = (
                np.nanpercentile(np.abs(np.concatenate([s["given"], s["calibrated"]])), 90)
                if len(s["row"])
                else 1
            )
            ax.set_ylim(-max(2 * spread, 1.0), max(2 * spread, 1.0))
            ax.axhline(0, color="black", lw=0.5)
            ax.set_xlabel(x_label, fontsize=8)
            ax.tick_params(labelsize=7)
        g, c = diagnosis[pair]["given"], diagnosis[pair]["calibrated"]
        ax_row[0].set_ylabel(f"{pair}\nresidual (px)", fontsize=8)
        ax_row[1].set_title(
            _model_text("given", g) + "   |   " + _model_text("calibrated", c), fontsize=8
        )
    fig.suptitle(
        "signed epipolar residual in the second image of each pair (red: given calibration, green: "
        "calibrated)\nconstant = rotation, in 1/depth = translation or timing, in the row = "
        "rolling shutter",
        fontsize=9,
        y=1 - 0.1 / fig.get_figheight(),
        va="top",
    )
    fig.subplots_adjust(
        left=0.08,
        right=0.99,
        bottom=0.06,
        top=1 - 0.8 / fig.get_figheight(),
        hspace=0.6,
        wspace=0.2,
    )
    return str(_save(fig, folder / "calibration_residuals.png"))


def _binned_median(ax, x: np.ndarray, y: np.ndarray, color: str, bins: int = 12) -> None:
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 2 * bins:
        return
    edges = np.quantile(x[ok], np.linspace(0, 1, bins + 1))
    idx = np.clip(np.searchsorted(edges, x[ok], side="right") - 1, 0, bins - 1)
    mid = [np.median(x[ok][idx == i]) for i in range(bins) if np.any(idx == i)]
    med = [np.median(y[ok][idx == i]) for i in range(bins) if np.any(idx == i)]
    ax.plot(mid, med, color=color, lw=1.5)


def _model_text(name: str, fit: dict) -> str:
    if fit["offset_px"] is None:
        return f"{name}: too few matches"
    return (
        f"{name}: offset {fit['offset_px']:+.2f} px, row {fit['per_row_px']:+.2f} px/height, "
        f"1/z {fit['per_inverse_depth_px_m']:+.2f} px m"
    )


def json_part(diagnosis: dict | None) -> dict | None:
    """The diagnosis without its samples."""
    if diagnosis is None:
        return None
    return {pair: {k: v for k, v in d.items() if k != "_samples"} for pair, d in diagnosis.items()}
