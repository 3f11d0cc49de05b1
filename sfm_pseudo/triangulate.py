"""Stage `triangulate`: metric sparse pseudo depths from the filtered matches.

Each kept correspondence of a ring pair (src, dst) is triangulated with the calibrated (metric)
relative pose; it gives one point to each of its two images, with that image's depth. A point
is kept when it is in front of both cameras, reprojects within `max_reproj` px in both, has a
triangulation angle of at least `min_angle` degrees and a depth in [min_depth, max_depth] in
both images. Optional, beyond the paper:

- `max_rel_sigma`: reject points whose predicted 1-sigma depth error (from the geometry and
  `pixel_sigma` of matching noise) exceeds this fraction of their depth;
- `temporal_refine` (default): re-orient each pair's dst camera by a small rotation (at most a
  degree or so) so that the pair's depths agree with the depths each camera triangulates with
  itself between consecutive frames through the metric world poses (the `temporal` matches of
  extract-matches). Both camera centres stay put, so the baseline and the metric scale do.
  Real rigs are off by a fraction of a degree, and that error slides points along their
  epipolar lines: invisible to the epipolar residual, it biases depth by z * error / baseline;
- `refine`: re-fit the pair's relative rotation (and baseline direction, keeping its calibrated
  length) to the epipolar residual alone. Kept for comparison: on real data it makes depths
  worse, since it cannot see the error that matters (see benchmarks/bench_pseudo_ddad.py).

Output `OUT/<scene>/pseudo_depth.h5`, format `sfm-pseudo/pseudo-depth@1` (DESIGN.md):

    /<frame_id>/<camera>/    attrs: width, height
        uv (N, 2) float32, depth, sigma, angle, reproj (N,) float32, partner (N,) int16
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import h5py
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from . import geometry as geo
from .cache import MATCHES_FORMAT, PSEUDO_DEPTH_FORMAT, is_current, open_cache, write_cache
from .errors import CacheError
from .extract_matches import matches_path
from .manifest import Manifest, load_manifest

FIELDS = ("uv", "depth", "sigma", "angle", "reproj", "partner")


@dataclass(frozen=True)
class TriangulateConfig:
    method: str = "midpoint"  # midpoint | dlt
    gamma: float | None = 3.0  # epipolar threshold, original px; None = the matches cache's own
    min_depth: float = 0.5
    max_depth: float = 200.0
    max_reproj: float = 2.0  # px, in both views
    min_angle: float = 0.25  # degrees
    pixel_sigma: float = 0.5  # px, matching noise assumed for sigma
    max_rel_sigma: float | None = None  # reject sigma / depth above this
    refine: bool = False
    temporal_refine: bool = True  # re-orient each pair's dst camera to agree with temporal depths

    def __post_init__(self):
        if self.method not in geo.TRIANGULATORS:
            raise ValueError(f"unknown triangulation method '{self.method}' (midpoint or dlt)")
        if not 0 <= self.min_depth < self.max_depth:
            raise ValueError("need 0 <= min_depth < max_depth")

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS = {
    "paper": TriangulateConfig(gamma=None, min_depth=1e-6, max_depth=200.0, max_reproj=1e9, min_angle=0.0,
                               temporal_refine=False),
    "default": TriangulateConfig(),
}


def pseudo_depth_path(out_dir: Path, scene: str) -> Path:
    return Path(out_dir) / scene / "pseudo_depth.h5"


def triangulate(manifest_path: Path, out_dir: Path, cfg: TriangulateConfig = TriangulateConfig(), *,
                overwrite: bool = False) -> tuple[str, Path, dict]:
    """Triangulate one scene from OUT/<scene>/matches.h5. Returns (status, path, stats)."""
    m = load_manifest(manifest_path, check_images=False)
    src_path = matches_path(out_dir, m.scene)
    path = pseudo_depth_path(out_dir, m.scene)
    with open_cache(src_path, MATCHES_FORMAT) as mf:
        if mf.attrs["manifest_sha256"] != m.sha256:
            raise CacheError(src_path, "manifest_sha256", "made from another version of the manifest; "
                             "rerun extract-matches")
        match_cfg = json.loads(mf.attrs["config"])
        config = {"triangulate": cfg.to_dict(), "matches_config": match_cfg}
        if not overwrite and is_current(path, fmt=PSEUDO_DEPTH_FORMAT, config=config, manifest_sha256=m.sha256):
            return "skipped", path, {}
        scale = match_cfg["sift"]["scale"]
        gamma = cfg.gamma if cfg.gamma is not None else match_cfg["match"]["gamma"] / scale
        band = match_cfg["match"].get("guided_band", 0.0) / scale
        if band and gamma > band:
            raise CacheError(src_path, "config.match.guided_band",
                             f"holds only matches within {band:g} px of their epipolar lines, below gamma "
                             f"{gamma:g} px; rerun extract-matches with --guided-band >= {gamma * scale:g}")
        stats = {"points": 0, "correspondences": 0, "kept": 0, "images": 0}
        corrections = temporal_corrections(mf, m, cfg, gamma) if cfg.temporal_refine else {}
        stats["corrections_deg"] = {str(k): float(np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())))
                                    for k, R in corrections.items()}
        write_cache(path, fmt=PSEUDO_DEPTH_FORMAT, config=config, manifest_sha256=m.sha256, scene=m.scene,
                    fill=lambda f: _fill(f, mf, m, cfg, gamma, stats, corrections))
    return "done", path, stats


def _fill(f: h5py.File, mf: h5py.File, m: Manifest, cfg: TriangulateConfig, gamma: float, stats: dict,
          corrections: dict) -> dict:
    ring_index = {name: i for i, name in enumerate(m.ring)}
    for frame in m.frames:
        per_image: dict[str, list[dict]] = {name: [] for name in m.ring if name in frame.images}
        for k, (src, dst) in enumerate(m.pairs()):
            key = f"{frame.id}/pairs/{k}"
            if key not in mf:
                continue
            a, b = triangulate_pair(mf, frame.id, k, m, cfg, gamma, ring_index, stats, corrections.get(k))
            per_image[src].append(a)
            per_image[dst].append(b)
        for name, parts in per_image.items():
            cam = m.cameras[name]
            g = f.create_group(f"{frame.id}/{name}")
            g.attrs.update(width=cam.width, height=cam.height)
            for field in FIELDS:
                data = np.concatenate([p[field] for p in parts]) if parts else _empty(field)
                g.create_dataset(field, data=data)
            stats["points"] += len(g["depth"])
            stats["images"] += 1
    return stats


def _empty(field: str) -> np.ndarray:
    if field == "uv":
        return np.zeros((0, 2), np.float32)
    return np.zeros(0, np.int16 if field == "partner" else np.float32)


def triangulate_pair(mf: h5py.File, frame_id: str, k: int, m: Manifest, cfg: TriangulateConfig, gamma: float,
                     ring_index: dict, stats: dict, correction: np.ndarray | None = None) -> tuple[dict, dict]:
    """Points of one pair for its src image and its dst image (dicts of FIELDS arrays)."""
    g = mf[f"{frame_id}/pairs/{k}"]
    src, dst = str(g.attrs["src"]), str(g.attrs["dst"])
    idx = g["matches"][()]
    uv_i = mf[f"{frame_id}/{src}/keypoints"][()][idx[:, 0]].astype(np.float64)
    uv_j = mf[f"{frame_id}/{dst}/keypoints"][()][idx[:, 1]].astype(np.float64)
    K_i, K_j = m.cameras[src].K, m.cameras[dst].K
    T = np.asarray(g.attrs["cam_dst_from_cam_src"], dtype=np.float64)
    inlier = np.all(g["epipolar"][()] <= gamma, axis=1)
    if correction is not None:
        T = _rotate_dst(correction, T)
        d_j, d_i = geo.epipolar_distances(geo.fundamental_matrix(K_i, K_j, T), uv_i, uv_j)
        inlier = (d_j <= gamma) & (d_i <= gamma)
    if cfg.refine and inlier.sum() >= 20:
        T = refine_relative_pose(K_i, K_j, T, uv_i[inlier], uv_j[inlier])
        F = geo.fundamental_matrix(K_i, K_j, T)
        d_j, d_i = geo.epipolar_distances(F, uv_i, uv_j)
        inlier = (d_j <= gamma) & (d_i <= gamma)
    uv_i, uv_j = uv_i[inlier], uv_j[inlier]
    stats["correspondences"] += len(uv_i)
    X = geo.TRIANGULATORS[cfg.method](K_i, K_j, T, uv_i, uv_j)
    z_i, z_j = geo.depths_in_both(X, T)
    angle = geo.triangulation_angle(X, T)
    e_i, e_j = geo.reprojection_errors(K_i, K_j, T, X, uv_i, uv_j)
    s_i, s_j = geo.depth_sigma(K_i, K_j, T, uv_i, uv_j, pixel_sigma=cfg.pixel_sigma, method=cfg.method)
    with np.errstate(invalid="ignore"):
        keep = np.all(np.isfinite(X), axis=1)
        keep &= (z_i >= cfg.min_depth) & (z_j >= cfg.min_depth) & (z_i <= cfg.max_depth) & (z_j <= cfg.max_depth)
        keep &= (e_i <= cfg.max_reproj) & (e_j <= cfg.max_reproj) & (angle >= cfg.min_angle)
        if cfg.max_rel_sigma is not None:
            keep &= (s_i <= cfg.max_rel_sigma * z_i) & (s_j <= cfg.max_rel_sigma * z_j)
    stats["kept"] += int(keep.sum())
    reproj = np.maximum(e_i, e_j)[keep].astype(np.float32)
    common = {"angle": angle[keep].astype(np.float32), "reproj": reproj}
    a = {"uv": uv_i[keep].astype(np.float32), "depth": z_i[keep].astype(np.float32),
         "sigma": s_i[keep].astype(np.float32), "partner": np.full(keep.sum(), ring_index[dst], np.int16), **common}
    b = {"uv": uv_j[keep].astype(np.float32), "depth": z_j[keep].astype(np.float32),
         "sigma": s_j[keep].astype(np.float32), "partner": np.full(keep.sum(), ring_index[src], np.int16), **common}
    return a, b


def refine_relative_pose(K_i: np.ndarray, K_j: np.ndarray, cam_j_from_cam_i: np.ndarray, uv_i: np.ndarray,
                         uv_j: np.ndarray, *, max_rotation_deg: float = 1.0) -> np.ndarray:
    """Re-fit rotation and baseline direction to the matches (robust Sampson error), keeping |t|.

    The correction is bounded (`max_rotation_deg`): it is meant for small calibration error,
    not to re-estimate the rig.
    """
    R0, t0 = cam_j_from_cam_i[:3, :3], cam_j_from_cam_i[:3, 3]
    base = np.linalg.norm(t0)
    u0 = t0 / base
    e1 = np.cross(u0, [1.0, 0, 0] if abs(u0[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u0, e1)

    def pose(p):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(p[:3]).as_matrix() @ R0
        u = u0 + p[3] * e1 + p[4] * e2
        T[:3, 3] = base * u / np.linalg.norm(u)
        return T

    def residual(p):
        return geo.sampson_distance(geo.fundamental_matrix(K_i, K_j, pose(p)), uv_i, uv_j)

    lim = np.radians(max_rotation_deg)
    bounds = ([-lim] * 3 + [-0.05, -0.05], [lim] * 3 + [0.05, 0.05])
    res = least_squares(residual, np.zeros(5), loss="huber", f_scale=0.5, bounds=bounds)
    return pose(res.x)


def _rotate_dst(R: np.ndarray, cam_j_from_cam_i: np.ndarray) -> np.ndarray:
    """Re-orient camera j about its own centre: [R R_ji | R t_ji] keeps both centres in place."""
    C = np.eye(4)
    C[:3, :3] = R
    return C @ cam_j_from_cam_i


def _temporal_depths(mf, frame_ids: list[str], t: int, camera: str, kp_idx: np.ndarray, K: np.ndarray,
                     gamma: float, min_angle: float = 1.0, max_rel_sigma: float = 0.03):
    """Depths in `camera` at frame t of its keypoints kp_idx, triangulated with the same camera
    at t+1 (or t-1) through the world poses. Returns (selector into kp_idx, depth, sigma)."""
    uv_t = mf[f"{frame_ids[t]}/{camera}/keypoints"][()].astype(np.float64)
    sel, z, sig = [], [], []
    for key, forward in ((f"{frame_ids[t]}/temporal/{camera}", True),
                         (f"{frame_ids[t - 1]}/temporal/{camera}" if t > 0 else None, False)):
        if key is None or key not in mf:
            continue
        g = mf[key]
        idx = g["matches"][()]
        ok = np.all(g["epipolar"][()] <= gamma, axis=1)
        idx = idx[ok]
        here, there = (idx[:, 0], idx[:, 1]) if forward else (idx[:, 1], idx[:, 0])
        other_id = g.attrs["next"] if forward else frame_ids[t - 1]
        uv_o = mf[f"{other_id}/{camera}/keypoints"][()].astype(np.float64)
        T = np.asarray(g.attrs["cam_next_from_cam"], np.float64)
        T = T if forward else geo.invert_pose(T)
        lookup = np.full(len(uv_t), -1, np.int64)  # keypoint index at t -> index in the other frame
        lookup[here] = there
        pos = np.flatnonzero(lookup[kp_idx] >= 0)
        if len(pos) == 0:
            continue
        a = uv_t[kp_idx[pos]]
        b = uv_o[lookup[kp_idx[pos]]]
        X = geo.triangulate_midpoint(K, K, T, a, b)
        zi, zo = geo.depths_in_both(X, T)
        s_i, _ = geo.depth_sigma(K, K, T, a, b, pixel_sigma=1.0)
        good = (zi > 0.5) & (zo > 0.5) & (geo.triangulation_angle(X, T) >= min_angle) & (s_i <= max_rel_sigma * zi)
        sel.append(pos[good])
        z.append(zi[good])
        sig.append(s_i[good])
    if not sel:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    return np.concatenate(sel), np.concatenate(z), np.concatenate(sig)


def temporal_corrections(mf, m: Manifest, cfg: TriangulateConfig, gamma: float,
                         max_rotation_deg: float = 1.0, min_points: int = 20) -> dict[int, np.ndarray]:
    """Per ring pair, a small re-orientation of its dst camera (3x3) that makes the spatial
    depths agree with the depths each camera triangulates with itself over time.

    The epipolar residual alone cannot see the rotation that slides points along their
    epipolar lines, and that is the one that biases depth (an error of d radians shifts the
    disparity by f d). The temporal depths, from metric world poses and a larger baseline,
    observe it. The fit also keeps the Sampson error of all spatial matches small.
    """
    frame_ids = [fr.id for fr in m.frames]
    out = {}
    for k, (src, dst) in enumerate(m.pairs()):
        K_i, K_j = m.cameras[src].K, m.cameras[dst].K
        per_frame = []
        for t, fid in enumerate(frame_ids):
            key = f"{fid}/pairs/{k}"
            if key not in mf:
                continue
            g = mf[key]
            idx = g["matches"][()][np.all(g["epipolar"][()] <= gamma, axis=1)]
            uv_i = mf[f"{fid}/{src}/keypoints"][()][idx[:, 0]].astype(np.float64)
            uv_j = mf[f"{fid}/{dst}/keypoints"][()][idx[:, 1]].astype(np.float64)
            si, zi, gi = _temporal_depths(mf, frame_ids, t, src, idx[:, 0], K_i, gamma)
            sj, zj, gj = _temporal_depths(mf, frame_ids, t, dst, idx[:, 1], K_j, gamma)
            per_frame.append((np.asarray(g.attrs["cam_dst_from_cam_src"], np.float64), uv_i, uv_j,
                              (si, zi, gi), (sj, zj, gj)))
        joined = sum(len(p[3][0]) + len(p[4][0]) for p in per_frame)
        if joined < min_points:
            continue

        def residual(w):
            R = Rotation.from_rotvec(w).as_matrix()
            res = []
            for T, uv_i, uv_j, (si, zi, gi), (sj, zj, gj) in per_frame:
                T2 = _rotate_dst(R, T)
                res.append(geo.sampson_distance(geo.fundamental_matrix(K_i, K_j, T2), uv_i, uv_j))
                X = geo.triangulate_midpoint(K_i, K_j, T2, uv_i, uv_j)
                z_i, z_j = geo.depths_in_both(X, T2)
                res.append(np.nan_to_num((z_i[si] - zi) / gi, nan=1e3, posinf=1e3, neginf=-1e3))
                res.append(np.nan_to_num((z_j[sj] - zj) / gj, nan=1e3, posinf=1e3, neginf=-1e3))
            return np.concatenate(res)

        lim = np.radians(max_rotation_deg)
        sol = least_squares(residual, np.zeros(3), loss="soft_l1", f_scale=1.0, bounds=([-lim] * 3, [lim] * 3))
        out[k] = Rotation.from_rotvec(sol.x).as_matrix()
    return out


def read_pseudo_depth(f: h5py.File, frame_id: str, camera: str) -> dict[str, np.ndarray]:
    """One image's points from an open pseudo_depth.h5, as a dict of FIELDS arrays."""
    g = f[f"{frame_id}/{camera}"]
    return {field: g[field][()] for field in FIELDS}
