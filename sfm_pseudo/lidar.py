"""LiDAR ground truth: read sweeps and rasterise them into a camera with a z-buffer."""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import numpy as np

from . import geometry as geo
from .errors import InputError

if TYPE_CHECKING:  # types only: manifest imports gt, which imports this module
    from .manifest import Camera, Frame


@functools.lru_cache(maxsize=4)
def load_points(path, fmt: str) -> np.ndarray:
    """(N, 3) float64 points in the LiDAR frame, metres (read-only; the last sweeps are cached,
    since every camera of a frame projects the same sweep)."""
    try:
        if fmt == "dgp-npz":
            with np.load(path) as z:
                pts = z["data"][:, :3]
        elif fmt == "nuscenes-bin":
            pts = np.fromfile(path, dtype=np.float32).reshape(-1, 5)[:, :3]
        elif fmt == "npy":
            pts = np.load(path, allow_pickle=False)
            if pts.ndim != 2 or pts.shape[1] < 3 or not np.issubdtype(pts.dtype, np.floating):
                raise InputError(
                    path,
                    "lidar",
                    f"expected (N, 3+) floating-point points, found {pts.shape} {pts.dtype}",
                )
            pts = pts[:, :3]
        else:
            raise InputError(path, "lidar.format", f"unknown LiDAR format '{fmt}'")
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(path, "lidar", f"cannot read {fmt} point cloud ({exc})") from None
    pts = np.array(pts, dtype=np.float64)
    pts.flags.writeable = False
    return pts


def cam_from_lidar(frame: Frame, camera: Camera) -> np.ndarray:
    """World poses when both exist (motion compensated), else the static rig calibration."""
    lid = frame.lidar
    world_from_cam = frame.world_from_camera(camera)
    if lid.world_from_lidar is not None and world_from_cam is not None:
        return geo.relative_pose(lid.world_from_lidar, world_from_cam)
    rig_from_lidar = lid.rig_from_lidar if lid.rig_from_lidar is not None else np.eye(4)
    return geo.relative_pose(rig_from_lidar, camera.rig_from_cam)


def lidar_depth_image(frame: Frame, camera: Camera, *, min_z: float = 0.1) -> np.ndarray:
    """(H, W) float32 depth of the nearest LiDAR return per pixel (floor(u), floor(v)); 0 = none."""
    pts = load_points(frame.lidar.path, frame.lidar.format)
    X = geo.transform_points(cam_from_lidar(frame, camera), pts)
    X = X[X[:, 2] > min_z]
    if camera.lens.is_pinhole:
        uv, z = geo.project(camera.K, X)
    else:  # through the lens: the raw image's pixels
        uv, seen = camera.lens.project(X)
        X, uv = X[seen], uv[seen]
        z = X[:, 2]
    u, v = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
    ok = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    depth = np.full(camera.height * camera.width, np.inf)
    np.minimum.at(depth, v[ok] * camera.width + u[ok], z[ok])  # z-buffer: nearest return wins
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(camera.height, camera.width).astype(np.float32)
