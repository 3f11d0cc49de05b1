"""Rig self-calibration: our solver (calibrate.solve) against pycolmap's bundle adjuster with
`refine_sensor_from_rig`, on the same correspondences of a rig built from geometry alone.

    .venv/bin/python benchmarks/bench_calibration_ba.py \
        [--markdown benchmarks/results/calibration_ba.md] 2>/dev/null
    (pycolmap logs to stderr)

Scene: the six-camera surround rig (sfm_pseudo/testing.py), 6000 street points, 0.3 px of
matching noise, 10% wrong matches; every camera but the first rotated by the given angle about
a random axis. Both start from the stated calibration and the same tracks (the connected
components of the matches; pycolmap's points triangulated from all views first). pycolmap:
rig_from_world constant (the metric world poses), sensor_from_rig refined (rotation and
translation: it has no rotation-only mode), points refined, intrinsics constant, Cauchy loss
1 px; and the same with sensor_from_rig's translation held (pyceres SubsetManifold on the
adjuster's own problem). Printed: the rotation error after the best common rotation (the gauge a
scene cannot fix), how far the solver moved the camera centres (the metric baseline), and the time.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from common import machine, write_markdown
from sfm_pseudo.calibrate import solve
from sfm_pseudo.config import CalibrateConfig
from sfm_pseudo.testing import aligned_errors_deg, rig_scene
from sfm_pseudo.tracks import connected_tracks, triangulate_tracks


def pycolmap_calibrate(g, m, *, hold_translation: bool = False) -> tuple[dict, float]:
    """Refined T_rig_from_cam per camera from pycolmap's bundle adjustment, and seconds.

    hold_translation: the bundle adjuster's own ceres problem (pyceres), with each
    sensor_from_rig block (quaternion x y z w, translation: one 7-vector block) given a
    SubsetManifold that holds its 3 translation parameters. pyceres cannot take a manifold
    written in Python (its trampoline's Plus throws), so the quaternion moves in its 4 ambient
    parameters and is normalised after the solve. COLMAP's translation is that of
    sensor_from_rig, t = -R c: held, a turn of R moves the camera centre c."""
    import pycolmap

    ring, stated = list(m.ring), {n: m.cameras[n].rig_from_cam for n in m.ring}
    sensor = lambda c: pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=c + 1)  # noqa: E731
    rec = _reconstruction(pycolmap, g, m, sensor, stated)
    seconds = _bundle_adjust(pycolmap, rec, hold_translation)
    out = {ring[0]: stated[ring[0]]}
    for c, n in enumerate(ring[1:], start=1):
        p = rec.rigs[1].non_ref_sensors[sensor(c)].params
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(p[:4] / np.linalg.norm(p[:4])).as_matrix()
        T[:3, 3] = p[4:]
        out[n] = stated[ring[0]] @ np.linalg.inv(T)
    return out, seconds


def _rigid(pycolmap, T: np.ndarray):
    return pycolmap.Rigid3d(
        pycolmap.Rotation3d(np.ascontiguousarray(T[:3, :3])), np.ascontiguousarray(T[:3, 3])
    )


def _reconstruction(pycolmap, g, m, sensor, stated: dict):
    """The scene as a pycolmap Reconstruction: a PINHOLE camera per ring camera, the stated rig
    (the first camera its reference), a frame per time with its images and their keypoints, and
    the tracks our triangulation keeps as 3D points."""
    ring = list(m.ring)
    rec = pycolmap.Reconstruction()
    for c, n in enumerate(ring):
        K = m.cameras[n].K
        rec.add_camera(
            pycolmap.Camera(
                model="PINHOLE",
                width=m.cameras[n].width,
                height=m.cameras[n].height,
                camera_id=c + 1,
                params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5],
            )
        )
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(sensor(0))
    for c, n in enumerate(ring[1:], start=1):
        rig.add_sensor(sensor(c), _rigid(pycolmap, np.linalg.inv(stated[n]) @ stated[ring[0]]))
    rec.add_rig(rig)
    nodes_of_image = [np.flatnonzero(g.image == i) for i in range(g.n_images)]
    for t in range(len(g.frame_ids)):
        world = np.linalg.inv(g.world_from_cam[g.image_index(t, 0)])
        fr = pycolmap.Frame(frame_id=t + 1, rig_id=1, rig_from_world=_rigid(pycolmap, world))
        images = [i for i in range(g.n_images) if g.frame[i] == t]
        for i in images:
            fr.add_data_id(pycolmap.data_t(sensor_id=sensor(int(g.camera[i])), id=i + 1))
        rec.add_frame(fr)
        for i in images:
            p2d = pycolmap.Point2DList(
                [pycolmap.Point2D(uv + 0.5) for uv in g.uv[nodes_of_image[i]]]
            )
            im = pycolmap.Image(
                name=f"{t}_{g.camera[i]}",
                points2D=p2d,
                camera_id=int(g.camera[i]) + 1,
                image_id=i + 1,
            )
            im.frame_id = t + 1
            rec.add_image(im)
    _add_points(pycolmap, rec, g, nodes_of_image)
    return rec


def _add_points(pycolmap, rec, g, nodes_of_image: list) -> None:
    track = connected_tracks(g, np.ones(len(g.edges), bool))
    pts = triangulate_tracks(g, track, g.world_from_cam)
    local = np.zeros(len(g.uv), np.int64)
    for nodes in nodes_of_image:
        local[nodes] = np.arange(len(nodes))
    ok = (pts.cameras >= 2) & (pts.angle >= 0.25)
    np.logical_and.at(ok, pts.track, pts.depth > 0)  # in front of every camera that sees it
    pid = {}
    for k in np.flatnonzero(ok[pts.track]):
        tr = int(pts.track[k])
        if tr not in pid:
            pid[tr] = rec.add_point3D(pts.X[tr], pycolmap.Track(), np.zeros(3, np.uint8))
        rec.add_observation(
            pid[tr], pycolmap.TrackElement(int(g.image[pts.node[k]]) + 1, int(local[pts.node[k]]))
        )


def _bundle_adjust(pycolmap, rec, hold_translation: bool) -> float:
    """sensor_from_rig refined by pycolmap's bundle adjustment (Cauchy, scale 1 px), the
    translations held through pyceres when asked; its seconds."""
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_rig_from_world = False
    opts.refine_sensor_from_rig = True
    opts.refine_focal_length = opts.refine_principal_point = opts.refine_extra_params = False
    opts.print_summary = False
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    opts.ceres.loss_function_scale = 1.0
    t0 = time.perf_counter()
    if not hold_translation:
        pycolmap.bundle_adjustment(rec, opts)
        return time.perf_counter() - t0
    import pyceres

    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(opts, config, rec)
    # held, with the manifolds: the problem does not own them (a segfault)
    problem = adjuster.problem
    manifolds = [pyceres.SubsetManifold(7, [4, 5, 6]) for _ in rec.rigs[1].non_ref_sensors]
    for block, manifold in zip(rec.rigs[1].non_ref_sensors.values(), manifolds):
        problem.set_manifold(block.params, manifold)
    adjuster.solve()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--markdown", type=Path, default=None, help="also write the table here")
    args = ap.parse_args()
    print(f"machine: {machine()}; geometric surround rig, 6 cameras")
    lines = [
        "| frames | error deg | solver | rot. err max deg | mean | centre moved cm | seconds |",
        "|---|---|---|---|---|---|---|",
    ]
    rng = np.random.default_rng(0)
    for frames in (4, 1):
        for magnitude in (0.3, 1.0):
            axes = rng.standard_normal((6, 3))
            errors = axes / np.linalg.norm(axes, axis=1, keepdims=True) * magnitude
            errors[0] = 0
            g, m, truth = rig_scene(errors, frames=frames, seed=int(10 * magnitude) + frames)
            t0 = time.perf_counter()
            doc = solve(g, m, CalibrateConfig())
            ours = (
                time.perf_counter() - t0,
                {n: np.array(c["T_rig_from_cam"]) for n, c in doc["cameras"].items()},
            )
            theirs_T, theirs_s = pycolmap_calibrate(g, m)
            held_T, held_s = pycolmap_calibrate(g, m, hold_translation=True)
            for name, (seconds, refined) in (
                ("ours (rotations, SfM)", ours),
                ("pycolmap BA", (theirs_s, theirs_T)),
                ("pycolmap BA, t held", (held_s, held_T)),
            ):
                err = aligned_errors_deg(refined, truth["T_rig_from_cam"])
                moved = max(
                    np.linalg.norm(refined[n][:3, 3] - m.cameras[n].rig_from_cam[:3, 3])
                    for n in m.ring
                )
                lines.append(
                    f"| {frames} | {magnitude:.1f} | {name} | {err.max():.4f} | {err.mean():.4f} | "
                    f"{100 * moved:.2f} | {seconds:.2f} |"
                )
                print(lines[-1], flush=True)
    if args.markdown:
        write_markdown(
            args.markdown,
            "Rig calibration: our solver against pycolmap's bundle adjuster",
            "\n".join(lines),
        )


if __name__ == "__main__":
    main()
