"""Lens models: raw image pixels <-> rays of the camera, under COLMAP's model names.

Conventions (docs/formats.md): the camera frame is OpenCV's (x right, y down, z forward), pixel
centres at integers, K the (3, 3) intrinsics with its skew. A ray is a unit vector (N, 3) in the
camera frame; `project` maps rays (or any points: only their direction counts) to raw pixels,
`unproject` raw pixels to rays. The models and their coefficients:

    PINHOLE          none
    SIMPLE_RADIAL    k                          (the radial-tangential model, k1 = k)
    RADIAL           k1 k2
    OPENCV           k1 k2 p1 p2                OpenCV's radial-tangential model
    FULL_OPENCV      k1 k2 p1 p2 k3 k4 k5 k6    ... with the rational radial term
    OPENCV_FISHEYE   k1 k2 k3 k4                Kannala-Brandt, OpenCV's cv2.fisheye
    MEI              xi k1 k2 p1 p2             the unified model (Mei; OpenCV's cv2.omnidir):
                                                the unit sphere seen from xi behind its centre,
                                                then radial-tangential; not one of COLMAP's

The radial-tangential models see only points in front of the camera (z > 0). The fisheye model
works on the angle theta to the optical axis, so it covers fields of view beyond 180 degrees:
cv2.fisheye's functions take x / z and stop at 90 degrees, which is why OPENCV_FISHEYE is written
here (and checked against cv2.fisheye within its range). Unprojection of the radial-tangential
models is OpenCV's iterative undistortion (cv2.undistortPoints with a termination criterion) refined
by Newton steps on the forward model, so that unproject inverts project to below 1e-6 px.

Every model is valid only where its mapping is monotonic: `check_lens` refuses coefficients whose
radius folds back before it reaches the image's corners, and `Lens.max_angle` is the largest
angle to the axis that projects (rays beyond it are flagged invalid by `project`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

# model name -> its coefficients, in order
MODELS: dict[str, tuple[str, ...]] = {
    "PINHOLE": (),
    "SIMPLE_RADIAL": ("k",),
    "RADIAL": ("k1", "k2"),
    "OPENCV": ("k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
    "OPENCV_FISHEYE": ("k1", "k2", "k3", "k4"),
    "MEI": ("xi", "k1", "k2", "p1", "p2"),
}
# models COLMAP has no camera of (export-colmap refuses them)
NOT_IN_COLMAP = ("MEI",)
FISHEYE = ("OPENCV_FISHEYE",)
# rays at least this far from the optical axis have no ideal-pinhole pixel (Lens.to_ideal)
MAX_IDEAL_DEG = 80.0
_NEWTON_STEPS = 8


@dataclass(frozen=True, eq=False)
class Lens:
    """A camera's intrinsics and lens model.

    Args:
        K: (3, 3) intrinsics, px.
        width: image width, px.
        height: image height, px.
        model: one of MODELS.
        coeffs: (C,) the model's coefficients, in the order of MODELS[model].
    """

    K: np.ndarray
    width: int
    height: int
    model: str = "PINHOLE"
    coeffs: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self):
        problem = check_lens(
            self.model, np.asarray(self.coeffs, float), self.K, self.width, self.height
        )
        if problem:
            raise ValueError(problem)

    @property
    def is_pinhole(self) -> bool:
        """A pinhole: the model, or a radial-tangential one without distortion (a fisheye
        without coefficients is equidistant, not a pinhole)."""
        return self.model == "PINHOLE" or (self.model not in FISHEYE and not np.any(self.coeffs))

    @property
    def max_angle(self) -> float:
        """The largest angle to the optical axis (radians) within the model's monotonic range."""
        return _monotonic_angle(self.model, np.asarray(self.coeffs, float))

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) of points or rays (N, 3), and whether each is valid (N,) bool: in front
        of a radial-tangential camera, within the monotonic range of the model. Invalid
        points get the pixel of the model's formula all the same (finite where it is)."""
        return project(self.model, self.coeffs, self.K, points)

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """Unit rays (N, 3) of raw pixels (N, 2)."""
        return unproject(self.model, self.coeffs, self.K, uv)

    def points_at_depth(self, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) at raw pixels uv (N, 2) with depths z (N,) along the
        optical axis."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if self.is_pinhole:
            rays = np.linalg.solve(self.K, np.c_[uv, np.ones(len(uv))].T).T
        else:
            rays = self.unproject(uv)
            rays = rays / rays[:, 2:3]
        return rays * np.asarray(z, dtype=np.float64).reshape(-1, 1)

    def to_ideal(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of an ideal pinhole with the same K that see the rays of raw pixels uv
        (N, 2): the unit of every geometric threshold of the pipeline. NaN for rays
        MAX_IDEAL_DEG or more from the axis, where a pinhole's pixels run off to infinity. A
        pinhole's pixels are returned as they are."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if self.is_pinhole:
            return uv.copy()
        rays = self.unproject(uv)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = _to_pixels(self.K, rays[:, :2] / rays[:, 2:3])
        out[rays[:, 2] <= math.cos(math.radians(MAX_IDEAL_DEG))] = np.nan
        return out

    def from_ideal(self, uv: np.ndarray) -> np.ndarray:
        """Raw pixels (N, 2) of ideal-pinhole pixels (N, 2): the inverse of to_ideal."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if self.is_pinhole:
            return uv.copy()
        xy = _to_normalized(self.K, uv)
        return self.project(np.concatenate([xy, np.ones((len(xy), 1))], 1))[0]


def check_lens(
    model: str, coeffs: np.ndarray, K: np.ndarray, width: int, height: int
) -> str | None:
    """Why a lens cannot be used, or None: an unknown model, the wrong number of coefficients,
    a coefficient that is not finite, or a mapping that is not monotonic out to the image's
    farthest corner (the radius folds back, so two rays would meet at one pixel)."""
    if model not in MODELS:
        return f"unknown model '{model}' (one of {', '.join(MODELS)})"
    names = MODELS[model]
    coeffs = np.asarray(coeffs, dtype=np.float64).ravel()
    if len(coeffs) != len(names):
        hint = " (for k3, use FULL_OPENCV with k4 = k5 = k6 = 0)" if model == "OPENCV" else ""
        return (
            f"{model} takes {len(names)} coefficients ({', '.join(names) or 'none'}), got "
            f"{len(coeffs)}{hint}"
        )
    if not np.all(np.isfinite(coeffs)):
        return "coefficients must be finite numbers"
    if not np.any(coeffs):
        return None
    angle, folds = _fold(model, tuple(coeffs.tolist()))
    corner = _farthest_corner_radius(K, width, height)
    reach = _distorted_radius(model, coeffs, angle)
    # a fisheye whose radius grows up to 180 degrees may leave its corners unseen (black)
    if folds and reach < corner:
        return (
            f"{model} {list(map(float, coeffs))} is not monotonic over the image: its radius "
            f"folds back at {reach * K[0, 0]:.0f} px from the principal point, the image "
            f"reaches {corner * K[0, 0]:.0f} px"
        )
    K = np.asarray(K, np.float64)
    return _full_model_problem(model, tuple(coeffs.tolist()), tuple(K.ravel()), width, height)


LENS_CHECK_GRID = 41  # pixels a side of the grid the full model is checked on (edges included)
LENS_ROUND_TRIP_PX = 0.05  # a pixel's ray must project back this close to it


@functools.lru_cache(maxsize=64)  # every load of a manifest asks again, for each camera
def _full_model_problem(
    model: str, coeffs: tuple[float, ...], K: tuple[float, ...], width: int, height: int
) -> str | None:
    """Why the full model (tangential terms and the MEI sphere included) fails over the image,
    or None: every pixel of a grid spanning it has a ray, the ray projects back to that pixel,
    and (radial-tangential models) the mapping keeps its orientation (a positive Jacobian) over
    every undistorted point whose image lands in the picture, so no two rays meet at a pixel."""
    coeffs, K = np.array(coeffs), np.array(K).reshape(3, 3)
    u, v = np.meshgrid(
        np.linspace(-0.5, width - 0.5, LENS_CHECK_GRID),
        np.linspace(-0.5, height - 0.5, LENS_CHECK_GRID),
    )
    uv = np.stack([u.ravel(), v.ravel()], 1)
    with np.errstate(all="ignore"):
        rays = unproject(model, coeffs, K, uv)
        back, valid = project(model, coeffs, K, rays)
        err = np.where(np.all(np.isfinite(back), 1), np.linalg.norm(back - uv, axis=1), np.inf)
    bad = ~(np.all(np.isfinite(rays), 1) & valid & (err < LENS_ROUND_TRIP_PX))
    label = f"{model} {list(map(float, coeffs))}"
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        return (
            f"{label} has no ray that maps back to pixel ({uv[k, 0]:.1f}, {uv[k, 1]:.1f}) "
            f"(off by {err[k]:.3g} px): the lens folds or overflows over the image"
        )
    if model in FISHEYE or model == "PINHOLE":
        return None  # radial only: the monotonic range above is the whole condition
    return _fold_inside(model, coeffs, K, uv, width, height, label)


def _fold_inside(model, coeffs, K, uv, width, height, label) -> str | None:
    """Whether the radial-tangential part turns over (Jacobian <= 0) anywhere its image lies in
    the picture, on a grid over the undistorted points of the image's pixels."""
    c = opencv_coefficients(model, coeffs)
    with np.errstate(all="ignore"):
        xy = _undistort_radtan(model, coeffs, K, _to_normalized(K, uv))
        lo, hi = xy.min(0), xy.max(0)
        pad = 0.05 * (hi - lo)
        gx, gy = np.meshgrid(
            np.linspace(lo[0] - pad[0], hi[0] + pad[0], 4 * LENS_CHECK_GRID),
            np.linspace(lo[1] - pad[1], hi[1] + pad[1], 4 * LENS_CHECK_GRID),
        )
        grid = np.stack([gx.ravel(), gy.ravel()], 1)
        pix = _to_pixels(K, _radtan(c, grid))
        inside = np.all((pix >= -0.5) & (pix <= [width - 0.5, height - 0.5]), 1)
        det = np.linalg.det(_radtan_jacobian(c, grid[inside]))
    if len(det) and not np.all(det > 0):
        k = int(np.flatnonzero(~(det > 0))[0])
        at = pix[inside][k]
        return f"{label} folds the image back near pixel ({at[0]:.0f}, {at[1]:.0f})"
    return None


def project(
    model: str, coeffs: np.ndarray, K: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Raw pixels (N, 2) of camera-frame points or rays (N, 3), and valid (N,) bool."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    coeffs = np.asarray(coeffs, dtype=np.float64)
    xd, valid = _distort_rays(model, coeffs, p)
    return _to_pixels(K, xd), valid


def unproject(model: str, coeffs: np.ndarray, K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Unit rays (N, 3) of raw pixels (N, 2)."""
    xd = _to_normalized(K, np.asarray(uv, dtype=np.float64).reshape(-1, 2))
    coeffs = np.asarray(coeffs, dtype=np.float64)
    if model in FISHEYE:
        return _fisheye_rays(coeffs, xd)
    if model == "PINHOLE" or not np.any(coeffs):
        xy = xd
    else:
        xy = _undistort_radtan(model, coeffs, K, xd)
    if model == "MEI":
        return _mei_rays(coeffs[0], xy)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], 1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def opencv_coefficients(model: str, coeffs: np.ndarray) -> np.ndarray:
    """The (8,) distCoeffs of OpenCV's radial-tangential functions (k1 k2 p1 p2 k3 k4 k5 k6) of a
    radial-tangential model."""
    c = dict(zip(MODELS[model], np.asarray(coeffs, dtype=np.float64)))
    c.setdefault("k1", c.pop("k", 0.0))
    c.pop("xi", None)  # MEI: the radial-tangential part after the sphere
    return np.array([c.get(k, 0.0) for k in MODELS["FULL_OPENCV"]])


# --- the models ----------------------------------------------------------------------------------


def _distort_rays(model: str, coeffs: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distorted normalized coordinates (N, 2) of points (N, 3), and valid (N,)."""
    max_angle = _monotonic_angle(model, coeffs)
    r_xy = np.hypot(p[:, 0], p[:, 1])
    theta = np.arctan2(r_xy, p[:, 2])
    valid = theta <= max_angle
    if model in FISHEYE:
        k1, k2, k3, k4 = coeffs
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        # (x, y) / r_xy, and the axis itself where r_xy = 0
        scale = np.divide(theta_d, r_xy, out=np.zeros_like(r_xy), where=r_xy > 0)
        scale = np.where(r_xy > 0, scale, 1.0 / np.maximum(p[:, 2], 1e-300))
        return p[:, :2] * scale[:, None], valid & (np.linalg.norm(p, axis=1) > 0)
    if model == "MEI":  # the unit sphere, projected from xi behind its centre
        s = p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-300)
        denom = s[:, 2] + coeffs[0]
        valid &= denom > 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = s[:, :2] / denom[:, None]
        return _radtan(opencv_coefficients(model, coeffs), xy), valid
    valid &= p[:, 2] > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = p[:, :2] / p[:, 2:3]
    return _radtan(
        opencv_coefficients(model, coeffs) if model != "PINHOLE" else np.zeros(8), xy
    ), valid


def _radtan(c: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """OpenCV's radial-tangential distortion of normalized (N, 2), distCoeffs c (8,)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = c
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], 1)


def _radtan_jacobian(c: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(N, 2, 2) d distorted / d undistorted of _radtan."""
    k1, k2, p1, p2, k3, k4, k5, k6 = c
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    dnum = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d num / d r2
    dden = k4 + r2 * (2 * k5 + 3 * k6 * r2)
    radial = num / den
    drad = (dnum * den - num * dden) / (den * den)  # d radial / d r2
    J = np.empty((len(xy), 2, 2))
    J[:, 0, 0] = radial + x * drad * 2 * x + 2 * p1 * y + p2 * 6 * x
    J[:, 0, 1] = x * drad * 2 * y + 2 * p1 * x + p2 * 2 * y
    J[:, 1, 0] = y * drad * 2 * x + p1 * 2 * x + 2 * p2 * y
    J[:, 1, 1] = radial + y * drad * 2 * y + p1 * 6 * y + 2 * p2 * x
    return J


def _undistort_radtan(model: str, coeffs: np.ndarray, K: np.ndarray, xd: np.ndarray) -> np.ndarray:
    """Undistorted normalized (N, 2) of distorted (N, 2): OpenCV's fixed-point iteration, then
    Newton steps on the forward model for the last digits."""
    c = opencv_coefficients(model, coeffs)
    eye = np.eye(3)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    xy = cv2.undistortPoints(xd.reshape(-1, 1, 2), eye, c, R=eye, P=eye, criteria=criteria)
    xy = xy.reshape(-1, 2)
    for _ in range(_NEWTON_STEPS):
        step = np.linalg.solve(_radtan_jacobian(c, xy), (xd - _radtan(c, xy))[..., None])[..., 0]
        xy = xy + step
        if np.all(np.abs(step) < 1e-15):
            break
    return xy


def _fisheye_rays(coeffs: np.ndarray, xd: np.ndarray) -> np.ndarray:
    """Unit rays (N, 3) of distorted normalized fisheye coordinates (N, 2): theta from theta_d by
    Newton's method on theta (1 + k1 theta^2 + ... + k4 theta^8) = theta_d."""
    k1, k2, k3, k4 = coeffs
    theta_d = np.linalg.norm(xd, axis=1)
    top = _monotonic_angle("OPENCV_FISHEYE", coeffs)
    theta = np.minimum(theta_d, top)
    for _ in range(20):
        t2 = theta * theta
        f = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
        df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        step = f / df
        theta = np.clip(theta - step, 0.0, top)  # beyond the range: its edge
        if np.all(np.abs(step) < 1e-15):
            break
    direction = np.divide(xd, theta_d[:, None], out=np.zeros_like(xd), where=theta_d[:, None] > 0)
    return np.concatenate([direction * np.sin(theta)[:, None], np.cos(theta)[:, None]], 1)


def _mei_rays(xi: float, m: np.ndarray) -> np.ndarray:
    """Unit rays (N, 3) of undistorted MEI coordinates (N, 2): the point of the unit sphere
    that projects to m from xi behind its centre (the larger root)."""
    r2 = np.sum(m * m, axis=1)
    lam = (xi + np.sqrt(np.maximum(1 + (1 - xi * xi) * r2, 0.0))) / (r2 + 1)
    rays = np.concatenate([lam[:, None] * m, (lam - xi)[:, None]], 1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _monotonic_angle(model: str, coeffs: np.ndarray) -> float:
    """The angle to the axis (radians) up to which the distorted radius grows with the angle:
    for the fisheye model at most pi, for the radial-tangential ones below pi / 2."""
    return _fold(model, tuple(np.asarray(coeffs, dtype=np.float64).tolist()))[0]


@functools.lru_cache(maxsize=64)
def _fold(model: str, coeffs: tuple[float, ...]) -> tuple[float, bool]:
    """(the largest angle of the monotonic range, whether the radius folds back there) on a fine
    grid of angles (the radius is a polynomial, or a ratio of polynomials, of it)."""
    c = np.array(coeffs)
    if model == "PINHOLE" or not np.any(c):
        return (math.pi if model in FISHEYE else math.pi / 2 - 1e-9), False
    # radial-tangential: r up to 1e4; MEI: up to where the sphere's rim is (acos(-xi))
    top = math.pi if model in FISHEYE or model == "MEI" else math.atan(1e4)
    theta = np.linspace(0, top, 200_001)
    with np.errstate(invalid="ignore"):  # -inf past a rim: the first step onto it falls
        falling = np.flatnonzero(np.diff(_distorted_radius_grid(model, c, theta)) <= 0)
    return (float(theta[falling[0]]), True) if len(falling) else (float(top), False)


def _distorted_radius_grid(model: str, coeffs: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """The distorted radius (normalized) of rays at angles theta from the axis, the tangential
    terms left out (they are second order in the radius and do not fold a mapping)."""
    if model in FISHEYE:
        k1, k2, k3, k4 = coeffs
        t2 = theta * theta
        return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    k1, k2, _, _, k3, k4, k5, k6 = opencv_coefficients(model, coeffs)
    if model == "MEI":
        denom = np.cos(theta) + coeffs[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(denom > 1e-12, np.sin(theta) / denom, np.inf)
    else:
        r = np.tan(theta)
    r2 = r * r
    with np.errstate(over="ignore", invalid="ignore"):
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        out = r * radial
    return np.where(np.isfinite(out), out, -np.inf)


def _distorted_radius(model: str, coeffs: np.ndarray, theta: float) -> float:
    return float(_distorted_radius_grid(model, coeffs, np.array([theta]))[0])


def _farthest_corner_radius(K: np.ndarray, width: int, height: int) -> float:
    """The largest normalized radius of the image's corners (pixel edges: -0.5 and W - 0.5)."""
    corners = np.array(
        [[-0.5, -0.5], [width - 0.5, -0.5], [-0.5, height - 0.5], [width - 0.5, height - 0.5]]
    )
    return float(np.linalg.norm(_to_normalized(K, corners), axis=1).max())


def _to_pixels(K: np.ndarray, xd: np.ndarray) -> np.ndarray:
    u = K[0, 0] * xd[:, 0] + K[0, 1] * xd[:, 1] + K[0, 2]
    v = K[1, 1] * xd[:, 1] + K[1, 2]
    return np.stack([u, v], 1)


def _to_normalized(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    x = (uv[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y], 1)
