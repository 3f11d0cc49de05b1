"""The correspondences of a scene as one graph, its tracks, and N-view triangulation.

A node is one keypoint of one image (frame t, camera c); an edge is a spatial match (ring
pair k at frame t) or a temporal match (camera c between t and t+1) from matches.h5. A
track is a connected component of the edges that pass the gate: a point seen by camera i
and its neighbour at t and again at t+1 is one track, triangulated from all its views.
Components that hold two keypoints of the same image are contradictions (two different
points chained by a wrong match) and are dropped.

Everything is vectorised over nodes, edges and tracks; world poses are (I, 4, 4) per image.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass, field

import h5py
import numpy as np

from .cache import cross_key, pair_key, temporal_gap, temporal_key
from .errors import CacheError
from .geometry import regularised, relative_pose, skew, solve_normal
from .manifest import Manifest

SPATIAL, TEMPORAL, CROSS = 0, 1, 2


@dataclass(frozen=True, eq=False)
class SceneGraph:
    """Keypoints and matches of a scene, indexed globally.

    Images: frame (I,) frame index, camera (I,) ring index, K (I, 3, 3), world_from_cam
    (I, 4, 4) as the manifest states it (per-frame world poses where it has them, else the
    static rig calibration with the rig as the world of that frame).
    Nodes: image (M,), uv (M, 2) float64 pixels of an ideal pinhole with the image's K (the
    geometry's unit: the raw pixels themselves for a pinhole; camera_models.Lens.to_ideal),
    uv_raw (M, 2) the raw image pixels (None: uv). Edges: nodes (E, 2), kind (E,) SPATIAL |
    TEMPORAL | CROSS, group (E,) ring pair k (spatial), camera (temporal, any frame gap), 2 k
    (+1 reversed; across time). scene (I,): each image's scene where a rig's are pooled.
    """

    frame: np.ndarray
    camera: np.ndarray
    K: np.ndarray
    world_from_cam: np.ndarray
    image: np.ndarray
    uv: np.ndarray
    edges: np.ndarray
    kind: np.ndarray
    group: np.ndarray
    frame_ids: tuple[str, ...]
    ring: tuple[str, ...]
    uv_raw: np.ndarray | None = None
    scene: np.ndarray | None = None

    @property
    def raw_uv(self) -> np.ndarray:
        """(M, 2) the nodes' raw image pixels."""
        return self.uv if self.uv_raw is None else self.uv_raw

    @property
    def n_images(self) -> int:
        return len(self.frame)

    def image_index(self, t: int, camera: int) -> int:
        hit = np.flatnonzero((self.frame == t) & (self.camera == camera))
        return int(hit[0]) if len(hit) else -1


def matches_config(mf: h5py.File) -> dict:
    """The config attribute of an open matches.h5, checked for what the later stages read
    (sift.scale, match.guided_band); CacheError naming the file and the field otherwise."""
    try:
        cfg = json.loads(mf.attrs["config"])
        scale, band = float(cfg["sift"]["scale"]), float(cfg["match"].get("guided_band", 0.0))
    except KeyError as exc:
        raise CacheError(
            mf.filename, f"config.{exc.args[0]}", "missing: not a matches cache of this version"
        ) from None
    except (ValueError, TypeError, AttributeError) as exc:
        raise CacheError(mf.filename, "config", f"not a valid config ({exc})") from None
    if not (np.isfinite(scale) and 0 < scale <= 1 and np.isfinite(band) and band >= 0):
        raise CacheError(
            mf.filename, "config.sift.scale", f"out of range (scale {scale}, band {band})"
        )
    return cfg


def load_graph(
    mf: h5py.File, m: Manifest, *, use_world_poses: bool = True, motion: bool = True
) -> SceneGraph:
    """Read every keypoint and match of an open matches.h5 into a SceneGraph; a broken layout is
    a CacheError naming the file and the group. motion=False: of the temporal matches only the
    `tracked` ones (a keypoint with a spatial partner), not the motion stereo's others, and
    none of the pairs across time (the graph as without motion stereo)."""
    try:
        return _load_graph(mf, m, use_world_poses=use_world_poses, motion=motion)
    except (KeyError, ValueError, IndexError, TypeError) as exc:
        raise CacheError(
            mf.filename,
            "",
            f"broken matches layout ({type(exc).__name__}: {exc}); rerun "
            "extract-matches with --overwrite",
        ) from None


@dataclass
class _Images:
    """The keypoints of every image of a matches.h5: per image its frame, camera, K, pose, uv;
    per (frame, camera) its first node, keypoint count and each keypoint's node (local)."""

    frames: list = field(default_factory=list)
    cams: list = field(default_factory=list)
    Ks: list = field(default_factory=list)
    poses: list = field(default_factory=list)
    uvs: list = field(default_factory=list)
    raws: list = field(default_factory=list)
    offsets: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)
    local: dict = field(default_factory=dict)


def _read_images(mf: h5py.File, m: Manifest, use_world_poses: bool) -> _Images:
    im, n = _Images(), 0  # n: the nodes so far
    for t, fr in enumerate(m.frames):
        for name in m.ring:
            key = f"{fr.id}/{name}/keypoints"
            if key not in mf:
                continue
            cam = m.cameras[name]
            if use_world_poses:
                pose = fr.world_from_camera(cam)
            else:  # the static rig, placed by the frame's rig pose when there is one
                pose = None if fr.world_from_rig is None else fr.world_from_rig @ cam.rig_from_cam
            uv = mf[key][()].astype(np.float64)
            # A keypoint location is one node: SIFT gives a blob two orientations at the same
            # spot, and two nodes there would split its track or make it a contradiction.
            uv, im.local[(t, name)] = np.unique(uv, axis=0, return_inverse=True)
            im.raws.append(uv)
            im.counts[(t, name)] = len(im.local[(t, name)])
            im.offsets[(t, name)] = n
            n += len(uv)
            im.frames.append(t)
            im.cams.append(m.ring.index(name))
            im.Ks.append(cam.K)
            im.poses.append(cam.rig_from_cam if pose is None else pose)
            im.uvs.append(cam.lens.to_ideal(uv))
    return im


def _read_edges(mf: h5py.File, m: Manifest, im: _Images, motion: bool) -> tuple[list, list, list]:
    """The match groups of every frame as (edges, kinds, groups) parts: the ring pairs, each
    camera over time, and (motion) the pairs across time."""
    frame_ids = [fr.id for fr in m.frames]
    edges, kind, group = [], [], []

    def add(key: str, a: tuple, b: tuple, edge_kind: int, edge_group: int, keep=None) -> None:
        """The matches of group `key` between images a and b ((frame, camera) keys) as edges."""
        if a not in im.offsets or b not in im.offsets:
            return
        idx = _indices(mf, key, im.counts[a], im.counts[b])
        idx = idx if keep is None else idx[keep]
        ends = [im.local[a][idx[:, 0]] + im.offsets[a], im.local[b][idx[:, 1]] + im.offsets[b]]
        edges.append(np.stack(ends, 1))
        kind.append(np.full(len(idx), edge_kind))
        group.append(np.full(len(idx), edge_group))

    for t, fid in enumerate(frame_ids):
        for k, (src, dst) in enumerate(m.pairs()):
            if (key := pair_key(fid, k)) in mf:
                add(key, (t, src), (t, dst), SPATIAL, k)
        gaps = sorted(g for g in map(temporal_gap, mf[fid]) if g) if fid in mf else []
        for gap, name in itertools.product(gaps, m.ring):
            if (key := temporal_key(fid, name, gap)) not in mf:
                continue
            t1 = frame_ids.index(str(mf[key].attrs["next"]))
            tracked = not motion and "tracked" in mf[key]
            keep = mf[key]["tracked"][()].astype(bool) if tracked else None
            add(key, (t, name), (t1, name), TEMPORAL, m.ring.index(name), keep)
        for k, flip in itertools.product(range(len(m.pairs()) if motion else 0), (False, True)):
            if (key := cross_key(fid, k, flip)) in mf:
                x, y = str(mf[key].attrs["src"]), str(mf[key].attrs["dst"])
                t1 = frame_ids.index(str(mf[key].attrs["next"]))
                add(key, (t, x), (t1, y), CROSS, 2 * k + flip)
    return edges, kind, group


def _load_graph(
    mf: h5py.File, m: Manifest, *, use_world_poses: bool = True, motion: bool = True
) -> SceneGraph:
    im = _read_images(mf, m, use_world_poses)
    image = (
        np.concatenate([np.full(len(u), i) for i, u in enumerate(im.uvs)])
        if im.uvs
        else np.zeros(0, np.int64)
    )
    edges, kind, group = _read_edges(mf, m, im, motion)
    cat = lambda parts, shape, dt: np.concatenate(parts) if parts else np.zeros(shape, dt)
    edges, kind, group = (
        cat(edges, (0, 2), np.int64),
        cat(kind, (0,), np.int64),
        cat(group, (0,), np.int64),
    )
    # both orientations matched alike: one edge
    _, first = np.unique(edges, axis=0, return_index=True)
    first = np.sort(first)
    edges, kind, group = edges[first], kind[first], group[first]
    return SceneGraph(
        frame=np.asarray(im.frames, np.int64),
        camera=np.asarray(im.cams, np.int64),
        K=np.asarray(im.Ks, np.float64).reshape(-1, 3, 3),
        world_from_cam=np.asarray(im.poses, np.float64).reshape(-1, 4, 4),
        image=image.astype(np.int64),
        uv=cat(im.uvs, (0, 2), np.float64),
        edges=edges,
        kind=kind,
        group=group,
        frame_ids=tuple(fr.id for fr in m.frames),
        ring=tuple(m.ring),
        uv_raw=None
        if all(m.cameras[n].lens.is_pinhole for n in m.ring)
        else cat(im.raws, (0, 2), np.float64),
    )


def _indices(mf: h5py.File, key: str, n_a: int, n_b: int) -> np.ndarray:
    """The (M, 2) keypoint indices of a match group, checked against the keypoints they index."""
    idx = mf[key]["matches"][()].astype(np.int64).reshape(-1, 2)
    if len(idx) and (idx.min() < 0 or idx[:, 0].max() >= n_a or idx[:, 1].max() >= n_b):
        raise CacheError(
            mf.filename,
            f"{key}/matches",
            f"indexes keypoints that do not exist ({n_a} and {n_b} "
            "keypoints); rerun extract-matches with --overwrite",
        )
    return idx


def rotate_cameras(
    world_from_cam: np.ndarray, camera: np.ndarray, rotations: np.ndarray
) -> np.ndarray:
    """world_from_cam (I, 4, 4) with each image's camera re-oriented about its own centre:
    W' = W [R_c | 0], R_c = rotations[camera] (C, 3, 3). The centres (and so the metric
    baselines) stay where the calibration put them."""
    out = world_from_cam.copy()
    out[:, :3, :3] = world_from_cam[:, :3, :3] @ rotations[camera]
    return out


def epipolar_residuals(g: SceneGraph, world_from_cam: np.ndarray) -> np.ndarray:
    """Distances (E, 2) of each edge's keypoints to their epipolar lines (px, in image a and b)
    under the given poses: F = K_b^-T [t]x R K_a^-1 with [R|t] = cam_b_from_cam_a per edge."""
    F = _fundamental(g, world_from_cam, g.image[g.edges[:, 0]], g.image[g.edges[:, 1]])
    xa = np.concatenate([g.uv[g.edges[:, 0]], np.ones((len(g.edges), 1))], 1)
    xb = np.concatenate([g.uv[g.edges[:, 1]], np.ones((len(g.edges), 1))], 1)
    lb = np.einsum("eij,ej->ei", F, xa)  # line in image b
    la = np.einsum("eji,ej->ei", F, xb)  # line in image a
    num = np.abs(np.sum(xb * lb, 1))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.stack([num / np.hypot(la[:, 0], la[:, 1]), num / np.hypot(lb[:, 0], lb[:, 1])], 1)


class SampsonResiduals:
    """Signed first-order geometric (Sampson) errors (E,) px of a fixed set of edges as a
    function of the poses: the distance of each correspondence to the nearest one that
    satisfies its epipolar constraint, smooth in the poses (no point, no cheirality flips).

    With F = K_b^-T E K_a^-1 and normalised rays x^ = K^-1 x, the error is
    x^_b^T E x^_a / sqrt(|(E x^_a)_12 / f_b|^2 + |(E^T x^_b)_12 / f_a|^2). Edges are grouped by
    image pair once, so a call builds one E per pair (a scene has tens) and a few products per
    group. `jacobian` gives its exact derivative by each camera's rotation."""

    def __init__(self, g: SceneGraph, edges: np.ndarray):
        self.g = g
        key = g.image[edges[:, 0]] * g.n_images + g.image[edges[:, 1]]
        self.order = np.argsort(key, kind="stable")
        pairs, starts = np.unique(key[self.order], return_index=True)
        self.ia, self.ib = pairs // g.n_images, pairs % g.n_images
        self.bounds = np.append(starts, len(key))
        e = edges[self.order]
        Kinv = np.linalg.inv(g.K)
        ones = np.ones((len(e), 1))
        self.xa = np.einsum(
            "eij,ej->ei", Kinv[g.image[e[:, 0]]], np.concatenate([g.uv[e[:, 0]], ones], 1)
        )
        self.xb = np.einsum(
            "eij,ej->ei", Kinv[g.image[e[:, 1]]], np.concatenate([g.uv[e[:, 1]], ones], 1)
        )
        f = g.K[:, [0, 1], [0, 1]]  # (I, 2) focal lengths in x and y
        self.fa, self.fb = f[g.image[e[:, 0]]], f[g.image[e[:, 1]]]

    def _essential(self, world_from_cam: np.ndarray) -> np.ndarray:
        b_from_a = relative_pose(world_from_cam[self.ia], world_from_cam[self.ib])
        return skew(b_from_a[:, :3, 3]) @ b_from_a[:, :3, :3]

    def _lines(self, E: np.ndarray):
        la, lb = np.empty_like(self.xa), np.empty_like(self.xb)
        for p in range(len(E)):
            s = slice(self.bounds[p], self.bounds[p + 1])
            la[s] = self.xa[s] @ E[p].T  # E x^_a
            lb[s] = self.xb[s] @ E[p]  # E^T x^_b
        num = np.sum(self.xb * la, 1)
        den = np.sqrt(np.sum((la[:, :2] / self.fb) ** 2, 1) + np.sum((lb[:, :2] / self.fa) ** 2, 1))
        return la, lb, num, np.maximum(den, 1e-15)

    def __call__(self, world_from_cam: np.ndarray) -> np.ndarray:
        _, _, num, den = self._lines(self._essential(world_from_cam))
        out = np.empty(len(num))
        out[self.order] = num / den
        return out

    def jacobian(self, world_from_cam: np.ndarray, cameras: int) -> np.ndarray:
        """d error / d delta (E, 3 cameras): delta re-orients a camera as W' = W [I + [delta]x | 0],
        in its own frame (rotate_cameras' convention). A temporal edge's two views share a camera
        and both terms land in its columns."""
        E = self._essential(world_from_cam)
        la, lb, num, den = self._lines(E)
        J = np.zeros((len(num), 3 * cameras))
        # d den2 / d (la, lb)_12 / 2
        w = np.concatenate([la[:, :2] / self.fb**2, lb[:, :2] / self.fa**2], 1)
        group = np.repeat(np.arange(len(E)), np.diff(self.bounds))
        Ee = E[group]  # (n, 3, 3), the edge's pair
        cam_a, cam_b = self.g.camera[self.ia][group], self.g.camera[self.ib][group]
        xa, xb = self.xa, self.xb
        # dE = E [da]x (camera a) and dE = -[db]x E (camera b); la = E xa, lb = E^T xb, so
        # d num = (xa x lb) . da + (xb x la) . db, and the rows of d la, d lb follow alike.
        sides = (
            (
                cam_a,
                np.cross(xa, lb),
                (np.cross(xa, Ee[:, 0]), np.cross(xa, Ee[:, 1])),
                (_skew_row(lb, 0), _skew_row(lb, 1)),
            ),
            (
                cam_b,
                np.cross(xb, la),
                (_skew_row(la, 0), _skew_row(la, 1)),
                (np.cross(xb, Ee[:, :, 0]), np.cross(xb, Ee[:, :, 1])),
            ),
        )
        rows = np.arange(len(num))[:, None]
        for c, d_num, d_la, d_lb in sides:
            d_den2 = 2 * (
                w[:, :1] * d_la[0] + w[:, 1:2] * d_la[1] + w[:, 2:3] * d_lb[0] + w[:, 3:4] * d_lb[1]
            )
            J[rows, 3 * c[:, None] + np.arange(3)] += (
                d_num / den[:, None] - (num / (2 * den**3))[:, None] * d_den2
            )
        out = np.empty_like(J)
        out[self.order] = J
        return out


def _skew_row(v: np.ndarray, i: int) -> np.ndarray:
    """Row i of [v]x for each row of v (n, 3), as (n, 3)."""
    z = np.zeros(len(v))
    rows = ((z, -v[:, 2], v[:, 1]), (v[:, 2], z, -v[:, 0]), (-v[:, 1], v[:, 0], z))
    return np.stack(rows[i], 1)


def _fundamental(
    g: SceneGraph, world_from_cam: np.ndarray, ia: np.ndarray, ib: np.ndarray
) -> np.ndarray:
    """F (E, 3, 3) of image pairs (ia, ib): x_b^T F x_a = 0."""
    b_from_a = relative_pose(world_from_cam[ia], world_from_cam[ib])
    Kinv = np.linalg.inv(g.K)
    return np.swapaxes(Kinv[ib], 1, 2) @ skew(b_from_a[:, :3, 3]) @ b_from_a[:, :3, :3] @ Kinv[ia]


def connected_tracks(g: SceneGraph, keep: np.ndarray) -> np.ndarray:
    """Track id per node (M,), -1 for nodes in no track, from the edges where keep (E,) is True.

    Tracks are renumbered 0..T-1; a component with two keypoints of one image is dropped.
    """
    M = len(g.uv)
    e = g.edges[keep]
    # here, not above: scipy.sparse is a 0.2 s import every command paid
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(M, M))
    _, label = connected_components(adj, directed=False)
    in_edge = np.zeros(M, bool)
    in_edge[e.ravel()] = True
    label = np.where(in_edge, label, -1)
    nodes = np.flatnonzero(label >= 0)
    pair = label[nodes].astype(np.int64) * g.n_images + g.image[nodes]
    uniq, counts = np.unique(pair, return_counts=True)
    bad = np.unique(uniq[counts > 1] // g.n_images)
    label[nodes[np.isin(label[nodes], bad)]] = -1
    valid = label >= 0
    _, label[valid] = np.unique(label[valid], return_inverse=True)
    return label


def rig_seen_tracks(track: np.ndarray, frame: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """The ids among track (N,) with observations by two cameras at one frame (frame, camera
    (N,)): the tracks whose depth the rig measures, not the world poses alone."""
    valid = track >= 0
    views = np.unique(np.stack([track[valid], frame[valid], camera[valid]], 1), axis=0)
    shots, counts = np.unique(views[:, :2], axis=0, return_counts=True)
    return np.unique(shots[counts > 1, 0])


@dataclass(frozen=True, eq=False)
class TrackPoints:
    """N-view triangulation of tracks. Per track (T,): X (T, 3) world, angle (degrees, the
    widest pair of rays), views, cameras (distinct). Per observation (O,): node, track, depth
    (z in its camera), sigma (1-sigma depth, metres), error (reprojection, px)."""

    X: np.ndarray
    angle: np.ndarray
    views: np.ndarray
    cameras: np.ndarray
    node: np.ndarray
    track: np.ndarray
    depth: np.ndarray
    sigma: np.ndarray
    error: np.ndarray


def triangulate_tracks(
    g: SceneGraph,
    track_of_node: np.ndarray,
    world_from_cam: np.ndarray,
    *,
    pixel_sigma: float = 0.5,
) -> TrackPoints:
    """Triangulate every track from all its views.

    The point minimises the sum of squared distances to its viewing rays, each weighted by
    (f / r)^2 (r: distance along the ray), i.e. in pixel units: one unweighted pass gives r,
    a weighted pass the point. The same normal matrix, A = sum (f/r)^2 (I - d d^T), is the
    point's information for 1 px of isotropic image noise, so sigma_z = pixel_sigma
    sqrt(a^T A^-1 a) with a the camera's optical axis: the depth uncertainty from all views.
    """
    node = np.flatnonzero(track_of_node >= 0)
    order = np.argsort(track_of_node[node], kind="stable")
    node = node[order]
    track = track_of_node[node]
    T = int(track.max()) + 1 if len(track) else 0
    img = g.image[node]
    R = world_from_cam[img, :3, :3]
    c = world_from_cam[img, :3, 3]
    rays = np.einsum(
        "oij,oj->oi",
        np.linalg.inv(g.K)[img],
        np.concatenate([g.uv[node], np.ones((len(node), 1))], 1),
    )
    d = np.einsum("oij,oj->oi", R, rays)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    P = np.eye(3) - d[:, :, None] * d[:, None, :]
    f = g.K[img, 0, 0]
    starts = np.searchsorted(track, np.arange(T))
    w = np.ones(len(node))
    for _ in range(2):
        A = np.add.reduceat(P * w[:, None, None], starts, axis=0) if T else np.zeros((0, 3, 3))
        b = (
            np.add.reduceat(np.einsum("oij,oj->oi", P, c) * w[:, None], starts, axis=0)
            if T
            else np.zeros((0, 3))
        )
        X = solve_normal(A, b)
        r = np.maximum(np.linalg.norm(X[track] - c, axis=1), 1e-3)
        w = (f / r) ** 2
    Xc = np.einsum("oji,oj->oi", R, X[track] - c)  # R^T (X - c)
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = np.einsum("oij,oj->oi", g.K[img], Xc / Xc[:, 2:3])[:, :2]
    residual = proj - g.uv[node]
    cov = np.linalg.inv(regularised(A))
    axis = R[:, :, 2]
    sigma = pixel_sigma * np.sqrt(np.maximum(np.einsum("oi,oij,oj->o", axis, cov[track], axis), 0))
    u = X[track] - c
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    mean = np.add.reduceat(u, starts, axis=0) if T else np.zeros((0, 3))
    mean /= np.linalg.norm(mean, axis=1, keepdims=True)
    half = np.degrees(np.arccos(np.clip(np.sum(u * mean[track], 1), -1, 1)))
    angle = 2 * np.maximum.reduceat(half, starts) if T else np.zeros(0)
    views = np.diff(np.append(starts, len(node)))
    cameras = cameras_per_track(track, g.camera[img], T)
    return TrackPoints(
        X=X,
        angle=angle,
        views=views,
        cameras=cameras,
        node=node,
        track=track,
        depth=Xc[:, 2],
        sigma=sigma,
        error=np.linalg.norm(residual, axis=1),
    )


def cameras_per_track(track: np.ndarray, camera: np.ndarray, T: int) -> np.ndarray:
    """(T,) the number of distinct cameras among the views (track (N,), camera (N,)) of T
    tracks."""
    pairs = np.unique(np.stack([track, camera], 1), axis=0)
    return np.bincount(pairs[:, 0], minlength=T)
