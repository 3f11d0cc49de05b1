"""Scene calibration against COLMAP's rig bundle adjustment, on the rendered 4-frame ring of
bench_calibration (issue 30's target: at least COLMAP's points at no higher median error).

Per draw of a 0.3-degree miscalibration (6-camera ring, 4 frames, 640x384, image noise and
gains): our default (extract-matches + triangulate, which calibrates), and what a user would
run instead: COLMAP through pycolmap with the known frame poses and the stated rig
(`apply_rig_config`), its own SIFT and exhaustive matching, `triangulate_points` with
`ba_refine_sensor_from_rig`. Both are scored against the rendered depth: every COLMAP
observation's z in its camera against the ground truth at its keypoint, every pseudo point of
ours the same way. The clean rig (our default on the true calibration) is the reference.

    .venv/bin/python benchmarks/bench_colmap_rig.py [--seeds 1 2 3] [--markdown FILE]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from common import MARKDOWN_HELP, tee_markdown  # noqa: E402
from sfm_pseudo.config import EvalConfig  # noqa: E402
from sfm_pseudo.evaluate_pseudo import evaluate_pseudo  # noqa: E402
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


def _score_colmap(rec, m, root: Path) -> dict:
    """Every observation's z in its camera against the rendered depth at its keypoint."""
    by_name = {
        fr.images[c].relative_to(root).as_posix(): (fr, c) for fr in m.frames for c in m.ring
    }
    depth_maps, rel, observations = {}, [], 0
    for image_id, image in rec.images.items():
        fr, c = by_name[image.name]
        gt = depth_maps.setdefault(image.name, np.load(fr.depth[c]))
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
        observations += len(ids)
    rel = np.concatenate(rel) if rel else np.zeros(0)
    return {
        "points": rec.num_points3D(),
        "observations": observations,
        "median_abs_rel": float(np.median(rel)) if rel.size else float("nan"),
    }


def ours(manifest: Path, out: Path) -> dict:
    """Our default, scored as COLMAP is: observations (a pseudo point of an image), 3D points
    (a track, or the pair of a two-view point) and the observations' median abs rel."""
    import h5py

    from sfm_pseudo.cache import pseudo_depth_path

    t0 = time.perf_counter()
    extract_matches(manifest, out)
    triangulate(manifest, out)
    seconds = time.perf_counter() - t0
    metrics = evaluate_pseudo(manifest, out, EvalConfig(pictures=False))[2]
    m = load_manifest(manifest, check_images=False)
    with h5py.File(pseudo_depth_path(out, m.scene), "r") as f:
        tracks = np.concatenate([f[f"{fr.id}/{c}/track"][()] for fr in m.frames for c in m.ring])
    points = len(np.unique(tracks[tracks >= 0])) + int((tracks < 0).sum()) // 2
    return {
        "observations": metrics["points"],
        "points": points,
        "median_abs_rel": metrics["median_abs_rel"],
        "seconds": seconds,
    }


def row(seed: int, a: dict, b: dict, ref: dict) -> str:
    """A table line: ours and COLMAP's (3D points, observations @ error), and the ratios."""
    return (
        f"| 0.3 deg, seed {seed} | {a['points']:,}, {a['observations']:,} @ "
        f"{a['median_abs_rel']:.4f} | {b['points']:,}, {b['observations']:,} @ "
        f"{b['median_abs_rel']:.4f} | {a['observations'] / b['observations']:.2f} | "
        f"{a['median_abs_rel'] / b['median_abs_rel']:.2f} | "
        f"{a['observations'] / ref['observations']:.2f}, "
        f"{a['median_abs_rel'] / ref['median_abs_rel']:.2f} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--street", type=int, default=5, help="world seed (bench_calibration's 5)")
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE", help=MARKDOWN_HELP)
    args = ap.parse_args()
    title = "Scene calibration against COLMAP's rig BA"
    with tee_markdown(args.markdown, title), tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        clean = make_synthetic(tmp / "clean", frames=4, seed=args.street, rig=SURROUND)
        ref = ours(clean, tmp / "clean_out")
        print(
            f"clean rig, ours: {ref['points']} points, {ref['observations']} observations @ "
            f"{ref['median_abs_rel']:.4f}",
            flush=True,
        )
        lines = [
            "| draw | ours: 3D points, observations @ median abs rel | COLMAP rig BA: 3D "
            "points, observations @ median abs rel | observations ours / COLMAP | error ours / "
            "COLMAP | ours / clean: observations, error |",
            "|---|---|---|---|---|---|",
        ]
        for seed in args.seeds:
            mc = Miscalibration(rotation_deg=0.3, seed=seed, noise=2.0, gain=0.2)
            scene = make_synthetic(
                tmp / f"m{seed}", frames=4, seed=args.street, rig=SURROUND, miscalib=mc
            )
            a = ours(scene, tmp / f"m{seed}_out")
            b = colmap_rig_ba(scene, tmp / f"m{seed}_colmap")
            print(
                f"  seed {seed}: ours {a['points']} points, {a['observations']} observations @ "
                f"{a['median_abs_rel']:.4f} ({a['seconds']:.0f} s); COLMAP {b['points']}, "
                f"{b['observations']} @ {b['median_abs_rel']:.4f} ({b['seconds']:.0f} s)",
                flush=True,
            )
            lines.append(row(seed, a, b, ref))
        print("\n" + "\n".join(lines))


if __name__ == "__main__":
    main()
