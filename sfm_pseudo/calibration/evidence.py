"""What a scene can tell about its rig's rotations, and what a correction does to depth.

`calibrate` fits rotations to epipolar residuals; whether it may apply them depends on what the
scene offers as a check that sees depth (the no-harm rule, docs/pipeline.md):

- `positions`: images whose camera centres coincide (a car standing still) are one position.
  A track seen from three positions or more over-determines its point, so the reprojection of
  such held-out tracks sees a turn that slides points along their epipolar lines; a track seen
  twice from one place does not.
- `temporal_baselines`: a temporal pair whose camera barely moved has no epipolar geometry
  (F = K^-T [t]x R K^-1 with t ~ 0), and for the same camera the rig correction cancels out of
  its relative pose: such pairs say nothing of the rig's rotations.
- `edge_depths`, `depth_sensitivity`, `depth_jacobian`: the two-view depth of each match as the
  rotations change, for the depth-neutral part of a correction (the turns that move matches
  across their epipolar lines and leave their depths where they were, such as a stereo pair's
  relative pitch), which a scene without a depth check may still apply.
- `common_rotation`: how much of a correction is one rotation of the whole rig.

Shapes: I images, E edges, C ring cameras.
"""

from __future__ import annotations

import numpy as np

from ..geometry import rotation_matrices
from ..tracks import SPATIAL, TEMPORAL, SceneGraph, _fundamental, rotate_cameras

# centres closer than this fraction of the ring's median baseline are one position
SAME_PLACE = 0.05


def ring_baseline(g: SceneGraph) -> float:
    """Median distance (m) between the centres of the two images of the spatial edges."""
    e = g.edges[g.kind == SPATIAL]
    if not len(e):
        return float("nan")
    c = g.world_from_cam[:, :3, 3]
    return float(np.median(np.linalg.norm(c[g.image[e[:, 0]]] - c[g.image[e[:, 1]]], axis=1)))


def temporal_baselines(g: SceneGraph) -> np.ndarray:
    """(E,) distance (m) the camera moved between the two images of each edge (NaN for spatial)."""
    c = g.world_from_cam[:, :3, 3]
    d = np.linalg.norm(c[g.image[g.edges[:, 0]]] - c[g.image[g.edges[:, 1]]], axis=1)
    return np.where(g.kind == TEMPORAL, d, np.nan)


def positions(g: SceneGraph, *, tolerance: float) -> np.ndarray:
    """(I,) a position id per image: images whose centres lie within `tolerance` (m) of an
    earlier image's share its id (greedy; a scene has at most a few hundred images). Images of
    pooled scenes (g.scene) share no position: each scene has its own world."""
    c = g.world_from_cam[:, :3, 3]
    scene = np.zeros(len(c), int) if g.scene is None else g.scene
    pos = np.full(len(c), -1)
    for i in range(len(c)):
        if pos[i] < 0:
            near = np.linalg.norm(c - c[i], axis=1) <= tolerance
            pos[(pos < 0) & near & (scene == scene[i])] = i
    return np.unique(pos, return_inverse=True)[1]


def distinct_positions(g: SceneGraph, track_of_node: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """(T,) the number of distinct positions (see `positions`) that see each track."""
    node = np.flatnonzero(track_of_node >= 0)
    T = int(track_of_node.max()) + 1 if len(node) else 0
    P = int(pos.max()) + 1 if len(pos) else 1
    key = np.unique(track_of_node[node] * P + pos[g.image[node]])
    return np.bincount(key // P, minlength=T)


def edge_depths(
    g: SceneGraph, edges: np.ndarray, world_from_cam: np.ndarray, *, on_lines: bool = True
) -> np.ndarray:
    """(E,) depth z in image a of each edge's point: both keypoints moved onto their epipolar
    lines first (the first-order optimal correction, as cv2.correctMatches but batched over
    pairs), then the midpoint of the now intersecting rays. So the depth depends on where the
    match sits along its lines only: an offset across them, which a miscalibration adds, would
    tilt the plane of two nearly parallel rays and move a far point's midpoint a long way.
    on_lines=False: the midpoint of the raw keypoints' rays, the depth triangulate gives.
    NaN when the rays are parallel or the point is behind either camera."""
    ia, ib = g.image[edges[:, 0]], g.image[edges[:, 1]]
    ua, ub = (
        _on_lines(g, edges, world_from_cam) if on_lines else (g.uv[edges[:, 0]], g.uv[edges[:, 1]])
    )
    da, db = _rays(g, ia, ua, world_from_cam), _rays(g, ib, ub, world_from_cam)
    ca, cb = world_from_cam[ia, :3, 3], world_from_cam[ib, :3, 3]
    # Closest points ca + s da, cb + t db: the 2x2 normal equations of the midpoint.
    w = ca - cb
    b = np.sum(da * db, 1)
    d, e = np.sum(da * w, 1), np.sum(db * w, 1)
    den = 1 - b**2
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (b * e - d) / den
        t = (e - b * d) / den
    X = 0.5 * (ca + s[:, None] * da + cb + t[:, None] * db)
    z = np.einsum("ei,ei->e", world_from_cam[ia, :3, 2], X - ca)
    zb = np.einsum("ei,ei->e", world_from_cam[ib, :3, 2], X - cb)
    return np.where((den > 1e-12) & (z > 0) & (zb > 0), z, np.nan)


def _on_lines(g: SceneGraph, edges: np.ndarray, world_from_cam: np.ndarray, *, iterations: int = 2):
    """(uv_a, uv_b) (E, 2) of each edge moved onto its epipolar lines: the Sampson correction
    x' = x - (x_b^T F x_a) J^T / |J|^2, iterated (each step removes the first-order error)."""
    F = _fundamental(g, world_from_cam, g.image[edges[:, 0]], g.image[edges[:, 1]])
    ua, ub = g.uv[edges[:, 0]].copy(), g.uv[edges[:, 1]].copy()
    one = np.ones((len(edges), 1))
    for _ in range(iterations):
        xa, xb = np.concatenate([ua, one], 1), np.concatenate([ub, one], 1)
        lb, la = np.einsum("eij,ej->ei", F, xa), np.einsum("eji,ej->ei", F, xb)
        num = np.sum(xb * lb, 1)
        den = np.maximum(np.sum(la[:, :2] ** 2, 1) + np.sum(lb[:, :2] ** 2, 1), 1e-300)
        ua, ub = ua - (num / den)[:, None] * la[:, :2], ub - (num / den)[:, None] * lb[:, :2]
    return ua, ub


def _rays(g: SceneGraph, img: np.ndarray, uv: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    x = np.einsum(
        "eij,ej->ei", np.linalg.inv(g.K)[img], np.concatenate([uv, np.ones((len(uv), 1))], 1)
    )
    d = np.einsum("eij,ej->ei", world_from_cam[img, :3, :3], x)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def depth_sensitivity(g: SceneGraph, edges: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """(E,) |d log z / d px|: how much the log depth of each edge moves when its keypoint in
    image b slides 1 px along its epipolar line (what one pixel of matching error costs)."""
    F = _fundamental(g, world_from_cam, g.image[edges[:, 0]], g.image[edges[:, 1]])
    xa = np.concatenate([g.uv[edges[:, 0]], np.ones((len(edges), 1))], 1)
    line = np.einsum("eij,ej->ei", F, xa)
    step = np.stack([line[:, 1], -line[:, 0]], 1)
    step /= np.maximum(np.linalg.norm(step, axis=1, keepdims=True), 1e-30)
    z = []
    for sign in (0.5, -0.5):
        uv = g.uv.copy()
        uv[edges[:, 1]] += sign * step
        z.append(edge_depths(_with_uv(g, uv), edges, world_from_cam))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.abs(np.log(z[0]) - np.log(z[1]))


def depth_jacobian(
    g: SceneGraph, edges: np.ndarray, rotvec: np.ndarray, *, step: float = 1e-4
) -> np.ndarray:
    """(E, 3C) d log z / d correction (radian) of each edge's two-view depth at `rotvec` (C, 3),
    by central differences."""
    C = rotvec.shape[0]
    J = np.zeros((len(edges), 3 * C))
    for k in range(3 * C):
        z = []
        for sign in (step, -step):
            x = rotvec.ravel().copy()
            x[k] += sign
            z.append(
                edge_depths(
                    g,
                    edges,
                    rotate_cameras(g.world_from_cam, g.camera, rotation_matrices(x.reshape(C, 3))),
                )
            )
        with np.errstate(invalid="ignore", divide="ignore"):
            J[:, k] = (np.log(z[0]) - np.log(z[1])) / (2 * step)
    return J


def _with_uv(g: SceneGraph, uv: np.ndarray) -> SceneGraph:
    from dataclasses import replace

    return replace(g, uv=uv)


def common_rotation(rotvec: np.ndarray, rig_from_cam: np.ndarray) -> dict:
    """Split corrections (C, 3) (camera frames) into one rotation of the rig (its rig-frame
    rotation vector, the chordal mean of the cameras' corrections expressed in the rig frame)
    and what is left per camera. `share` is the part of the summed squared angle that the common
    rotation explains (1: all cameras turned alike; 0: nothing in common)."""
    from scipy.spatial.transform import Rotation

    R = rig_from_cam[:, :3, :3]
    in_rig = R @ rotation_matrices(rotvec) @ np.swapaxes(R, 1, 2)  # the same turn, about rig axes
    common = Rotation.from_matrix(in_rig).mean()
    rest = (common.inv() * Rotation.from_matrix(in_rig)).magnitude()
    total = float(np.sum(np.linalg.norm(rotvec, axis=1) ** 2))
    share = 1.0 - float(np.sum(rest**2)) / total if total > 0 else 0.0
    return {
        "common_rotvec_rig": common.as_rotvec().tolist(),
        "common_deg": float(np.degrees(common.magnitude())),
        "per_camera_deg": np.degrees(rest).tolist(),
        "share": max(0.0, share),
    }


def num(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def corrected_poses(g: SceneGraph, rotvec: np.ndarray) -> np.ndarray:
    return rotate_cameras(g.world_from_cam, g.camera, rotation_matrices(rotvec))


def kinds_agreement(
    g: SceneGraph, world_from_cam: np.ndarray, given: np.ndarray
) -> tuple[float, int]:
    """How much better the rig and the car's motion agree on depth under the poses
    world_from_cam than under `given` (both (I, 4, 4)): a paired sign test, as a z-score, over
    the keypoints that are an end of both a spatial and a temporal match among `edges` (E, 2):
    per keypoint |log(z_rig / z_motion)|, each the two-view depth (raw rays) of one match of
    that kind. Motion stereo's depth rests on the world poses, the rig's on the calibration, so
    a correction that fits residuals by the wrong model (timing taken for a turn) moves them
    apart. (z, keypoints); z is NaN without such keypoints."""
    per_kind = []
    for k in (SPATIAL, TEMPORAL):
        e = g.edges[g.kind == k]
        e = np.vstack([e, e[:, ::-1]])  # each end as the image the depth is in
        node, first = np.unique(e[:, 0], return_index=True)
        per_kind.append((node, e[first]))
    common, i_s, i_t = np.intersect1d(per_kind[0][0], per_kind[1][0], return_indices=True)
    if not len(common):
        return float("nan"), 0
    gaps = []
    for poses in (world_from_cam, given):
        z_rig = edge_depths(g, per_kind[0][1][i_s], poses, on_lines=False)
        z_motion = edge_depths(g, per_kind[1][1][i_t], poses, on_lines=False)
        with np.errstate(invalid="ignore", divide="ignore"):
            gaps.append(np.abs(np.log(z_rig / z_motion)))
    ok = np.isfinite(gaps[0]) & np.isfinite(gaps[1]) & (gaps[0] != gaps[1])
    n = int(ok.sum())
    if n == 0:
        return float("nan"), 0
    better = int((gaps[0][ok] < gaps[1][ok]).sum())
    return (2 * better - n) / np.sqrt(n), n
