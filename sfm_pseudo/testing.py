"""Rigs with known errors, for tests and benchmarks alike: a rig and scene built from geometry
alone (no rendering, no SIFT), with exact correspondences and known calibration errors
(`rig_scene`), and the measures of a calibration against that truth. Public, so that the
benchmarks (bench_calibration_ba) and the tests share one definition."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .manifest import Camera, Frame, Manifest
from .synthetic import (
    SURROUND,
    CameraSpec,
    intrinsics,
    rig_from_cam,
    stereo_rig,
    world_from_rig,
)
from .tracks import SPATIAL, TEMPORAL, SceneGraph

SIZE = (640, 384)


def street_points(n: int, rng: np.random.Generator) -> np.ndarray:
    """Facades on both sides (y = +-9 m), ground and a far wall: (n, 3) world points."""
    k = n // 3
    facade = np.stack(
        [
            rng.uniform(-25, 35, k),
            rng.choice([-9.0, 9.0], k) + rng.uniform(-1, 1, k),
            rng.uniform(0.2, 7, k),
        ],
        1,
    )
    ground = np.stack([rng.uniform(-20, 30, k), rng.uniform(-8, 8, k), np.zeros(k)], 1)
    far = np.stack(
        [
            rng.uniform(-35, 45, n - 2 * k),
            rng.uniform(-30, 30, n - 2 * k),
            rng.uniform(0, 10, n - 2 * k),
        ],
        1,
    )
    return np.concatenate([facade, ground, far])


def stereo(baseline: float) -> tuple[CameraSpec, ...]:
    return stereo_rig(baseline)


def _rig_pose(t: int, speed: float) -> np.ndarray:
    """The street's trajectory; under 5 cm a frame, a car standing still that creeps `speed` m."""
    if speed >= 0.05:
        return world_from_rig(t, speed=speed)
    W = world_from_rig(0)
    W[0, 3] += speed * t
    return W


SHUTTER_ROWS = 4  # a rolling shutter reads its rows in bands of this many, each at its time


def rig_scene(
    errors_deg: np.ndarray | None,
    *,
    frames: int,
    noise_px: float = 0.3,
    seed: int = 0,
    outliers: float = 0.1,
    n_points: int = 6000,
    specs: tuple[CameraSpec, ...] = SURROUND,
    closed: bool | None = None,
    shift_m: np.ndarray | None = None,
    speed: float = 1.0,
    trigger: np.ndarray | None = None,
    readout: float = 0.0,
) -> tuple[SceneGraph, Manifest, dict]:
    """A rig (`specs`, default the six-camera surround rig; a ring, closed unless `closed` is
    False or it has two cameras) over `frames` frames moving at `speed` (1: the synthetic
    street's motion; under 0.05: standing, creeping `speed` m a frame), its calibration rotated by
    errors_deg ((C, 3) rotation vectors in degrees, camera frame; None = exact) and its camera
    centres moved by shift_m ((C, 3) metres, rig frame; None = exact); with `trigger` ((C,) frame
    periods) camera c fires that much after the frame's time (its keypoints seen from there, its
    pose stated at the frame's time); with `readout` (frame periods) a rolling shutter reads
    each camera's rows top to bottom over that long, its middle row at the trigger. Returns the
    graph (the stated calibration), the manifest that states it, and the truth: T_rig_from_cam
    per camera, the world points X and the point of each node."""
    rng = np.random.default_rng(seed)
    C = len(specs)
    closed = C > 2 if closed is None else closed and C > 2
    names = [s.name for s in specs]
    Ks = {s.name: intrinsics(s, *SIZE) for s in specs}
    true = {s.name: rig_from_cam(s) for s in specs}
    stated = _stated(true, names, errors_deg, shift_m)
    X = street_points(n_points, rng)
    timing = (np.zeros(C) if trigger is None else np.asarray(trigger, float), readout)
    images = _observe(X, names, Ks, true, stated, frames, speed, timing, noise_px, rng)
    seen = images["seen"]
    pairs = [(names[i], names[(i + 1) % C]) for i in range(C if closed else C - 1)]
    edges, kind, group = _links(seen, frames, C, len(pairs), outliers, rng)
    g = SceneGraph(
        frame=np.array(images["frame"]),
        camera=np.array(images["camera"]),
        K=np.array(images["K"]),
        world_from_cam=np.array(images["pose"]),
        image=np.repeat(np.arange(len(seen)), [len(s) for s in seen]),
        uv=np.concatenate(images["uv"]),
        edges=edges,
        kind=kind,
        group=group,
        frame_ids=tuple(f"{t:06d}" for t in range(frames)),
        ring=tuple(names),
    )
    m = _manifest(names, Ks, stated, frames, speed, closed)
    if not all(p == q for p, q in zip(m.pairs(), pairs)):
        raise ValueError("the manifest's ring pairs are not the graph's")
    return g, m, {"T_rig_from_cam": true, "X": X, "point_of_node": np.concatenate(seen)}


def _stated(true: dict, names: list, errors_deg, shift_m) -> dict[str, np.ndarray]:
    """The calibration the manifest states: each camera turned by its error (degrees, camera
    frame) and its centre moved by its shift (m, rig frame)."""
    C = len(names)
    errors = np.zeros((C, 3)) if errors_deg is None else np.radians(np.asarray(errors_deg, float))
    shifts = np.zeros((C, 3)) if shift_m is None else np.asarray(shift_m, float)
    stated = {}
    for c, name in enumerate(names):
        T = true[name].copy()
        T[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(errors[c]).as_matrix()
        T[:3, 3] += shifts[c]
        stated[name] = T
    return stated


def _observe(X, names, Ks, true, stated, frames, speed, timing, noise_px, rng) -> dict:
    """Each image's frame, camera, K, stated pose, noisy uv of the points it sees and their
    ids: the true rig (fired at its trigger offset, each band of rows read at its time under a
    rolling shutter; timing: (trigger (C,), readout)) projects, the stated one is recorded."""
    trigger, readout = timing
    bands = np.arange(0, SIZE[1], SHUTTER_ROWS) if readout else np.array([0])
    out = {"frame": [], "camera": [], "K": [], "pose": [], "uv": [], "seen": []}
    for t in range(frames):
        for c, name in enumerate(names):
            uv, ids = [], []
            for r0 in bands:  # the points that land in rows r0.. when those rows are read
                r1 = r0 + SHUTTER_ROWS if readout else SIZE[1]
                when = t + trigger[c] + readout * ((r0 + r1) / 2 / SIZE[1] - 0.5)
                cam_from_world = np.linalg.inv(_rig_pose(when, speed) @ true[name])
                Xc = X @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
                p = (Xc / Xc[:, 2:3]) @ Ks[name].T
                inside = (p[:, 0] >= 0) & (p[:, 0] < SIZE[0]) & (p[:, 1] >= r0) & (p[:, 1] < r1)
                hit = np.flatnonzero((Xc[:, 2] > 1.0) & inside)
                uv.append(p[hit, :2])
                ids.append(hit)
            order = np.argsort(np.concatenate(ids), kind="stable")
            ids, uv = np.concatenate(ids)[order], np.concatenate(uv)[order]
            out["frame"].append(t)
            out["camera"].append(c)
            out["K"].append(Ks[name])
            out["pose"].append(_rig_pose(t, speed) @ stated[name])
            out["uv"].append(uv + rng.normal(0, noise_px, (len(ids), 2)))
            out["seen"].append(ids)
    return out


def _links(seen: list, frames: int, C: int, n_pairs: int, outliers: float, rng):
    """The edges (each ring pair at each frame, each camera to the next frame) between the
    images that see a point, `outliers` of each pair's given wrong partners; (edges, kind,
    group)."""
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

    for t in range(frames):
        for k in range(n_pairs):
            link(t * C + k, t * C + (k + 1) % C, SPATIAL, k)
        if t + 1 < frames:
            for c in range(C):
                link(t * C + c, (t + 1) * C + c, TEMPORAL, c)
    return np.concatenate(edges), np.concatenate(kind), np.concatenate(group)


def _manifest(names, Ks, stated, frames: int, speed: float, closed: bool) -> Manifest:
    cameras = {n: Camera(n, SIZE[0], SIZE[1], Ks[n], stated[n]) for n in names}
    fr = tuple(
        Frame(
            id=f"{t:06d}",
            images={n: Path(f"{n}.png") for n in names},
            world_from_rig=_rig_pose(t, speed),
        )
        for t in range(frames)
    )
    return Manifest(
        file=Path("geometry.json"),
        dataset="synthetic",
        scene="geometry",
        image_root=Path("."),
        cameras=cameras,
        ring=tuple(names),
        frames=fr,
        sha256="0" * 64,
        ring_closed=closed,
    )


def aligned_errors_deg(refined: dict[str, np.ndarray], true: dict[str, np.ndarray]) -> np.ndarray:
    """Per camera, the rotation error after the best common rotation of the whole rig (the
    gauge that a scene without a reference does not fix)."""
    names = list(true)
    G = (
        Rotation.from_matrix([true[n][:3, :3] @ refined[n][:3, :3].T for n in names])
        .mean()
        .as_matrix()
    )
    return np.array(
        [
            np.degrees(Rotation.from_matrix(true[n][:3, :3].T @ G @ refined[n][:3, :3]).magnitude())
            for n in names
        ]
    )


def depth_errors(
    g: SceneGraph, m: Manifest, truth: dict, doc: dict, *, kind: int = SPATIAL
) -> dict[str, float]:
    """Median abs rel against the true depths of the true matches of `kind` (SPATIAL: the ring's
    pairs, which a turn of the whole rig barely moves; TEMPORAL: a camera's frame-to-frame
    pairs, whose world poses carry such a turn), triangulated
    (calibration.evidence.edge_depths) under the given calibration, under the correction the
    document applies and under the full fitted correction."""
    from sfm_pseudo.geometry import rotation_matrices
    from sfm_pseudo.tracks import rotate_cameras

    from .calibration.evidence import edge_depths

    e = g.edges[g.kind == kind]
    pn = truth["point_of_node"]
    e = e[pn[e[:, 0]] == pn[e[:, 1]]]
    img = g.image[e[:, 0]]
    names = list(m.ring)
    fix = np.stack(
        [np.linalg.inv(m.cameras[n].rig_from_cam) @ truth["T_rig_from_cam"][n] for n in names]
    )
    true_pose = g.world_from_cam[img] @ fix[g.camera[img]]
    X = truth["X"][pn[e[:, 0]]]
    z_true = np.einsum("ej,ej->e", true_pose[:, :3, 2], X - true_pose[:, :3, 3])
    zero = np.zeros((len(names), 3))
    corrections = {
        "given": zero,
        "fitted": np.array([doc["cameras"][n]["fitted_rotvec"] for n in names]),
        "applied": np.array([doc["cameras"][n]["rotvec"] for n in names])
        if doc["applied"]
        else zero,
    }
    out = {}
    for name, rotvec in corrections.items():
        z = edge_depths(g, e, rotate_cameras(g.world_from_cam, g.camera, rotation_matrices(rotvec)))
        ok = np.isfinite(z)
        out[name] = float(np.median(np.abs(z[ok] - z_true[ok]) / z_true[ok]))
    return out
