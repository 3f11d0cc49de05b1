"""Golden-file tests of the synthetic two-camera scene: rendering, calibration, F, triangulation."""

from __future__ import annotations

import numpy as np

from golden_util import check_golden
from sfm_pseudo import geometry as geo
from sfm_pseudo.gt import true_correspondences
from sfm_pseudo.images import read_image
from sfm_pseudo.manifest import load_manifest


def test_pair_scene_golden(pair_scene):
    m = load_manifest(pair_scene)
    src, dst = m.pairs()[0]
    a, b = m.cameras[src], m.cameras[dst]
    image_stats, depth_stats = [], []
    for fr in m.frames:
        for cam in m.ring:
            img = read_image(fr.images[cam]).reshape(-1, 3).astype(float)
            image_stats.append(np.r_[img.mean(0), img.std(0)].round(3).tolist())
            d = np.load(fr.depth[cam])
            depth_stats.append(
                [round(float((d > 0).mean()), 5), round(float(np.median(d[d > 0])), 4)]
            )
    fr = m.frames[0]
    T = m.cam_from_cam(fr, src=src, dst=dst)
    F = geo.fundamental_matrix(a.K, b.K, T)
    depth_i, depth_j = np.load(fr.depth[src]), np.load(fr.depth[dst])
    grid = (
        np.stack(np.meshgrid(np.arange(0, 640, 16), np.arange(0, 384, 16)), -1)
        .reshape(-1, 2)
        .astype(float)
    )
    uv_i, uv_j, vis = true_correspondences(a.K, b.K, T, depth_i, depth_j, uv_i=grid)
    X = geo.triangulate_midpoint(a.K, b.K, T, uv_i[vis], uv_j[vis])
    summary = {
        "image_mean_std_rgb": image_stats,
        "depth_valid_fraction_median": depth_stats,
        "K_src": a.K.tolist(),
        "K_dst": b.K.tolist(),
        "F": (F / np.linalg.norm(F)).tolist(),
        "grid_visible": int(vis.sum()),
        "grid_points_src": X[::7].round(5).tolist(),
    }
    check_golden(
        "pair_scene",
        summary,
        {
            "image_mean_std_rgb": 0.5,
            "depth_valid_fraction_median": 1e-3,
            "K_src": 1e-9,
            "K_dst": 1e-9,
            "F": 1e-12,
            "grid_points_src": 1e-4,
        },
    )
