"""Deterministic synthetic surround scenes with exact metric ground truth.

A textured street (ground plane, building facades, parked and moving-lane cars, poles, end
walls) is ray-cast analytically for each camera of a moving rig. Every surface carries a
multi-octave procedural texture fixed to the 3D surface, so that a point looks the same from
every camera (SIFT can match it) and the dense depth is exact. Octaves finer than the pixel
footprint fade out (a cheap mip-map) to avoid aliasing that would differ between views.

A scene can be written with a calibration that is off (`Miscalibration`): the images are
rendered with the true rig, the manifest carries each camera's extrinsics rotated by a small
unknown rotation, the images get pixel noise and per-camera exposure gains, and cameras can
fire at offsets from the frame's timestamp while the manifest keeps one rig pose per frame.
The truth is written beside the manifest (`truth.json`), never into it.

Output layout under OUT:
    manifest.json                 sfm-pseudo/manifest@1
    truth.json                    true T_rig_from_cam per camera, the applied errors
    rgb/<camera>/<frame>.png      images
    depth/<camera>/<frame>.npy    float32 metres, z in the camera frame, 0 = invalid (sky, ego)
    masks/<camera>.png            255 = valid, 0 = the ego vehicle
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .atomic import atomic_path, write_json
from .camera_models import FISHEYE, Lens
from .errors import InputError
from .geometry import rotation_matrices
from .lock import output_lock
from .manifest import check_camera
from .manifest_doc import manifest_dict
from .owned import check_replaceable, record

# ---------------------------------------------------------------------------------------
# Rigs
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraSpec:
    name: str
    yaw_deg: float  # rotation about the rig's z (up) axis; 0 = forward, +90 = left
    hfov_deg: float
    position: tuple[float, float, float]  # rig frame (x fwd, y left, z up), metres
    pitch_deg: float = 0.0  # positive looks down


# Cameras sit 1.55 m above the ground, just above an ego body whose top is at 1.2 m.
PAIR = (  # the left side of the surround rig: 20 degrees of overlap, 0.9 m apart
    CameraSpec("CAM_FRONT_LEFT", 60.0, 82.0, (0.9, 0.7, 1.55)),
    CameraSpec("CAM_BACK_LEFT", 120.0, 82.0, (0.0, 0.75, 1.55)),
)
SURROUND = (
    CameraSpec("CAM_FRONT", 0.0, 66.0, (2.0, 0.0, 1.55)),
    CameraSpec("CAM_FRONT_LEFT", 60.0, 82.0, (0.9, 0.7, 1.55)),
    CameraSpec("CAM_BACK_LEFT", 120.0, 82.0, (0.0, 0.75, 1.55)),
    CameraSpec("CAM_BACK", 180.0, 70.0, (-1.2, 0.0, 1.55), pitch_deg=3.0),
    CameraSpec("CAM_BACK_RIGHT", -120.0, 82.0, (0.0, -0.75, 1.55)),
    CameraSpec("CAM_FRONT_RIGHT", -60.0, 82.0, (0.9, -0.7, 1.55)),
)
EGO_BODY = (np.array([-2.3, -0.95, 0.25]), np.array([2.3, 0.95, 1.2]))  # rig frame box


def ring_rig(n: int) -> tuple[CameraSpec, ...]:
    """The preset for `n` cameras: 2 = the left pair of the surround rig, 6 = DDAD-like,
    otherwise n evenly spaced cameras with 15 degrees of overlap between neighbours."""
    if n == 2:
        return PAIR
    if n == 6:
        return SURROUND
    if n < 2:
        raise ValueError("a rig needs at least 2 cameras")
    step = 360.0 / n
    hfov = min(step + 15.0, 120.0)
    return tuple(
        CameraSpec(
            f"CAM_{k:02d}",
            k * step,
            hfov,
            (1.5 * np.cos(np.radians(k * step)), 0.8 * np.sin(np.radians(k * step)), 1.55),
        )
        for k in range(n)
    )


def stereo_rig(baseline: float, *, hfov: float = 70.0) -> tuple[CameraSpec, CameraSpec]:
    """Two forward cameras side by side, `baseline` metres apart (a stereo rig)."""
    return (
        CameraSpec("LEFT", 0.0, hfov, (1.5, baseline / 2, 1.55)),
        CameraSpec("RIGHT", 0.0, hfov, (1.5, -baseline / 2, 1.55)),
    )


def intrinsics(
    spec: CameraSpec, width: int, height: int, *, fisheye: bool = False, xi: float = 0.0
) -> np.ndarray:
    """K with square pixels and the principal point at the image centre, whose image width spans
    hfov_deg: through a pinhole (tan), an equidistant fisheye (the angle) or the unified model
    of parameter xi (sin / (cos + xi)); the last two reach beyond 180 degrees."""
    half = np.radians(spec.hfov_deg) / 2
    if fisheye:
        radius = half
    elif xi:
        radius = np.sin(half) / (np.cos(half) + xi)
    else:
        radius = np.tan(half)
    if not radius > 0:
        raise ValueError(f"camera {spec.name}: hfov {spec.hfov_deg:g} deg is beyond this lens")
    f = (width / 2) / radius
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])


def rig_from_cam(spec: CameraSpec) -> np.ndarray:
    """T_rig_from_cam: the optical axis points along the yaw (and pitch) direction."""
    yaw, pitch = np.radians(spec.yaw_deg), np.radians(spec.pitch_deg)
    fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, fwd], axis=1)
    T[:3, 3] = spec.position
    return T


def world_from_rig(t: int, *, speed: float = 1.0) -> np.ndarray:
    """Rig trajectory: forward along the street, a gentle weave and yaw (metres per frame)."""
    yaw = 0.03 * np.sin(0.5 * t)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    T[:3, 3] = [speed * t, 0.2 * np.sin(0.3 * t), 0.0]
    return T


# ---------------------------------------------------------------------------------------
# World
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class World:
    lo: np.ndarray  # (B, 3) box corners, world frame
    hi: np.ndarray  # (B, 3)
    color: np.ndarray  # (B, 3) RGB in [0, 1]
    tex_offset: np.ndarray  # (B, 2) metres, decorrelates the texture of different boxes
    tile: np.ndarray  # (T + 4, T + 4) float32 noise tile, wrap-padded by 2


# texel size of each texture octave, metres
TEXEL_M = (0.01, 0.02, 0.04, 0.08, 0.16, 0.32, 0.64, 1.28)
OCTAVE_GAIN = (1.0, 1.0, 1.0, 1.0, 0.9, 0.8, 0.7, 0.6)
TILE = 512


def make_world(seed: int) -> World:
    """A street along the world x axis, seeded."""
    rng = np.random.default_rng(seed)
    boxes: list[tuple] = [((-600, -600, -1), (600, 600, 0), (0.42, 0.42, 0.44))]  # ground
    for side in (1, -1):
        x = -95.0
        while x < 95:  # facades
            w, depth, h = rng.uniform(6, 14), rng.uniform(5, 12), rng.uniform(5, 18)
            y0 = 8.0 + rng.uniform(-1.0, 1.5)
            boxes.append(_side_box(x, x + w, y0, y0 + depth, h, side, rng.uniform(0.45, 0.9, 3)))
            x += w + rng.uniform(0.0, 2.5)
        x = -60.0 + rng.uniform(0, 6)
        while x < 60:  # parked cars and vans
            length, width, h = rng.uniform(3.8, 5.2), rng.uniform(1.7, 2.0), rng.uniform(1.4, 2.2)
            y0 = 4.2 + rng.uniform(0, 0.6)
            boxes.append(
                _side_box(
                    x, x + length, y0, y0 + width, h, side, rng.uniform(0.2, 0.95, 3), z0=0.25
                )
            )
            x += length + rng.uniform(1.5, 8.0)
        for x in np.arange(-60, 60, 9.0) + rng.uniform(0, 3):  # poles on the sidewalk
            boxes.append(_side_box(x, x + 0.3, 6.6, 6.9, 4.0, side, rng.uniform(0.3, 0.7, 3)))
    for x0 in (rng.uniform(14, 22), rng.uniform(30, 45), -rng.uniform(16, 24) - 4.6):  # lane cars
        y0 = rng.choice([-2.8, 1.0])
        boxes.append(((x0, y0, 0.25), (x0 + 4.6, y0 + 1.8, 1.6), tuple(rng.uniform(0.2, 0.9, 3))))
    for x0 in (100.0, -110.0):  # end walls close the street
        boxes.append(((x0, -40, 0), (x0 + 10, 40, 14), tuple(rng.uniform(0.5, 0.8, 3))))
    lo = np.array([b[0] for b in boxes], dtype=np.float64)
    hi = np.array([b[1] for b in boxes], dtype=np.float64)
    color = np.array([b[2] for b in boxes], dtype=np.float64)
    raw = np.pad(rng.standard_normal((TILE, TILE)).astype(np.float32), 8, mode="wrap")
    noise = cv2.GaussianBlur(raw, (0, 0), 1.0)[8:-8, 8:-8]  # blurred with periodic borders
    noise /= noise.std()
    return World(
        lo, hi, color, rng.uniform(0, 1000, (len(boxes), 2)), np.pad(noise, 2, mode="wrap")
    )


def _side_box(x0, x1, y0, y1, h, side, color, z0=0.0):
    ys = sorted((side * y0, side * y1))
    return (x0, ys[0], z0), (x1, ys[1], h), tuple(color)


# ---------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------


def _intersect(
    origin: np.ndarray,
    rays: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    cam_from_frame: np.ndarray | None = None,
    K: np.ndarray | None = None,
    lens: Lens | None = None,
):
    """Nearest ray/box hits (slab method) for a grid of rays (H, W, 3): t in units of the
    rays' length (z_cam = 1: t = depth; unit rays: t = range).

    When the camera (cam_from_frame, K) is given, each box is only tested against the pixels
    inside the bounding rectangle of its image, which is what keeps the renderer fast (through
    `lens` when the camera has one). Returns t (H, W) (inf where nothing is hit), box index
    (H, W) and hit axis (H, W).
    """
    H, W = rays.shape[:2]
    # one (H, W) plane per axis: max/min over a trailing axis of 3 is numpy's slow reduce
    inv = [1.0 / np.where(np.abs(rays[..., k]) < 1e-12, 1e-12, rays[..., k]) for k in range(3)]
    best_t = np.full((H, W), np.inf)
    best_box = np.full((H, W), -1)
    best_axis = np.zeros((H, W), dtype=np.int64)
    for b in range(len(lo)):
        win = _window(lo[b], hi[b], cam_from_frame, K, W, H, lens)
        if win is None:
            continue
        t1 = [(lo[b][k] - origin[k]) * inv[k][win] for k in range(3)]
        t2 = [(hi[b][k] - origin[k]) * inv[k][win] for k in range(3)]
        tmin = [np.minimum(a, c) for a, c in zip(t1, t2)]
        near = np.maximum(np.maximum(tmin[0], tmin[1]), tmin[2])
        far = np.minimum(
            np.minimum(np.maximum(t1[0], t2[0]), np.maximum(t1[1], t2[1])), np.maximum(t1[2], t2[2])
        )
        hit = (near <= far) & (near > 1e-6) & (near < best_t[win])
        if hit.any():
            best_t[win][hit] = near[hit]
            best_box[win][hit] = b
            # the slab that entered last, the first of equals (as argmax)
            x, y, z = (t[hit] for t in tmin)
            best_axis[win][hit] = np.where((x >= y) & (x >= z), 0, np.where(y >= z, 1, 2))
    return best_t, best_box, best_axis


def _window(lo, hi, cam_from_frame, K, W, H, lens: Lens | None = None):
    """Slice of the pixels a box can cover; None when it is behind the camera or off-image.

    Through a pinhole the box's image is bounded by its projected corners; through a lens its
    edges bend, so points along every edge are projected and the rectangle gets 2 px more."""
    full = (slice(0, H), slice(0, W))
    if cam_from_frame is None:
        return full
    corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T
    X = corners @ cam_from_frame[:3, :3].T + cam_from_frame[:3, 3]
    fisheye = lens is not None and lens.model in FISHEYE
    if not fisheye and np.all(X[:, 2] <= 0):
        return None
    if lens is not None and not lens.is_pinhole:
        uv, margin = _lens_outline(lo, hi, cam_from_frame, lens), 2
        if uv is None:
            return full
    else:
        if np.any(X[:, 2] < 0.05):
            return full
        uv, margin = (X / X[:, 2:]) @ K.T, 0
    uv = np.clip(uv[:, :2], -1e7, 1e7)  # a lens's rim runs off towards infinity
    u0, v0 = np.floor(uv.min(0)).astype(int) - 1 - margin
    u1, v1 = np.ceil(uv.max(0)).astype(int) + 2 + margin
    if u1 <= 0 or v1 <= 0 or u0 >= W or v0 >= H:
        return None
    return slice(max(v0, 0), min(v1, H)), slice(max(u0, 0), min(u1, W))


# the 12 edges of a box as (corner, corner) indices of the meshgrid order (bits: x, y, z)
_BOX_EDGES = [(a, a | bit) for bit in (4, 2, 1) for a in range(8) if not a & bit]
_EDGE_SAMPLES = np.linspace(0.0, 1.0, 33)


def _lens_outline(lo, hi, cam_from_frame, lens: Lens) -> np.ndarray | None:
    """Pixels (M, 2) of points along a box's edges through a lens; None when one of them lies
    outside the lens's field (the box is then tested against every pixel)."""
    corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T
    a, b = (corners[[e[k] for e in _BOX_EDGES]] for k in (0, 1))
    pts = (a[:, None] + _EDGE_SAMPLES[None, :, None] * (b - a)[:, None]).reshape(-1, 3)
    X = pts @ cam_from_frame[:3, :3].T + cam_from_frame[:3, 3]
    uv, valid = lens.project(X)
    return uv if valid.all() and np.isfinite(uv).all() else None


_OTHER_AXES = np.array([[1, 2], [0, 2], [0, 1]])
_FACE_SHADE = np.array([[0.78, 0.9], [0.68, 0.86], [1.0, 0.55]])  # [axis][facing +/-]


def _texture(
    world: World,
    points: np.ndarray,
    axis: np.ndarray,
    box: np.ndarray,
    footprint: np.ndarray,
    shape: tuple[int, int],
) -> np.ndarray:
    """Procedural intensity (P,) of surface points: octaves sampled from the noise tile."""
    other = _OTHER_AXES[axis]
    st = np.take_along_axis(points, other, axis=1) + world.tex_offset[box]
    value = np.zeros(len(points), dtype=np.float32)
    for k, (texel, gain) in enumerate(zip(TEXEL_M, OCTAVE_GAIN)):
        c, s = np.cos(0.7 * k), np.sin(0.7 * k)
        # (st @ [[c, -s], [s, c]]) / texel, one coordinate at a time
        mu = np.mod((st[:, 0] * c + st[:, 1] * s) / texel, TILE) + 2.0
        mv = np.mod((st[:, 0] * -s + st[:, 1] * c) / texel, TILE) + 2.0
        sample = cv2.remap(
            world.tile,
            mu.astype(np.float32).reshape(shape),
            mv.astype(np.float32).reshape(shape),
            cv2.INTER_LINEAR,
        ).ravel()
        weight = np.clip((texel / footprint - 0.35) / 0.35, 0.0, 1.0).astype(np.float32)
        value += gain * weight * sample
    return value


def render(
    world: World,
    K: np.ndarray,
    world_from_cam: np.ndarray,
    width: int,
    height: int,
    *,
    world_from_rig: np.ndarray | None = None,
    lens: Lens | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast one image, through `lens` (its K is K) when given: each raw pixel's own ray.

    Returns rgb (H, W, 3) uint8, depth (H, W) float32 (z along the optical axis, metres; 0
    where nothing or the ego body is hit, and for rays at 90 degrees or more from the axis) and
    ego (H, W) bool (pixels that see the ego body, when world_from_rig is given).
    """
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    if lens is None or lens.is_pinhole:
        lens = None
        rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1
    else:  # unit rays: t is the range
        rays_cam = lens.unproject(np.stack([u.ravel(), v.ravel()], 1)).reshape(height, width, 3)
    R, origin = world_from_cam[:3, :3], world_from_cam[:3, 3]
    grid = rays_cam @ R.T
    t, box, axis = _intersect(
        origin, grid, world.lo, world.hi, np.linalg.inv(world_from_cam), K, lens
    )
    t, box, axis = t.ravel(), box.ravel(), axis.ravel()
    rays = grid.reshape(-1, 3)
    ego = np.zeros(len(rays), dtype=bool)
    if world_from_rig is not None:  # the ego body, an axis-aligned box in the rig frame
        rig_from_world = np.linalg.inv(world_from_rig)
        o_r = rig_from_world[:3, :3] @ origin + rig_from_world[:3, 3]
        t_e, _, _ = _intersect(
            o_r, grid @ rig_from_world[:3, :3].T, EGO_BODY[0][None], EGO_BODY[1][None]
        )
        ego = t_e.ravel() < t
    hit = np.isfinite(t) & ~ego
    shape = (height, width)
    rgb = _sky(rays, R)
    idx = np.flatnonzero(hit)
    if len(idx):
        p = origin + rays[idx] * t[idx, None]
        a, b = axis[idx], box[idx]
        d = rays[idx]
        ray_len = np.linalg.norm(d, axis=1)
        cos_inc = np.abs(d[np.arange(len(idx)), a]) / ray_len
        footprint = t[idx] * ray_len / K[0, 0] / np.maximum(cos_inc, 0.05)
        full = np.zeros((len(rays), 3))
        full[idx] = p
        ax_full = np.zeros(len(rays), dtype=np.int64)
        ax_full[idx] = a
        box_full = np.zeros(len(rays), dtype=np.int64)
        box_full[idx] = b
        fp_full = np.ones(len(rays))
        fp_full[idx] = footprint
        tex = _texture(world, full, ax_full, box_full, fp_full, shape)[idx]
        shade = _FACE_SHADE[a, (d[np.arange(len(idx)), a] > 0).astype(int)]
        rgb[idx] = world.color[b] * (shade * np.clip(0.6 + 0.12 * tex, 0.05, 1.2))[:, None]
    rgb[ego] = (0.12, 0.12, 0.13)
    img = np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8).reshape(height, width, 3)
    z = rays_cam[..., 2].ravel()
    depth = np.where(hit & (z > 0), t * z, 0.0).astype(np.float32).reshape(shape)
    return img, depth, ego.reshape(shape)


def _sky(rays: np.ndarray, R: np.ndarray) -> np.ndarray:
    """A smooth sky gradient by elevation: featureless, so nothing is matched there."""
    elev = rays[:, 2] / np.linalg.norm(rays, axis=1)
    k = np.clip(elev, 0, 1)[:, None]
    return (1 - k) * np.array([0.75, 0.82, 0.9]) + k * np.array([0.45, 0.6, 0.85])


# ---------------------------------------------------------------------------------------
# Miscalibration
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Miscalibration:
    """Errors of a synthetic rig's calibration and capture, drawn from `seed`.

    rotation_deg: every camera but the first (the reference) gets its T_rig_from_cam rotated
    about its own centre by this angle about a random axis, in the manifest only.
    noise: std of additive Gaussian pixel noise, grey levels (0-255).
    gain: per-camera exposure gains drawn uniformly from [1 - gain, 1 + gain].
    trigger_ms: each camera fires at a uniform random offset in [-trigger_ms, trigger_ms] ms
    from the frame's timestamp (the rig keeps moving); the manifest has one rig pose per frame.
    axis: the rotation's axis in each camera's frame (x right: a pitch; y down: a yaw), instead
    of a random one.
    """

    rotation_deg: float = 0.0
    noise: float = 0.0
    gain: float = 0.0
    trigger_ms: float = 0.0
    seed: int = 0
    axis: tuple[float, float, float] | None = None

    def __post_init__(self):
        for name in ("rotation_deg", "noise", "gain", "trigger_ms"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"miscalibration {name} must be a finite value >= 0, got {value}")
        if self.gain >= 1:
            raise ValueError(f"miscalibration gain must be < 1, got {self.gain}")
        if self.axis is not None and not (
            len(self.axis) == 3 and np.all(np.isfinite(self.axis)) and np.linalg.norm(self.axis) > 0
        ):
            raise ValueError(f"miscalibration axis must be a non-zero 3-vector, got {self.axis}")

    def draw(self, names: list[str]) -> dict[str, dict]:
        """Per camera: rotvec (3,) radians (cam frame), gain, trigger offset in seconds."""
        rng = np.random.default_rng(10_000 + self.seed)
        out = {}
        for k, name in enumerate(names):
            axis = rng.standard_normal(3)  # drawn either way: the other draws stay what they were
            axis = np.asarray(self.axis if self.axis is not None else axis, float)
            axis /= np.linalg.norm(axis)
            angle = 0.0 if k == 0 else np.radians(self.rotation_deg)
            out[name] = {
                "rotvec": axis * angle,
                "gain": float(rng.uniform(1 - self.gain, 1 + self.gain)),
                "trigger_s": float(rng.uniform(-1, 1) * self.trigger_ms / 1000.0),
            }
        return out


FRAME_DT = 0.1  # seconds between frames (the rig moves `speed` metres per frame)


def _degrade(img: np.ndarray, gain: float, noise: float, rng: np.random.Generator) -> np.ndarray:
    if gain == 1.0 and noise == 0.0:
        return img
    out = img.astype(np.float32) * gain
    if noise > 0:
        out += rng.normal(0.0, noise, img.shape).astype(np.float32)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------
# Scene writer
# ---------------------------------------------------------------------------------------


def make_synthetic(
    out: str | Path,
    *,
    cameras: int = 6,
    frames: int = 3,
    size: tuple[int, int] = (640, 384),
    seed: int = 0,
    masks: bool = True,
    scene: str | None = None,
    miscalib: Miscalibration | None = None,
    overwrite: bool = False,
    rig: tuple[CameraSpec, ...] | None = None,
    ring_closed: bool | None = None,
    distortion: tuple[str, tuple[float, ...]] | None = None,
) -> Path:
    """Render a scene into `out` and return the path of its manifest (and OUT/truth.json).

    rig: the cameras (default ring_rig(cameras)); ring_closed: whether the last camera's pair
    with the first is a ring pair (default: with more than two cameras). distortion: (model,
    coefficients) of a lens (camera_models.MODELS) for every camera: the raw images and their
    ground-truth depths are rendered through it, pixel by pixel, and the manifest holds it; a
    fisheye's K spans the camera's hfov_deg by angle (equidistant), any other's by tangent.

    A file already at one of the scene's paths is replaced only when an earlier make-synthetic
    wrote it and nobody changed it since (the ledger of `out`, sfm_pseudo.owned), or with
    `overwrite`; else InputError before anything is written."""
    out = Path(out)
    width, height = size
    specs = tuple(rig) if rig is not None else ring_rig(cameras)
    cameras = len(specs)
    model, coeffs = distortion or ("PINHOLE", ())
    Ks = _checked_intrinsics(out, specs, size, model, coeffs)
    lenses = {
        n: Lens(K=K, width=width, height=height, model=model, coeffs=np.asarray(coeffs, float))
        for n, K in Ks.items()
    }
    files = _scene_files(out, [s.name for s in specs], frames, masks)
    # one writer at a time (two renders into one folder would mix their scenes); each file
    # enters the ledger once it is written, so an interrupted render can be run again
    with output_lock(out, "make-synthetic"):
        check_replaceable(files, out, overwrite=overwrite)
        return _render_scene(
            out,
            specs,
            Ks,
            lenses,
            frames=frames,
            seed=seed,
            masks=masks,
            scene=scene,
            miscalib=miscalib,
            ring_closed=ring_closed,
            model=model,
            coeffs=coeffs,
        )


def _checked_intrinsics(out: Path, specs, size, model: str, coeffs) -> dict[str, np.ndarray]:
    """Each camera's K, the camera as the manifest will state it checked by the manifest's own
    reader (field of view, lens over the image): make-synthetic writes only what every other
    verb loads. InputError naming the manifest and the field, before anything is written."""
    xi = float(coeffs[0]) if model == "MEI" else 0.0
    Ks = {}
    for s in specs:
        where = f"cameras.{s.name}.K"
        try:
            Ks[s.name] = intrinsics(s, *size, fisheye=model in FISHEYE, xi=xi)
        except ValueError as exc:
            raise InputError(out / "manifest.json", where, str(exc)) from None
        lens = None if model == "PINHOLE" else {"model": model, "coeffs": list(map(float, coeffs))}
        doc = {"width": size[0], "height": size[1], "K": Ks[s.name].tolist(), "distortion": lens}
        check_camera(out / "manifest.json", s.name, {**doc, "T_rig_from_cam": np.eye(4).tolist()})
    return Ks


def _render_scene(
    out: Path,
    specs,
    Ks,
    lenses,
    *,
    frames,
    seed,
    masks,
    scene,
    miscalib,
    ring_closed,
    model,
    coeffs,
) -> Path:
    """make_synthetic's render and writes, under its lock; the manifest's path."""
    width, height = next(iter(lenses.values())).width, next(iter(lenses.values())).height
    cameras = len(specs)
    world = make_world(seed)
    rigs = {s.name: rig_from_cam(s) for s in specs}
    errors = (miscalib or Miscalibration()).draw([s.name for s in specs])
    rng = np.random.default_rng(20_000 + (miscalib.seed if miscalib else 0))
    cams_doc, frames_doc, ego_masks = {}, [], {}
    for t in range(frames):
        fid = f"{t:06d}"
        wr = world_from_rig(t)
        images, depths = {}, {}
        for s in specs:
            # the rig when this camera fired
            wr_c = world_from_rig(t + errors[s.name]["trigger_s"] / FRAME_DT)
            img, depth, ego = render(
                world,
                Ks[s.name],
                wr_c @ rigs[s.name],
                width,
                height,
                world_from_rig=wr_c,
                lens=lenses[s.name],
            )
            img = _degrade(img, errors[s.name]["gain"], miscalib.noise if miscalib else 0.0, rng)
            images[s.name] = _write_png(out / "rgb" / s.name / f"{fid}.png", img[..., ::-1])
            depths[s.name] = _write_npy(out / "depth" / s.name / f"{fid}.npy", depth)
            ego_masks.setdefault(s.name, ego)
            record([images[s.name], depths[s.name]], out)  # ours once in place
        frames_doc.append(
            {
                "id": fid,
                "timestamp": 0.1 * t,
                "images": _rel(images, out),
                "T_world_from_rig": wr,
                "depth": _rel(depths, out),
            }
        )

    for s in specs:
        stated = rigs[s.name].copy()  # what the manifest claims: rotated about the camera centre
        stated[:3, :3] = stated[:3, :3] @ rotation_matrices(errors[s.name]["rotvec"])
        cams_doc[s.name] = {
            "width": width,
            "height": height,
            "K": Ks[s.name],
            "distortion": None
            if model == "PINHOLE"
            else {"model": model, "coeffs": [float(c) for c in coeffs]},
            "T_rig_from_cam": stated,
        }
        if masks:
            path = _write_png(
                out / "masks" / f"{s.name}.png",
                np.where(ego_masks[s.name], 0, 255).astype(np.uint8),
            )
            cams_doc[s.name]["mask"] = path.relative_to(out).as_posix()
            record([path], out)
    doc = manifest_dict(
        dataset="synthetic",
        scene=scene or f"synthetic_{cameras}cam_seed{seed}",
        cameras=cams_doc,
        ring=[s.name for s in specs],
        frames=frames_doc,
        ring_closed=cameras > 2 if ring_closed is None else ring_closed and cameras > 2,
    )
    doc["synthetic"] = {"seed": seed, "cameras": cameras, "frames": frames, "size": [width, height]}
    truth = {
        "T_rig_from_cam": {s.name: rigs[s.name].tolist() for s in specs},
        "miscalibration": None
        if miscalib is None
        else {
            "config": dataclasses.asdict(miscalib),
            "cameras": {
                k: {**v, "rotvec": list(map(float, v["rotvec"]))} for k, v in errors.items()
            },
        },
    }
    record([write_json(out / "truth.json", truth)], out)
    path = write_json(out / "manifest.json", doc)
    record([path], out)
    return path


def _scene_files(out: Path, names: list[str], frames: int, masks: bool) -> list[Path]:
    """Every file make_synthetic writes under `out`."""
    files = [out / "manifest.json", out / "truth.json"]
    files += [
        out / kind / n / f"{t:06d}.{ext}"
        for t in range(frames)
        for n in names
        for kind, ext in (("rgb", "png"), ("depth", "npy"))
    ]
    return files + ([out / "masks" / f"{n}.png" for n in names] if masks else [])


def read_truth(manifest_path: str | Path) -> dict:
    """The truth.json beside a synthetic manifest: {camera: true T_rig_from_cam (4, 4)} and
    errors."""
    doc = json.loads((Path(manifest_path).parent / "truth.json").read_text())
    doc["T_rig_from_cam"] = {k: np.array(v) for k, v in doc["T_rig_from_cam"].items()}
    return doc


def _rel(paths: dict[str, Path], root: Path) -> dict[str, str]:
    return {k: p.relative_to(root).as_posix() for k, p in paths.items()}


def _write_png(path: Path, img: np.ndarray) -> Path:
    with atomic_path(path) as tmp:
        ok, buf = cv2.imencode(".png", img)
        if not ok:
            raise OSError(f"cannot encode {path}")
        tmp.write_bytes(buf.tobytes())
    return path


def _write_npy(path: Path, arr: np.ndarray) -> Path:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, arr)
    return path
