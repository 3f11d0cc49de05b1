"""Scene calibration against COLMAP's rig bundle adjustment, on the rendered 4-frame ring of
bench_calibration (issue 30's target: at least COLMAP's points at no higher median error).

Per draw of a 0.3-degree miscalibration (6-camera ring, 4 frames, 640x384, image noise and
gains): our default (extract-matches + triangulate, which calibrates), and what a user would
run instead: COLMAP through pycolmap with the known frame poses and the stated rig
(`apply_rig_config`), its own SIFT and exhaustive matching, `triangulate_points` with
`ba_refine_sensor_from_rig`. Both are scored against the rendered depth: every COLMAP
observation's z in its camera against the ground truth at its keypoint, every pseudo point of
ours the same way. The clean rig (our default on the true calibration) is the reference. Ours
runs twice: the default (with motion stereo points) and the rig's points only (--no-motion).

    .venv/bin/python benchmarks/bench_colmap_rig.py [--seeds 1 2 3] [--markdown FILE]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from common import MARKDOWN_HELP, tee_markdown  # noqa: E402
from sfm_pseudo.config import ExtractConfig, TriangulateConfig  # noqa: E402
from sfm_pseudo.extract_matches import extract_matches  # noqa: E402
from sfm_pseudo.manifest import load_manifest  # noqa: E402
from sfm_pseudo.synthetic import SURROUND, Miscalibration, make_synthetic  # noqa: E402
from sfm_pseudo.triangulate import triangulate  # noqa: E402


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


def ours(manifest: Path, out: Path, *, motion: bool = True, cap: float | None = None) -> dict:
    """Our default (motion=False: the rig's points only, without motion stereo; cap: another
    motion_max_rel_sigma), scored as COLMAP is: observations (a pseudo point of an image), 3D
    points (a track) and the observations' median abs rel against the rendered depth at their
    pixel. Matches and calibration already in `out` for the same config are reused."""
    import h5py

    from sfm_pseudo.cache import pseudo_depth_path

    t0 = time.perf_counter()
    extract_matches(manifest, out, ExtractConfig(motion=motion))
    tri = TriangulateConfig(motion_points=motion)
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--street", type=int, default=5, help="world seed (bench_calibration's 5)")
    ap.add_argument(
        "--caps",
        type=float,
        nargs="*",
        default=[0.01, 0.03, 0.05],
        help="other motion_max_rel_sigma values to triangulate the default's matches with",
    )
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE", help=MARKDOWN_HELP)
    args = ap.parse_args()
    title = "Scene calibration against COLMAP's rig BA"
    with tee_markdown(args.markdown, title), tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        clean = make_synthetic(tmp / "clean", frames=4, seed=args.street, rig=SURROUND)
        refs = {motion: ours(clean, tmp / f"clean_{motion}", motion=motion) for motion in (1, 0)}
        for motion, ref in refs.items():
            print(f"clean rig, ours{'' if motion else ' (rig only)'}: {_cell(ref)}", flush=True)
        lines = [
            "| draw | ours: 3D points, observations @ median abs rel | COLMAP rig BA: 3D "
            "points, observations @ median abs rel | observations ours / COLMAP | error ours / "
            "COLMAP | ours / clean: observations, error |",
            "|---|---|---|---|---|---|",
        ]
        sweep = [
            "| seed | motion_max_rel_sigma | ours: 3D points, observations @ median abs rel | "
            "observations ours / COLMAP | error ours / COLMAP |",
            "|---|---|---|---|---|",
        ]
        kinds = [
            "| draw, method | " + " | ".join(f"{k}: observations @ error" for k in KINDS) + " |",
            "|---|---|---|---|",
        ]
        for seed in args.seeds:
            mc = Miscalibration(rotation_deg=0.3, seed=seed, noise=2.0, gain=0.2)
            scene = make_synthetic(
                tmp / f"m{seed}", frames=4, seed=args.street, rig=SURROUND, miscalib=mc
            )
            b = colmap_rig_ba(scene, tmp / f"m{seed}_colmap")
            print(f"  seed {seed}: COLMAP {_cell(b)} ({b['seconds']:.0f} s)", flush=True)
            for motion, name in ((1, "default"), (0, "rig only (--no-motion)")):
                a = ours(scene, tmp / f"m{seed}_out{motion}", motion=bool(motion))
                print(f"  seed {seed}: ours, {name} {_cell(a)} ({a['seconds']:.0f} s)", flush=True)
                lines.append(row(f"0.3 deg, seed {seed}, ours {name}", a, b, refs[motion]))
                kinds.append(kinds_row(f"seed {seed}, ours {name}", a))
            kinds.append(kinds_row(f"seed {seed}, COLMAP", b))
            for cap in args.caps:
                a = ours(scene, tmp / f"m{seed}_out1", cap=cap)
                sweep.append(
                    f"| {seed} | {cap:g} | {_cell(a)} | {a['observations'] / b['observations']:.2f}"
                    f" | {a['median_abs_rel'] / b['median_abs_rel']:.2f} |"
                )
        print("\n" + "\n".join(lines))
        print("\nBy what sees a point (rig: two cameras at one time; cross-time: two cameras at")
        print("different times only; one camera: over frames, motion stereo):\n")
        print("\n".join(kinds))
        if args.caps:
            print("\nThe motion stereo bound (default 0.02) against COLMAP, on the same matches:\n")
            print("\n".join(sweep))


if __name__ == "__main__":
    main()
