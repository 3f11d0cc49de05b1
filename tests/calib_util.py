"""A rig and scene built from geometry alone (no rendering, no SIFT): exact correspondences,
known calibration errors, for the calibration and track tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from sfm_pseudo.manifest import Camera, Frame, Manifest
from sfm_pseudo.synthetic import SURROUND, intrinsics, rig_from_cam, world_from_rig
from sfm_pseudo.tracks import SPATIAL, TEMPORAL, SceneGraph

SIZE = (640, 384)


def street_points(n: int, rng: np.random.Generator) -> np.ndarray:
    """Facades on both sides (y = +-9 m), ground and a far wall: (n, 3) world points."""
    k = n // 3
    facade = np.stack([rng.uniform(-25, 35, k), rng.choice([-9.0, 9.0], k) + rng.uniform(-1, 1, k),
                       rng.uniform(0.2, 7, k)], 1)
    ground = np.stack([rng.uniform(-20, 30, k), rng.uniform(-8, 8, k), np.zeros(k)], 1)
    far = np.stack([rng.uniform(-35, 45, n - 2 * k), rng.uniform(-30, 30, n - 2 * k), rng.uniform(0, 10, n - 2 * k)], 1)
    return np.concatenate([facade, ground, far])


def rig_scene(errors_deg: np.ndarray | None, *, frames: int, noise_px: float = 0.3, seed: int = 0,
              outliers: float = 0.1, n_points: int = 6000) -> tuple[SceneGraph, Manifest, dict]:
    """The six-camera surround rig over `frames` frames, its calibration rotated by errors_deg
    ((6, 3) rotation vectors in degrees, camera frame; None = exact). Returns the graph (the
    stated calibration), the manifest that states it, and the truth: T_rig_from_cam per camera,
    the world points X and the point of each node."""
    rng = np.random.default_rng(seed)
    specs = SURROUND
    names = [s.name for s in specs]
    Ks = {s.name: intrinsics(s, *SIZE) for s in specs}
    true = {s.name: rig_from_cam(s) for s in specs}
    errors = np.zeros((6, 3)) if errors_deg is None else np.radians(np.asarray(errors_deg, float))
    stated = {}
    for c, name in enumerate(names):
        T = true[name].copy()
        T[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(errors[c]).as_matrix()
        stated[name] = T
    X = street_points(n_points, rng)
    img_frame, img_cam, img_K, img_pose, uvs, seen = [], [], [], [], [], []
    for t in range(frames):
        W = world_from_rig(t)
        for c, name in enumerate(names):
            cam_from_world = np.linalg.inv(W @ true[name])
            Xc = X @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
            uv = (Xc / Xc[:, 2:3]) @ Ks[name].T
            vis = (Xc[:, 2] > 1.0) & (uv[:, 0] >= 0) & (uv[:, 0] < SIZE[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < SIZE[1])
            ids = np.flatnonzero(vis)
            img_frame.append(t)
            img_cam.append(c)
            img_K.append(Ks[name])
            img_pose.append(W @ stated[name])
            uvs.append(uv[ids, :2] + rng.normal(0, noise_px, (len(ids), 2)))
            seen.append(ids)
    offsets = np.cumsum([0] + [len(s) for s in seen])
    lookup = [dict(zip(s.tolist(), range(o, o + len(s)))) for s, o in zip(seen, offsets)]
    edges, kind, group = [], [], []

    def link(i, j, k, g):
        common = np.intersect1d(seen[i], seen[j])
        if len(common):
            e = np.stack([[lookup[i][p] for p in common], [lookup[j][p] for p in common]], 1)
            n_out = int(outliers * len(e))
            if n_out:  # wrong partners: shuffled among the pair's own keypoints
                e[:n_out, 1] = rng.choice(e[:, 1], n_out)
            edges.append(e)
            kind.append(np.full(len(e), k))
            group.append(np.full(len(e), g))

    pairs = [(names[i], names[(i + 1) % 6]) for i in range(6)]
    for t in range(frames):
        for k in range(6):
            link(t * 6 + k, t * 6 + (k + 1) % 6, SPATIAL, k)
        if t + 1 < frames:
            for c in range(6):
                link(t * 6 + c, (t + 1) * 6 + c, TEMPORAL, c)
    e = np.concatenate(edges)
    g = SceneGraph(frame=np.array(img_frame), camera=np.array(img_cam), K=np.array(img_K),
                   world_from_cam=np.array(img_pose), image=np.repeat(np.arange(len(seen)), [len(s) for s in seen]),
                   uv=np.concatenate(uvs), edges=e, kind=np.concatenate(kind), group=np.concatenate(group),
                   frame_ids=tuple(f"{t:06d}" for t in range(frames)),
                   ring=tuple(names))
    cameras = {n: Camera(n, SIZE[0], SIZE[1], Ks[n], stated[n]) for n in names}
    fr = tuple(Frame(id=f"{t:06d}", images={n: Path(f"{n}.png") for n in names}, world_from_rig=world_from_rig(t))
               for t in range(frames))
    m = Manifest(file=Path("geometry.json"), dataset="synthetic", scene="geometry", image_root=Path("."),
                 cameras=cameras, ring=tuple(names), frames=fr, sha256="0" * 64)
    assert all(p == q for p, q in zip(m.pairs(), pairs))
    return g, m, {"T_rig_from_cam": true, "X": X, "point_of_node": np.concatenate(seen)}


def aligned_errors_deg(refined: dict[str, np.ndarray], true: dict[str, np.ndarray]) -> np.ndarray:
    """Per camera, the rotation error after the best common rotation of the whole rig (the
    gauge that a scene without a reference does not fix)."""
    names = list(true)
    G = Rotation.from_matrix([true[n][:3, :3] @ refined[n][:3, :3].T for n in names]).mean().as_matrix()
    return np.array([np.degrees(Rotation.from_matrix(true[n][:3, :3].T @ G @ refined[n][:3, :3]).magnitude())
                     for n in names])
