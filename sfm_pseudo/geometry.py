"""Two-view geometry of a calibrated rig: poses, epipolar geometry, triangulation, uncertainty.

Pure, vectorised numpy. Conventions (docs/formats.md): pixels are OpenCV's ((0, 0) is the centre of
the top-left pixel), cameras are OpenCV optical frames, transforms are 4x4 and named
`a_from_b` (they map points in frame b to frame a). Shapes use `*` for any leading batch
dimensions and `N` for points.

For a pair (i, j) the relative pose is `cam_j_from_cam_i = [R | t]`, so a point X_i in camera
i's frame is R X_i + t in camera j's frame, and the fundamental matrix satisfies
x_j^T F x_i = 0 with F = K_j^-T [t]x R K_i^-1.
"""

from __future__ import annotations

import numpy as np

# ---------------------------------------------------------------------------------------
# Rigid transforms
# ---------------------------------------------------------------------------------------


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix [v]x: (*, 3) -> (*, 3, 3), so that skew(a) @ b = a x b."""
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def invert_pose(a_from_b: np.ndarray) -> np.ndarray:
    """b_from_a from a_from_b, (*, 4, 4), using R^T instead of a general inverse."""
    T = np.asarray(a_from_b, dtype=np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3:]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def relative_pose(ref_from_cam_i: np.ndarray, ref_from_cam_j: np.ndarray) -> np.ndarray:
    """cam_j_from_cam_i (*, 4, 4) from two poses in a common frame (rig or world).

    Pass T_rig_from_cam for the static calibration, or per-frame T_world_from_cam (which also
    carries the motion between the two capture times).
    """
    return invert_pose(ref_from_cam_j) @ np.asarray(ref_from_cam_i, dtype=np.float64)


def nearest_pixel(uv: np.ndarray, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Row and column (N,) int of the pixel nearest to each uv (N, 2, OpenCV convention: pixel
    centres at integers), clipped into an image of `shape` (H, W, ...): index with img[rows,
    cols]."""
    h, w = shape[:2]
    return (
        np.clip(np.round(uv[:, 1]).astype(np.int64), 0, h - 1),
        np.clip(np.round(uv[:, 0]).astype(np.int64), 0, w - 1),
    )


def transform_points(b_from_a: np.ndarray, X_a: np.ndarray) -> np.ndarray:
    """Map points (*, N, 3) from frame a to frame b with a (4, 4) or (*, 4, 4) transform."""
    T = np.asarray(b_from_a, dtype=np.float64)
    return X_a @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of the same camera after resizing the image by (sx, sy), pixel-centre convention.

    With (0, 0) at the centre of the top-left pixel, u' = (u + 0.5) sx - 0.5.
    """
    K2 = np.array(K, dtype=np.float64)
    K2[0, 0] *= sx
    K2[0, 1] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K2[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) * sy - 0.5
    return K2


# ---------------------------------------------------------------------------------------
# Projection
# ---------------------------------------------------------------------------------------


def project(K: np.ndarray, X_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of camera-frame points (*, N, 3) -> (uv (*, N, 2), z (*, N)).

    Points with z <= 0 give non-finite or meaningless uv; check `z` (cheirality) yourself.
    """
    X = np.asarray(X_cam, dtype=np.float64)
    z = X[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = X / z[..., None]
    uv = x @ np.swapaxes(np.asarray(K, dtype=np.float64), -1, -2)
    return uv[..., :2], z


def pixel_rays(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Unnormalised viewing rays K^-1 [u, v, 1] (*, N, 3), with z = 1."""
    uv = np.asarray(uv, dtype=np.float64)
    h = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], -1)
    return h @ np.swapaxes(np.linalg.inv(K), -1, -2)


def backproject(K: np.ndarray, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Camera-frame points (*, N, 3) at depth z (*, N) along the rays of pixels uv (*, N, 2)."""
    return pixel_rays(K, uv) * np.asarray(depth, dtype=np.float64)[..., None]


# ---------------------------------------------------------------------------------------
# Epipolar geometry
# ---------------------------------------------------------------------------------------


def essential_matrix(cam_j_from_cam_i: np.ndarray) -> np.ndarray:
    """E = [t]x R (*, 3, 3), with x_j^T E x_i = 0 for normalised rays."""
    T = np.asarray(cam_j_from_cam_i, dtype=np.float64)
    return skew(T[..., :3, 3]) @ T[..., :3, :3]


def rotation_matrices(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation vectors (*, 3), radians -> rotation matrices (*, 3, 3)."""
    rotvec = np.asarray(rotvec, np.float64)
    theta = np.linalg.norm(rotvec, axis=-1)[..., None, None]
    K = skew(rotvec / np.where(theta[..., 0] > 0, theta[..., 0], 1.0))
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def fundamental_matrix(
    K_i: np.ndarray, K_j: np.ndarray, cam_j_from_cam_i: np.ndarray
) -> np.ndarray:
    """F = K_j^-T [t]x R K_i^-1 (*, 3, 3), x_j^T F x_i = 0 in pixels."""
    Kj_inv = np.linalg.inv(K_j)
    return np.swapaxes(Kj_inv, -1, -2) @ essential_matrix(cam_j_from_cam_i) @ np.linalg.inv(K_i)


def homogeneous(uv: np.ndarray) -> np.ndarray:
    uv = np.asarray(uv, dtype=np.float64)
    return np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], -1)


def epipolar_distances(
    F: np.ndarray, uv_i: np.ndarray, uv_j: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Point-to-epipolar-line distances in pixels, (*, N) each.

    Returns (d_j, d_i): d_j is the distance of uv_j to the line F x_i in image j, d_i the
    distance of uv_i to the line F^T x_j in image i.
    """
    xi, xj = homogeneous(uv_i), homogeneous(uv_j)
    Ft = np.swapaxes(F, -1, -2)
    lj = xi @ Ft  # lines in image j: (F x_i)^T
    li = xj @ np.asarray(F, dtype=np.float64)  # lines in image i: (F^T x_j)^T
    num = np.abs(np.sum(xj * lj, -1))
    with np.errstate(divide="ignore", invalid="ignore"):
        d_j = num / np.hypot(lj[..., 0], lj[..., 1])
        d_i = num / np.hypot(li[..., 0], li[..., 1])
    return d_j, d_i


def sampson_distance(F: np.ndarray, uv_i: np.ndarray, uv_j: np.ndarray) -> np.ndarray:
    """First-order geometric error (pixels, not squared) of correspondences, (*, N)."""
    xi, xj = homogeneous(uv_i), homogeneous(uv_j)
    lj = xi @ np.swapaxes(F, -1, -2)
    li = xj @ np.asarray(F, dtype=np.float64)
    num = np.sum(xj * lj, -1)
    den = lj[..., 0] ** 2 + lj[..., 1] ** 2 + li[..., 0] ** 2 + li[..., 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.abs(num) / np.sqrt(den)


# ---------------------------------------------------------------------------------------
# Triangulation
# ---------------------------------------------------------------------------------------


def triangulate_midpoint(
    K_i: np.ndarray,
    K_j: np.ndarray,
    cam_j_from_cam_i: np.ndarray,
    uv_i: np.ndarray,
    uv_j: np.ndarray,
) -> np.ndarray:
    """Midpoint of the shortest segment between the two viewing rays, in camera i (N, 3).

    Parallel rays give non-finite points (check with `triangulation_angle`).
    """
    R, t = cam_j_from_cam_i[:3, :3], cam_j_from_cam_i[:3, 3]
    a = pixel_rays(K_i, uv_i)  # ray of camera i through the origin
    b = pixel_rays(K_j, uv_j) @ R  # ray of camera j, rotated into camera i (R^T b)
    c = -R.T @ t  # centre of camera j in camera i
    aa, bb, ab = np.sum(a * a, -1), np.sum(b * b, -1), np.sum(a * b, -1)
    ac, bc = a @ c, b @ c
    with np.errstate(divide="ignore", invalid="ignore"):
        den = aa * bb - ab * ab
        s = (bb * ac - ab * bc) / den
        r = (ab * ac - aa * bc) / den
    return 0.5 * (s[..., None] * a + c + r[..., None] * b)


def triangulate_dlt(
    K_i: np.ndarray,
    K_j: np.ndarray,
    cam_j_from_cam_i: np.ndarray,
    uv_i: np.ndarray,
    uv_j: np.ndarray,
) -> np.ndarray:
    """Linear (DLT) triangulation in camera i (N, 3), one batched 4x4 SVD per point.

    Works on normalised rays rather than pixels, which keeps the system well conditioned.
    """
    a = pixel_rays(K_i, uv_i)
    b = pixel_rays(K_j, uv_j)
    P_i = np.hstack([np.eye(3), np.zeros((3, 1))])
    P_j = np.asarray(cam_j_from_cam_i, dtype=np.float64)[:3, :]
    A = np.stack(
        [
            a[:, 0:1] * P_i[2] - P_i[0],
            a[:, 1:2] * P_i[2] - P_i[1],
            b[:, 0:1] * P_j[2] - P_j[0],
            b[:, 1:2] * P_j[2] - P_j[1],
        ],
        axis=1,
    )  # (N, 4, 4)
    _, _, Vt = np.linalg.svd(A)
    Xh = Vt[:, -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        return Xh[:, :3] / Xh[:, 3:4]


TRIANGULATORS = {"midpoint": triangulate_midpoint, "dlt": triangulate_dlt}


def triangulation_angle(X_i: np.ndarray, cam_j_from_cam_i: np.ndarray) -> np.ndarray:
    """Angle in degrees (N,) between the rays from both camera centres to X (camera i frame)."""
    c_j = -cam_j_from_cam_i[:3, :3].T @ cam_j_from_cam_i[:3, 3]
    ra, rb = X_i, X_i - c_j
    cos = np.sum(ra * rb, -1) / (np.linalg.norm(ra, axis=-1) * np.linalg.norm(rb, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def depths_in_both(X_i: np.ndarray, cam_j_from_cam_i: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """z of X (N, 3, camera i frame) in camera i and in camera j, (N,) each."""
    return X_i[..., 2], transform_points(cam_j_from_cam_i, X_i)[..., 2]


def reprojection_errors(
    K_i: np.ndarray,
    K_j: np.ndarray,
    cam_j_from_cam_i: np.ndarray,
    X_i: np.ndarray,
    uv_i: np.ndarray,
    uv_j: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel distances (N,) between the projections of X (camera i frame) and the observations."""
    p_i, _ = project(K_i, X_i)
    p_j, _ = project(K_j, transform_points(cam_j_from_cam_i, X_i))
    return np.linalg.norm(p_i - uv_i, axis=-1), np.linalg.norm(p_j - uv_j, axis=-1)


def depth_sigma(
    K_i: np.ndarray,
    K_j: np.ndarray,
    cam_j_from_cam_i: np.ndarray,
    uv_i: np.ndarray,
    uv_j: np.ndarray,
    *,
    pixel_sigma: float = 0.5,
    method: str = "midpoint",
    step: float = 0.25,
) -> tuple[np.ndarray, np.ndarray]:
    """1-sigma depth uncertainty (metres) of triangulated points in camera i and camera j.

    First-order propagation of isotropic pixel noise (`pixel_sigma`, px, on each of the four
    image coordinates) through the triangulation; the Jacobian is taken by central differences
    of the vectorised triangulator (8 extra triangulations in all, no per-point loop). The
    familiar z^2 sigma / (f b) is the special case of a fronto-parallel stereo pair.
    Returns (sigma_i (N,), sigma_j (N,)).
    """
    tri = TRIANGULATORS[method]
    uv_i, uv_j = np.asarray(uv_i, np.float64), np.asarray(uv_j, np.float64)
    var_i = np.zeros(len(uv_i))
    var_j = np.zeros(len(uv_i))
    for side in (0, 1):
        for axis in (0, 1):
            d = np.zeros(2)
            d[axis] = step
            ends = []
            for sgn in (1.0, -1.0):
                a = uv_i + sgn * d if side == 0 else uv_i
                b = uv_j + sgn * d if side == 1 else uv_j
                ends.append(depths_in_both(tri(K_i, K_j, cam_j_from_cam_i, a, b), cam_j_from_cam_i))
            var_i += ((ends[0][0] - ends[1][0]) / (2 * step)) ** 2
            var_j += ((ends[0][1] - ends[1][1]) / (2 * step)) ** 2
    return pixel_sigma * np.sqrt(var_i), pixel_sigma * np.sqrt(var_j)


def regularised(A: np.ndarray) -> np.ndarray:
    """(T, 3, 3) normal matrices nudged by 1e-12 of their trace: parallel rays (rank 2) give a
    finite, far point that the angle test removes, instead of a singular solve."""
    return A + (1e-12 * np.trace(A, axis1=1, axis2=2) + 1e-30)[:, None, None] * np.eye(3)


def solve_normal(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched solve of (T, 3, 3) x = (T, 3)."""
    return np.linalg.solve(regularised(A), b[:, :, None])[:, :, 0]
