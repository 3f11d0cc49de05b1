"""Ground truth: the depth image of a camera at a frame (dense GT or rasterised LiDAR), and
true correspondences between two views from their GT depth maps."""

from __future__ import annotations

import numpy as np

from . import geometry as geo
from .errors import InputError


def require_ground_truth(m) -> None:
    """InputError naming the manifest when no frame has dense GT or LiDAR: nothing to score."""
    if not any(fr.depth or fr.lidar is not None for fr in m.frames):
        raise InputError(
            m.file,
            "frames",
            "no ground truth (dense `depth` or `lidar`) in any frame: nothing to score against",
        )


DEPTH_DTYPES = (np.float32, np.float64)  # dense GT: metres, 0 = none


def check_depth_file(path, camera) -> None:
    """InputError naming the file and the field unless a dense GT file is a .npy of float32 or
    float64 metres with the camera's (H, W) shape; reads the header only."""
    try:
        depth = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(path, "", f"not a readable .npy depth map ({exc})") from None
    if not isinstance(depth, np.ndarray) or depth.dtype not in DEPTH_DTYPES:
        raise InputError(
            path,
            "dtype",
            f"depth map is {getattr(depth, 'dtype', type(depth).__name__)}, expected "
            "float32 or float64 metres",
        )
    if depth.shape != (camera.height, camera.width):
        raise InputError(
            path,
            "shape",
            f"depth map is {depth.shape}, camera {camera.name} is "
            f"{camera.height}x{camera.width} (H x W)",
        )


def gt_depth_image(frame, camera) -> tuple[np.ndarray | None, str | None]:
    """(depth (H, W) metres with 0 = none, "dense" | "lidar") of a camera at a frame: the dense
    GT file when the manifest names one, else its LiDAR rasterised into the camera, else (None,
    None). A dense file that is not an (H, W) array of the camera's size is an InputError."""
    if camera.name in frame.depth:
        path = frame.depth[camera.name]
        check_depth_file(path, camera)
        depth = np.load(path, allow_pickle=False)
        if not np.all(np.isfinite(depth)) or depth.min() < 0:
            raise InputError(
                path, "values", "depth map holds NaN, infinity or negative depths (0 = none)"
            )
        return depth, "dense"
    if frame.lidar is not None:
        from .lidar import lidar_depth_image

        return lidar_depth_image(frame, camera), "lidar"
    return None, None


def true_correspondences(
    K_i: np.ndarray,
    K_j: np.ndarray,
    cam_j_from_cam_i: np.ndarray,
    depth_i: np.ndarray,
    depth_j: np.ndarray,
    *,
    uv_i: np.ndarray | None = None,
    rel_tol: float = 0.02,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where pixels of image i land in image j, using i's depth and j's depth for visibility.

    uv_i: (N, 2) query pixels (rounded to read the depth); every valid pixel of i when None.
    Returns (uv_i (N, 2), uv_j (N, 2), visible (N,)): visible is True where the point has GT
    depth in i, projects inside j in front of it, and agrees with j's depth within rel_tol
    (so it is not occluded in j).
    """
    H, W = depth_i.shape
    if uv_i is None:
        v, u = np.nonzero(depth_i > 0)
        uv_i = np.stack([u, v], 1).astype(np.float64)
    uv_i = np.asarray(uv_i, dtype=np.float64)
    z_i = depth_i[geo.nearest_pixel(uv_i, depth_i.shape)].astype(np.float64)
    X_j = geo.transform_points(cam_j_from_cam_i, geo.backproject(K_i, uv_i, z_i))
    uv_j, z_j = geo.project(K_j, X_j)
    Hj, Wj = depth_j.shape
    inside = (z_i > 0) & (z_j > 0) & np.all(np.isfinite(uv_j), axis=1)
    inside &= (
        (uv_j[:, 0] > -0.5)
        & (uv_j[:, 0] < Wj - 0.5)
        & (uv_j[:, 1] > -0.5)
        & (uv_j[:, 1] < Hj - 0.5)
    )
    visible = np.zeros(len(uv_i), dtype=bool)
    idx = np.flatnonzero(inside)
    d_j = depth_j[geo.nearest_pixel(uv_j[idx], depth_j.shape)]
    visible[idx] = (d_j > 0) & (np.abs(d_j - z_j[idx]) <= rel_tol * z_j[idx])
    return uv_i, uv_j, visible
