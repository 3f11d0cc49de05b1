"""Scene calibration against COLMAP's rig bundle adjustment, on the rendered 4-frame ring of
bench_calibration (issue 30's target: at least COLMAP's points at no higher median error).

Per draw of a 0.3-degree miscalibration (6-camera ring, 4 frames, 640x384, image noise and
gains): our default (extract-matches + triangulate, which calibrates), and what a user would
run instead: COLMAP through pycolmap with the known frame poses and the stated rig
(`apply_rig_config`), its own SIFT and exhaustive matching, `triangulate_points` with
`ba_refine_sensor_from_rig`. Both are scored against the rendered depth: every COLMAP
observation's z in its camera against the ground truth at its keypoint, every pseudo point of
ours the same way. The clean rig (our default on the true calibration) is the reference. Ours
runs three times: the default (with motion stereo points and the pairs across time), the rig's
points only (--no-motion), and the default on COLMAP's own SIFT (--features colmap). Then
where COLMAP's rig pairs and our own true matches are lost in our stages (detection,
matching, the gates and track rules), and the motion stereo bound swept for both SIFTs.

The rotations: each camera's error against the truth, absolute and after the best common
rotation of the rig, ours and COLMAP's; and what a common error costs the depth, on the clean
scene with its whole rig turned by 0.3 degrees about each of its axes (--no-calibrate, and the
default that calibrates it).

    .venv/bin/python benchmarks/bench_colmap_rig.py [--seeds 1 2 3] [--markdown FILE]
        [--readme docs/pipeline.md]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from common import MARKDOWN_HELP, replace_block, tee_markdown
from scenes import miscalibrated_ring, rotation_error_parts, rotation_errors, true_rotations
from sfm_pseudo.config import ExtractConfig, SiftConfig, TriangulateConfig
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.synthetic import SURROUND, make_synthetic
from sfm_pseudo.triangulate import triangulate


def _rigid(pycolmap, T: np.ndarray):
    return pycolmap.Rigid3d(
        pycolmap.Rotation3d(np.ascontiguousarray(T[:3, :3])), np.ascontiguousarray(T[:3, 3])
    )


def colmap_rig_ba(manifest: Path, work: Path) -> dict:
    """COLMAP with the known frame poses and the stated rig, sensor_from_rig refined by its
    bundle adjustment: points, observations, median abs rel of the observations' z, seconds."""
    import pycolmap

    m = load_manifest(manifest)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    db, root, t0 = work / "database.db", m.image_root, time.perf_counter()
    ref = m.ring[0]
    for c in m.ring:  # one PINHOLE camera per ring camera, with its K (COLMAP: +0.5 px)
        K = m.cameras[c].K
        pycolmap.extract_features(
            db,
            root,
            image_names=[fr.images[c].relative_to(root).as_posix() for fr in m.frames],
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=pycolmap.ImageReaderOptions(
                camera_model="PINHOLE",
                camera_params=f"{K[0, 0]},{K[1, 1]},{K[0, 2] + 0.5},{K[1, 2] + 0.5}",
            ),
            device=pycolmap.Device.cpu,
        )
    config = pycolmap.RigConfig()
    cams = []
    for c in m.ring:
        rc = pycolmap.RigConfigCamera()
        rc.image_prefix = f"rgb/{c}/"
        rc.ref_sensor = c == ref
        if c != ref:  # the stated calibration: cam_c from cam_ref
            stated = np.linalg.inv(m.cameras[c].rig_from_cam) @ m.cameras[ref].rig_from_cam
            rc.cam_from_rig = _rigid(pycolmap, stated)
        cams.append(rc)
    config.cameras = cams
    database = pycolmap.Database.open(str(db))
    pycolmap.apply_rig_config([config], database)
    database.close()
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    rec = pycolmap.Reconstruction()
    database = pycolmap.Database.open(str(db))
    for camera in database.read_all_cameras():
        rec.add_camera(camera)
    for rig in database.read_all_rigs():
        rec.add_rig(rig)
    images = {im.image_id: im for im in database.read_all_images()}
    frame_of = {fr.images[ref].relative_to(root).as_posix(): fr for fr in m.frames}
    for frame in database.read_all_frames():
        names = [images[d.id].name for d in frame.data_ids if d.id in images]
        fr = next(frame_of[n] for n in names if n in frame_of)
        T = np.linalg.inv(fr.world_from_rig @ m.cameras[ref].rig_from_cam)  # ref from world
        frame.rig_from_world = _rigid(pycolmap, T)
        rec.add_frame(frame)
    for image in images.values():
        keypoints = database.read_keypoints(image.image_id)[:, :2].astype(np.float64)
        image.points2D = pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in keypoints])
        rec.add_image(image)
    database.close()
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_sensor_from_rig = True
    (work / "sparse").mkdir()
    result = pycolmap.triangulate_points(rec, db, root, work / "sparse", options=options)
    seconds = time.perf_counter() - t0
    return {**_score_colmap(result, m, root), "seconds": seconds}


def colmap_rotations(sparse: Path, manifest: Path) -> list[np.ndarray]:
    """COLMAP's refined rig as our T_rig_from_cam rotations (3, 3) in ring order. Its rig frame
    is the reference camera (the ring's first), whose stated calibration it keeps."""
    import pycolmap

    m = load_manifest(manifest, check_images=False)
    rec = pycolmap.Reconstruction(str(sparse))
    rig = next(iter(rec.rigs.values()))
    camera_of = {
        fr.images[c].relative_to(m.image_root).as_posix(): c for fr in m.frames for c in m.ring
    }
    camera_id = {camera_of[im.name]: im.camera_id for im in rec.images.values()}
    rig_from_ref = m.cameras[m.ring[0]].rig_from_cam[:3, :3]
    out = [rig_from_ref]
    for c in m.ring[1:]:
        sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_id[c])
        out.append(rig_from_ref @ rig.sensor_from_rig(sensor).rotation.matrix().T)
    return out


def rotation_row(label: str, absolute, free, common) -> str:
    """A table line: absolute and gauge-free errors (max, mean) and the common error, deg."""
    return (
        f"| {label} | {np.max(absolute):.4f}, {np.mean(absolute):.4f} | "
        f"{np.max(free):.4f}, {np.mean(free):.4f} | "
        + ", ".join(f"{v:+.4f}" for v in common)
        + " |"
    )


AXES = ("roll", "pitch", "yaw")  # about the rig's x (forward), y (left), z (up)


def turned(manifest: Path, axis: int, degrees: float) -> Path:
    """The manifest with its whole rig turned by `degrees` about one rig axis (every camera
    about its own centre: T_rig_from_cam = [Q R | t]), written beside it."""
    from scipy.spatial.transform import Rotation

    doc = json.loads(manifest.read_text())
    Q = Rotation.from_rotvec(np.radians(degrees) * np.eye(3)[axis]).as_matrix()
    for cam in doc["cameras"].values():
        T = np.array(cam["T_rig_from_cam"])
        T[:3, :3] = Q @ T[:3, :3]
        cam["T_rig_from_cam"] = T.tolist()
    path = manifest.with_name(f"manifest_{AXES[axis]}.json")
    path.write_text(json.dumps(doc))
    return path


# Ours: (motion stereo, SIFT backend, label); the clean reference is the first two's (by motion).
VARIANTS = (
    (1, "opencv", "default"),
    (0, "opencv", "rig only (--no-motion)"),
    (1, "colmap", "--features colmap"),
)

# What sees a 3D point: two cameras at one time (the rig), two cameras only at different times,
# or one camera over frames (motion stereo).
KINDS = ("rig", "cross-time", "one camera")


def _kind(frames: np.ndarray, cameras: np.ndarray) -> int:
    """KINDS index of a track from its views' frame and camera indices."""
    if len(np.unique(frames * 1000 + cameras)) > len(np.unique(frames)):
        return 0
    return 1 if len(np.unique(cameras)) > 1 else 2


def _score_colmap(rec, m, root: Path) -> dict:
    """Every observation's z in its camera against the rendered depth at its keypoint."""
    by_name = {
        fr.images[c].relative_to(root).as_posix(): (t, fr, k)
        for t, fr in enumerate(m.frames)
        for k, c in enumerate(m.ring)
    }
    kind = {
        pid: _kind(
            *np.array([by_name[rec.images[e.image_id].name][::2] for e in p.track.elements]).T
        )
        for pid, p in rec.points3D.items()
    }
    depth_maps, rel, kinds, observations = {}, [], [], 0
    for image_id, image in rec.images.items():
        _, fr, k = by_name[image.name]
        gt = depth_maps.setdefault(image.name, np.load(fr.depth[m.ring[k]]))
        cam_from_world = image.cam_from_world().matrix()
        ids = [p.point3D_id for p in image.points2D if p.has_point3D()]
        if not ids:
            continue
        uv = np.array([p.xy for p in image.points2D if p.has_point3D()]) - 0.5
        xyz = np.array([rec.points3D[i].xyz for i in ids])
        z = xyz @ cam_from_world[:3, :3].T[:, 2] + cam_from_world[2, 3]
        r = np.clip(np.round(uv[:, 1]).astype(int), 0, gt.shape[0] - 1)
        col = np.clip(np.round(uv[:, 0]).astype(int), 0, gt.shape[1] - 1)
        ok = gt[r, col] > 0
        rel.append(np.abs(z[ok] / gt[r, col][ok] - 1))
        kinds.append(np.array([kind[i] for i in ids])[ok])
        observations += len(ids)
    return {
        "points": rec.num_points3D(),
        "observations": observations,
        **_by_kind(rel, kinds),
    }


def _by_kind(rel: list, kinds: list) -> dict:
    """The median abs rel of all scored observations, and per KINDS (count, median)."""
    rel = np.concatenate(rel) if rel else np.zeros(0)
    kinds = np.concatenate(kinds) if kinds else np.zeros(0, int)
    med = lambda x: float(np.median(x)) if x.size else float("nan")  # noqa: E731
    return {
        "median_abs_rel": med(rel),
        "kinds": {
            name: (int((kinds == i).sum()), med(rel[kinds == i])) for i, name in enumerate(KINDS)
        },
    }


def _near(a: np.ndarray, b: np.ndarray, px: float) -> np.ndarray:
    """(len(a),) bool: a point of b within px of each point of a."""
    from scipy.spatial import cKDTree

    if not len(a) or not len(b):
        return np.zeros(len(a), bool)
    return cKDTree(b).query(a, distance_upper_bound=px)[0] <= px


def colmap_pairs_in_ours(sparse: Path, manifest: Path, out: Path) -> dict:
    """COLMAP's same-time neighbour pairs (two observations of one of its 3D points by ring
    neighbours at one frame), followed through our stages: a keypoint of ours at both (< 1 px),
    our match between them, both among our pseudo points (< 0.01 px). What is left is where
    we lose what COLMAP keeps."""
    import h5py
    import pycolmap

    from sfm_pseudo.cache import matches_path, pair_key, pseudo_depth_path

    m = load_manifest(manifest, check_images=False)
    rec = pycolmap.Reconstruction(str(sparse))
    root = m.image_root
    by_name = {
        fr.images[c].relative_to(root).as_posix(): (t, c)
        for t, fr in enumerate(m.frames)
        for c in m.ring
    }
    obs = {}  # (t, camera) -> uv (N, 2) and 3D point ids (N,)
    for image in rec.images.values():
        kept = [p for p in image.points2D if p.has_point3D()]
        obs[by_name[image.name]] = (
            np.array([p.xy for p in kept]).reshape(-1, 2) - 0.5,
            np.array([p.point3D_id for p in kept], np.int64),
        )
    n = {"pairs": 0, "keypoints": 0, "matched": 0, "kept": 0}
    with (
        h5py.File(matches_path(out, m.scene)) as mf,
        h5py.File(pseudo_depth_path(out, m.scene)) as pf,
    ):
        for t, fr in enumerate(m.frames):
            for k, (a, b) in enumerate(m.pairs()):
                if (t, a) not in obs or (t, b) not in obs:
                    continue
                (ua, pa), (ub, pb) = obs[(t, a)], obs[(t, b)]
                _, xa, xb = np.intersect1d(pa, pb, return_indices=True)
                ua, ub = ua[xa], ub[xb]
                kpa, kpb = (mf[f"{fr.id}/{c}/keypoints"][()] for c in (a, b))
                has = _near(ua, kpa, 1.0) & _near(ub, kpb, 1.0)
                idx = mf[pair_key(fr.id, k)]["matches"][()] if pair_key(fr.id, k) in mf else []
                # ours: a match whose ends lie within 1 px of COLMAP's two observations
                ends = (
                    np.concatenate([kpa[idx[:, 0]], kpb[idx[:, 1]]], 1)
                    if len(idx)
                    else np.zeros((0, 4))
                )
                matched = has & _near(np.concatenate([ua, ub], 1), ends, np.sqrt(2.0))
                pa_uv, pb_uv = (pf[f"{fr.id}/{c}/uv"][()] for c in (a, b))
                kept = matched & _near(ua, pa_uv, 1.0) & _near(ub, pb_uv, 1.0)
                for key, v in zip(n, (len(ua), has.sum(), matched.sum(), kept.sum())):
                    n[key] += int(v)
    return n


def true_matches_in_ours(manifest: Path, truth: Path, out: Path) -> dict:
    """Our own matches that are true (the rendered depth at one end, carried by the true rig
    `truth` into the other image, lands within 1.5 px), spatial, temporal and across time,
    followed through triangulate: the epipolar gate, a track without two keypoints of one
    image, both ends among the pseudo points. {kind: (true, gated, in a track, kept)}."""
    import h5py

    from sfm_pseudo.cache import calibration_path, matches_path, pseudo_depth_path
    from sfm_pseudo.calibration.file import load_calibration
    from sfm_pseudo.tracks import (
        CROSS,
        SPATIAL,
        TEMPORAL,
        connected_tracks,
        load_graph,
        rotate_cameras,
    )
    from sfm_pseudo.triangulate import gate_matches

    m, mt = load_manifest(manifest, check_images=False), load_manifest(truth, check_images=False)
    with h5py.File(matches_path(out, m.scene)) as mf:
        g = load_graph(mf, m)
    cam = lambda i, mm: mm.cameras[m.ring[g.camera[i]]]  # noqa: E731
    true_pose = np.array(
        [mt.frames[g.frame[i]].world_from_camera(cam(i, mt)) for i in range(g.n_images)]
    )
    a, b = g.edges.T
    depth = np.zeros(len(a))
    for i in range(g.n_images):
        gt = np.load(m.frames[g.frame[i]].depth[m.ring[g.camera[i]]])
        sel = g.image[a] == i
        r, c = (
            np.clip(np.round(g.uv[a[sel], k]).astype(int), 0, gt.shape[1 - k] - 1) for k in (1, 0)
        )
        depth[sel] = gt[r, c]
    ia, ib = g.image[a], g.image[b]
    rays = np.einsum("nij,nj->ni", np.linalg.inv(g.K[ia]), np.c_[g.uv[a], np.ones(len(a))])
    world = np.einsum("nij,nj->ni", true_pose[ia, :3, :3], rays * depth[:, None])
    world += true_pose[ia, :3, 3]
    b_from_world = np.linalg.inv(true_pose[ib])
    X = np.einsum("nij,nj->ni", b_from_world[:, :3, :3], world) + b_from_world[:, :3, 3]
    x = np.einsum("nij,nj->ni", g.K[ib], X)
    with np.errstate(invalid="ignore", divide="ignore"):
        true = (depth > 0) & (np.linalg.norm(x[:, :2] / x[:, 2:] - g.uv[b], axis=1) < 1.5)
    rotations, _ = load_calibration(calibration_path(out, m.scene), m)
    poses = rotate_cameras(g.world_from_cam, g.camera, rotations)
    keep, _ = gate_matches(g, m, poses, TriangulateConfig(), np.inf)
    tracked = keep & (connected_tracks(g, keep)[a] >= 0)
    kept_node = np.zeros(len(g.uv), bool)
    with h5py.File(pseudo_depth_path(out, m.scene)) as pf:
        for i in range(g.n_images):
            nodes = np.flatnonzero(g.image == i)
            uv = pf[f"{m.frames[g.frame[i]].id}/{m.ring[g.camera[i]]}/uv"][()]
            kept_node[nodes] = _near(g.raw_uv[nodes], uv, 0.01)
    kept = tracked & kept_node[a] & kept_node[b]
    return {
        name: tuple(int((true & (g.kind == kind) & s).sum()) for s in (True, keep, tracked, kept))
        for kind, name in ((SPATIAL, "spatial"), (TEMPORAL, "temporal"), (CROSS, "across time"))
    }


def ours(
    manifest: Path,
    out: Path,
    *,
    motion: bool = True,
    cap: float | None = None,
    features: str = "opencv",
    calibrate: bool = True,
) -> dict:
    """Our default (motion=False: the rig's points only, without motion stereo; cap: another
    motion_max_rel_sigma; features: the SIFT backend; calibrate=False: --no-calibrate), scored
    as COLMAP is: observations (a pseudo point of an image), 3D points (a track) and the
    observations' median abs rel against the rendered depth at their pixel. Matches and
    calibration already in `out` for the same config are reused."""
    import h5py

    from sfm_pseudo.cache import pseudo_depth_path

    t0 = time.perf_counter()
    extract_matches(manifest, out, ExtractConfig(sift=SiftConfig(backend=features), motion=motion))
    tri = TriangulateConfig(motion_points=motion, calibrate=calibrate)
    triangulate(manifest, out, tri if cap is None else replace(tri, motion_max_rel_sigma=cap))
    seconds = time.perf_counter() - t0
    m = load_manifest(manifest, check_images=False)
    track, frame, camera, rel = [], [], [], []
    with h5py.File(pseudo_depth_path(out, m.scene), "r") as f:
        for t, fr in enumerate(m.frames):
            for k, c in enumerate(m.ring):
                g = f[f"{fr.id}/{c}"]
                gt = np.load(fr.depth[c])
                uv, z = g["uv"][()], g["depth"][()]
                r = np.clip(np.round(uv[:, 1]).astype(int), 0, gt.shape[0] - 1)
                col = np.clip(np.round(uv[:, 0]).astype(int), 0, gt.shape[1] - 1)
                truth = gt[r, col]
                rel.append(np.where(truth > 0, np.abs(z / np.where(truth > 0, truth, 1) - 1), -1))
                track.append(g["track"][()])
                frame.append(np.full(len(z), t))
                camera.append(np.full(len(z), k))
    track, frame, camera, rel = map(np.concatenate, (track, frame, camera, rel))
    order = np.argsort(track, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(track[order]) != 0])
    kind_of = np.array(
        [
            _kind(frame[order][a:b], camera[order][a:b])
            for a, b in zip(starts, np.r_[starts[1:], len(order)])
        ]
    )
    kinds = kind_of[np.searchsorted(track[order][starts], track)]
    scored = rel >= 0
    return {
        "observations": len(track),
        "points": len(starts),
        **_by_kind([rel[scored]], [kinds[scored]]),
        "seconds": seconds,
    }


def _cell(r: dict) -> str:
    return f"{r['points']:,}, {r['observations']:,} @ {r['median_abs_rel']:.4f}"


def row(label: str, a: dict, b: dict, ref: dict) -> str:
    """A table line: ours and COLMAP's (3D points, observations @ error), and the ratios."""
    return (
        f"| {label} | {_cell(a)} | {_cell(b)} | {a['observations'] / b['observations']:.2f} | "
        f"{a['median_abs_rel'] / b['median_abs_rel']:.2f} | "
        f"{a['observations'] / ref['observations']:.2f}, "
        f"{a['median_abs_rel'] / ref['median_abs_rel']:.2f} |"
    )


def kinds_row(label: str, r: dict) -> str:
    """Observations @ median abs rel per KINDS."""
    return f"| {label} | " + " | ".join(f"{n:,} @ {e:.4f}" for n, e in r["kinds"].values()) + " |"


HEADERS = {
    "lines": [
        "| draw | ours: 3D points, observations @ median abs rel | COLMAP rig BA: 3D "
        "points, observations @ median abs rel | observations ours / COLMAP | error ours / "
        "COLMAP | ours / clean: observations, error |",
        "|---|---|---|---|---|---|",
    ],
    "sweep": [
        "| seed | --features | motion_max_rel_sigma | ours: 3D points, observations @ median "
        "abs rel | observations ours / COLMAP | error ours / COLMAP |",
        "|---|---|---|---|---|---|",
    ],
    "funnel": [
        "| seed | COLMAP's same-time neighbour pairs | ours: a keypoint at both | our match "
        "| among our pseudo points |",
        "|---|---|---|---|---|",
    ],
    "truths": [
        "| seed, matches | true | pass the epipolar gate | in a track | among our pseudo points |",
        "|---|---|---|---|---|",
    ],
    "rotations": [
        "| draw, method | absolute error, max, mean deg | gauge-free, max, mean | the "
        "common error: roll, pitch, yaw deg |",
        "|---|---|---|---|",
    ],
    "kinds": [
        "| draw, method | " + " | ".join(f"{k}: observations @ error" for k in KINDS) + " |",
        "|---|---|---|---|",
    ],
    "common": [
        "| the clean rig turned by 0.3 deg about | --no-calibrate: observations @ median abs "
        "rel | error / clean | default | error / clean | the default's absolute rotation "
        "error, max deg |",
        "|---|---|---|---|---|---|",
    ],
}


def _args():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--street", type=int, default=5, help="world seed (bench_calibration's 5)")
    ap.add_argument(
        "--caps",
        type=float,
        nargs="*",
        default=[0.01, 0.03, 0.035, 0.05],
        help="other motion_max_rel_sigma values to triangulate the default's matches with",
    )
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE", help=MARKDOWN_HELP)
    ap.add_argument(
        "--readme", type=Path, default=None, help="fill this document's generated summary block"
    )
    return ap.parse_args()


def main() -> None:
    args = _args()
    title = "Scene calibration against COLMAP's rig BA"
    headline = []  # (seed, ours default, COLMAP)
    tables = {k: list(v) for k, v in HEADERS.items()}
    with tee_markdown(args.markdown, title), tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        clean = make_synthetic(tmp / "clean", frames=4, seed=args.street, rig=SURROUND)
        refs = {motion: ours(clean, tmp / f"clean_{motion}", motion=motion) for motion in (1, 0)}
        for motion, ref in refs.items():
            print(f"clean rig, ours{'' if motion else ' (rig only)'}: {_cell(ref)}", flush=True)
        for seed in args.seeds:
            headline.append(_seed_rows(tmp, seed, args, clean, refs, tables))
        _common_rows(tmp, clean, refs[1], tables["common"])
        _print_tables(tables, refs[1], caps=bool(args.caps))
        print("\n" + summary(headline))
    if args.readme:
        replace_block(args.readme, "benchmarks/bench_colmap_rig.py", summary(headline))


def _seed_rows(tmp: Path, seed: int, args, clean: Path, refs: dict, tables: dict) -> tuple:
    """Every table's rows of one miscalibrated draw; (seed, ours default, COLMAP)."""
    scene = miscalibrated_ring(tmp / f"m{seed}", seed=seed, street=args.street)
    b = colmap_rig_ba(scene, tmp / f"m{seed}_colmap")
    print(f"  seed {seed}: COLMAP {_cell(b)} ({b['seconds']:.0f} s)", flush=True)
    for motion, features, name in VARIANTS:
        a = ours(
            scene, tmp / f"m{seed}_out{motion}{features}", motion=bool(motion), features=features
        )
        print(f"  seed {seed}: ours, {name} {_cell(a)} ({a['seconds']:.0f} s)", flush=True)
        tables["lines"].append(row(f"0.3 deg, seed {seed}, ours {name}", a, b, refs[motion]))
        if name == "default":
            headline = (seed, a, b)
        tables["kinds"].append(kinds_row(f"seed {seed}, ours {name}", a))
    tables["kinds"].append(kinds_row(f"seed {seed}, COLMAP", b))
    default = tmp / f"m{seed}_out1opencv"
    e = rotation_errors(scene, default)
    tables["rotations"].append(
        rotation_row(
            f"seed {seed}, ours default", e["abs_err_deg"], e["free_err_deg"], e["common_err_deg"]
        )
    )
    colmap = colmap_rotations(tmp / f"m{seed}_colmap" / "sparse", scene)
    tables["rotations"].append(
        rotation_row(f"seed {seed}, COLMAP", *rotation_error_parts(true_rotations(scene), colmap))
    )
    for kind, (n_true, *after) in true_matches_in_ours(scene, clean, default).items():
        tables["truths"].append(
            f"| {seed}, {kind} | {n_true:,} | "
            + " | ".join(f"{v:,} ({v / max(n_true, 1):.2f})" for v in after)
            + " |"
        )
    n = colmap_pairs_in_ours(tmp / f"m{seed}_colmap" / "sparse", scene, default)
    tables["funnel"].append(
        f"| {seed} | {n['pairs']:,} | "
        + " | ".join(
            f"{n[k]:,} ({n[k] / n['pairs']:.2f})" for k in ("keypoints", "matched", "kept")
        )
        + " |"
    )
    for features in ("opencv", "colmap"):
        for cap in args.caps:
            a = ours(scene, tmp / f"m{seed}_out1{features}", cap=cap, features=features)
            tables["sweep"].append(
                f"| {seed} | {features} | {cap:g} | {_cell(a)} | "
                f"{a['observations'] / b['observations']:.2f} | "
                f"{a['median_abs_rel'] / b['median_abs_rel']:.2f} |"
            )
    return headline


def _common_rows(tmp: Path, clean: Path, ref: dict, common: list) -> None:
    """What a common error of the whole rig costs, the clean rig turned about each axis."""
    for axis, name in enumerate(AXES):
        manifest = turned(clean, axis, 0.3)
        given = ours(manifest, tmp / f"turned_{name}_given", calibrate=False)
        shutil.copytree(  # the same matches
            tmp / f"turned_{name}_given",
            tmp / f"turned_{name}",
            ignore=shutil.ignore_patterns("pseudo_depth.h5"),
        )
        fixed = ours(manifest, tmp / f"turned_{name}")
        e = rotation_errors(manifest, tmp / f"turned_{name}")
        common.append(
            f"| {name} | {given['observations']:,} @ {given['median_abs_rel']:.5f} | "
            f"{given['median_abs_rel'] / ref['median_abs_rel']:.2f} | "
            f"{fixed['observations']:,} @ {fixed['median_abs_rel']:.5f} | "
            f"{fixed['median_abs_rel'] / ref['median_abs_rel']:.2f} | "
            f"{max(e['abs_err_deg']):.4f} |"
        )
        print(  # progress, not a table row (the table follows)
            f"  the clean rig turned 0.3 deg ({name}): --no-calibrate {_cell(given)}, "
            f"default {_cell(fixed)}",
            flush=True,
        )


def _print_tables(tables: dict, ref: dict, *, caps: bool) -> None:
    print("\n" + "\n".join(tables["lines"]))
    print("\nThe rotations against the truth (gauge-free: after the best common rotation of")
    print("the rig; COLMAP's reference camera, the first, is held at its stated, here exact,")
    print("calibration):\n")
    print("\n".join(tables["rotations"]))
    print(
        "\nWhat a common error costs the depth (the clean rig: "
        f"{ref['observations']:,} @ {ref['median_abs_rel']:.5f}):\n"
    )
    print("\n".join(tables["common"]))
    print("\nBy what sees a point (rig: two cameras at one time; cross-time: two cameras at")
    print("different times only; one camera: over frames, motion stereo):\n")
    print("\n".join(tables["kinds"]))
    print("\nCOLMAP's rig pairs through our stages (keypoints: detection; match: the ratio")
    print("test, mutual, in the guided band; pseudo points: the gates and track rules):\n")
    print("\n".join(tables["funnel"]))
    print("\nOur own true matches (the rendered depth through the true rig, < 1.5 px) through")
    print("triangulate (temporal, across time: bounded by motion_max_rel_sigma where no two")
    print("cameras see the point at one frame):\n")
    print("\n".join(tables["truths"]))
    if caps:
        print("\nThe motion stereo bound (default 0.02) against COLMAP, on the same matches:\n")
        print("\n".join(tables["sweep"]))


def summary(headline: list[tuple[int, dict, dict]]) -> str:
    """docs/pipeline.md's table: ours (default) against COLMAP's rig BA per draw, and the target of
    issue 30 (at least COLMAP's points at no higher median error), counted in 3D points and in
    observations (COLMAP's tracks are longer: it sees each point in more images)."""
    lines = [
        "`.venv/bin/python benchmarks/bench_colmap_rig.py --readme docs/pipeline.md` (the rendered "
        "4-frame ring, 0.3 deg miscalibration, dense ground truth; COLMAP: pycolmap's "
        "`triangulate_points` with the known frame poses and `ba_refine_sensor_from_rig`):",
        "",
        "| draw | ours (default): 3D points, observations @ median abs rel | COLMAP rig BA | "
        "3D points ours / COLMAP | observations ours / COLMAP | error ours / COLMAP |",
        "|---|---|---|---|---|---|",
    ]
    for seed, a, b in headline:
        lines.append(
            f"| seed {seed} | {_cell(a)} | {_cell(b)} | {a['points'] / b['points']:.2f} | "
            f"{a['observations'] / b['observations']:.2f} | "
            f"{a['median_abs_rel'] / b['median_abs_rel']:.2f} |"
        )
    lower = [a["median_abs_rel"] <= b["median_abs_rel"] for _, a, b in headline]
    lines.append("")
    for what, name in (("points", "3D points"), ("observations", "observations")):
        met = sum(ok and a[what] >= b[what] for ok, (_, a, b) in zip(lower, headline))
        lines.append(
            f"- at least COLMAP's {name} at no higher median error: {met} of {len(headline)} draws"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
