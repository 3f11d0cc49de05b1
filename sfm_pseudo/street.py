"""The synthetic street and its renderer: a textured world of boxes (ground, facades, parked
and moving-lane cars, poles, end walls), ray-cast analytically through any lens. Every surface
carries a multi-octave procedural texture fixed to it, so that a point looks the same from
every camera (SIFT can match it) and the dense depth is exact; octaves finer than the pixel
footprint fade out (a cheap mip-map). make_synthetic (synthetic.py) renders scenes with it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from .camera_models import FISHEYE, Lens

EGO_BODY = (np.array([-2.3, -0.95, 0.25]), np.array([2.3, 0.95, 1.2]))  # rig frame box


@dataclass(frozen=True, eq=False)
class World:
    lo: np.ndarray  # (B, 3) box corners, world frame
    hi: np.ndarray  # (B, 3)
    color: np.ndarray  # (B, 3) RGB in [0, 1]
    tex_offset: np.ndarray  # (B, 2) metres, decorrelates the texture of different boxes
    tile: np.ndarray  # (T + 4, T + 4) float32 noise tile, wrap-padded by 2
    lane: np.ndarray | None = None  # (B,) bool: the boxes that drive (world_at moves them)
    period: np.ndarray | None = None  # (B,) m: a texture that repeats along its first axis; 0 none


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


PASSING_CAR = ((-2.3, -4.9, 0.25), (2.3, -3.1, 1.6))  # beside the rig at t = 0, the next lane


def with_passing_car(world: World) -> World:
    """The world and one more car, in the lane beside the rig's where the rig is at t = 0, the
    only box that `world_at` moves (its colour and texture fixed: no draw of make_world's
    changes, so the rest of the street is the same)."""
    lane = np.append(np.zeros(len(world.lo), bool) if world.lane is None else world.lane, True)
    period = None if world.period is None else np.append(world.period, 0.0)
    return World(
        np.vstack([world.lo, PASSING_CAR[0]]),
        np.vstack([world.hi, PASSING_CAR[1]]),
        np.vstack([world.color, (0.85, 0.35, 0.25)]),
        np.vstack([world.tex_offset, (517.0, 233.0)]),
        world.tile,
        lane,
        period,
    )


def with_repeated_facades(world: World, period: float) -> World:
    """The world with the facades on the left of the street (y > 0) textured by one pattern
    that repeats every `period` m along the street: look-alikes along the epipolar lines of
    the side cameras and of the car's motion."""
    facade = (world.lo[:, 1] >= 6.5) & (world.hi[:, 2] >= 5.0) & (world.hi[:, 1] < 40.0)
    return dataclasses.replace(world, period=np.where(facade, period, 0.0))


def world_at(world: World, t: float, speed: float) -> World:
    """The world at time t (frame periods) with its `lane` boxes driving `speed` m a frame
    period along +x (the street) from where they are at t = 0; their texture moves with them
    (its coordinates on the faces that run along x shift back by the same distance)."""
    if not speed or world.lane is None or not world.lane.any():
        return world
    d = np.where(world.lane, speed * t, 0.0)
    shift = np.stack([d, np.zeros_like(d), np.zeros_like(d)], 1)
    offset = world.tex_offset - np.stack([d, np.zeros_like(d)], 1)
    return dataclasses.replace(world, lo=world.lo + shift, hi=world.hi + shift, tex_offset=offset)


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
    if world.period is not None:  # a planted repeated texture: the same pattern every period
        p = world.period[box]
        st[:, 0] = np.where(p > 0, np.mod(st[:, 0], np.where(p > 0, p, 1.0)), st[:, 0])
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
