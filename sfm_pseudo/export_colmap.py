"""Stage `export-colmap`: the scene's refined rig, frames, images and pseudo-depth points as a
COLMAP model (cameras, rigs, frames, images, points3D .bin), for COLMAP's GUI or any tool that
reads COLMAP models.

COLMAP's rig frame is its reference sensor: the first ring camera. Each camera's
sensor_from_rig is cam_c_from_cam_ref of the (refined) calibration and each frame's
rig_from_world the reference camera's world pose. Points are the tracks of pseudo_depth.h5
(one 3D point per track id, from its first observation's depth); keypoints are shifted by
+0.5 px into COLMAP's pixel convention here, at the boundary (docs/formats.md).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import h5py
import numpy as np

from .atomic import TMP_TAG, write_json
from .cache import (
    PSEUDO_DEPTH_FORMAT,
    check_pseudo_depth,
    open_cache,
    pseudo_depth_path,
    read_pseudo_depth,
)
from .calibration.file import used_rotations
from .camera_models import NOT_IN_COLMAP, Lens, opencv_coefficients
from .errors import InputError
from .geometry import relative_pose
from .manifest import Manifest, load_manifest

MARKER = ".sfm-pseudo-export.json"  # in every model folder this stage writes: the files it wrote
MARKER_FORMAT = "sfm-pseudo/colmap-export@1"


def colmap_path(out_dir: Path, scene: str) -> Path:
    return Path(out_dir) / scene / "colmap"


def check_export(manifest_path: Path, out_dir: Path) -> Manifest:
    """Everything export_colmap reads and replaces, checked before anything is written:
    InputError (CacheError) for a pseudo_depth.h5 or calibration.json that is not this scene's
    current one, or a model folder this stage did not write (a user's database.db, sparse/)."""
    m = load_manifest(manifest_path, check_images=False)
    for name in m.ring:  # a lens COLMAP cannot hold, a skewed K: refused here, by field
        try:
            colmap_params(m.cameras[name].lens, f"cameras.{name}")
        except ValueError as exc:
            field, _, why = str(exc).partition(": ")
            raise InputError(m.file, field, why) from None
    with open_cache(pseudo_depth_path(out_dir, m.scene), PSEUDO_DEPTH_FORMAT, manifest=m) as f:
        check_pseudo_depth(f, m)
    used_rotations(out_dir, m)
    _check_target(colmap_path(out_dir, m.scene))
    return m


def _check_target(path: Path) -> None:
    if path.exists() and not _ours(path):
        raise InputError(
            path,
            "",
            f"exists and was not written by export-colmap (no {MARKER}, or files it did "
            "not write): move it away or export to another --out",
        )


def _ours(folder: Path) -> bool:
    """A model folder this stage wrote: its marker lists every entry in it."""
    try:
        doc = json.loads((folder / MARKER).read_text())
        listed = set(doc["files"]) if doc.get("format") == MARKER_FORMAT else None
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False
    return listed is not None and {p.name for p in folder.iterdir()} <= listed | {MARKER}


def export_colmap(manifest_path: Path, out_dir: Path) -> tuple[str, Path, dict]:
    """Write OUT/<scene>/colmap/ (atomically: the folder appears complete or not at all; an
    older one is replaced only when this stage wrote it). Every input is checked before the
    model is written; check_export checks them without writing (the CLI: every scene first)."""
    import pycolmap

    m = load_manifest(manifest_path, check_images=False)
    _check_target(colmap_path(out_dir, m.scene))  # the cache's points are checked as they are read
    rotations = used_rotations(out_dir, m)
    rig_from_cam = {}
    for c, name in enumerate(m.ring):
        T = m.cameras[name].rig_from_cam.copy()
        T[:3, :3] = T[:3, :3] @ rotations[c]
        rig_from_cam[name] = T
    rec = pycolmap.Reconstruction()
    ids = {name: c + 1 for c, name in enumerate(m.ring)}
    for name, cid in ids.items():
        cam = m.cameras[name]
        model, params = colmap_params(cam.lens, f"cameras.{name}")
        rec.add_camera(
            pycolmap.Camera(
                model=model, width=cam.width, height=cam.height, camera_id=cid, params=params
            )
        )
    ref = m.ring[0]
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(_sensor(pycolmap, ids[ref]))
    for name in m.ring[1:]:
        rig.add_sensor(
            _sensor(pycolmap, ids[name]),
            _rigid(pycolmap, relative_pose(rig_from_cam[ref], rig_from_cam[name])),
        )
    rec.add_rig(rig)
    stats = {"frames": 0, "images": 0, "points": 0, "observations": 0}
    src = pseudo_depth_path(out_dir, m.scene)
    with open_cache(src, PSEUDO_DEPTH_FORMAT, manifest=m) as f:
        _add_frames(pycolmap, rec, m, f, ids, rig_from_cam, stats)
    path = colmap_path(out_dir, m.scene)
    _install(rec, path)
    return "done", path, stats


def _install(rec, path: Path) -> None:
    """Write the model beside `path`, with its marker, and swap it into place by renames."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".colmap{TMP_TAG}", suffix=".tmp", dir=path.parent))
    old = None
    try:
        rec.write(str(tmp))
        write_json(
            tmp / MARKER, {"format": MARKER_FORMAT, "files": sorted(p.name for p in tmp.iterdir())}
        )
        # ours (check_export): the old model goes only once the new one is complete
        if path.exists():
            old = Path(
                tempfile.mkdtemp(prefix=f".colmap-old{TMP_TAG}", suffix=".tmp", dir=path.parent)
            )
            os.replace(path, old / "colmap")
        tmp.rename(path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def _sensor(pycolmap, camera_id: int):
    return pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=camera_id)


def _rigid(pycolmap, T: np.ndarray):
    return pycolmap.Rigid3d(
        pycolmap.Rotation3d(np.ascontiguousarray(T[:3, :3])), np.ascontiguousarray(T[:3, 3])
    )


def _world_from_cam(m: Manifest, frame, name: str, rig_from_cam: dict) -> np.ndarray:
    """The refined camera's world pose; without world poses the frame's rig is the world."""
    world_from_rig = frame.world_from_rig if frame.world_from_rig is not None else np.eye(4)
    return world_from_rig @ rig_from_cam[name]


def _add_frames(
    pycolmap, rec, m: Manifest, f: h5py.File, ids: dict, rig_from_cam: dict, stats: dict
) -> None:
    point_of_track: dict[int, int] = {}
    image_id = 0
    for t, frame in enumerate(m.frames):
        names = [n for n in m.ring if n in frame.images and f"{frame.id}/{n}" in f]
        if not names:
            continue
        ref_pose = _world_from_cam(m, frame, m.ring[0], rig_from_cam)
        fr = pycolmap.Frame(
            frame_id=t + 1, rig_id=1, rig_from_world=_rigid(pycolmap, np.linalg.inv(ref_pose))
        )
        pending = []
        for name in names:
            image_id += 1
            cam = m.cameras[name]
            pts = read_pseudo_depth(f, frame.id, name, size=(cam.width, cam.height))
            fr.add_data_id(pycolmap.data_t(sensor_id=_sensor(pycolmap, ids[name]), id=image_id))
            points2D = pycolmap.Point2DList(
                [pycolmap.Point2D(np.asarray(uv, np.float64) + 0.5) for uv in pts["uv"]]
            )
            try:
                rel = frame.images[name].resolve().relative_to(m.image_root.resolve()).as_posix()
            except ValueError:
                rel = frame.images[name].name
            image = pycolmap.Image(
                name=rel, points2D=points2D, camera_id=ids[name], image_id=image_id
            )
            image.frame_id = t + 1
            pending.append(
                (image, pts, _world_from_cam(m, frame, name, rig_from_cam), m.cameras[name].lens)
            )
        rec.add_frame(fr)
        stats["frames"] += 1
        for image, pts, pose, lens in pending:
            rec.add_image(image)
            stats["images"] += 1
            track = pts.get("track", np.full(len(pts["uv"]), -1))
            # one point per track, observed in every image of it
            for k in np.flatnonzero(track >= 0):
                tid = int(track[k])
                if tid not in point_of_track:
                    point = lens.points_at_depth(pts["uv"][k], pts["depth"][k])[0]
                    xyz = pose[:3, :3] @ point + pose[:3, 3]
                    point_of_track[tid] = rec.add_point3D(
                        xyz, pycolmap.Track(), np.zeros(3, np.uint8)
                    )
                    stats["points"] += 1
                rec.add_observation(
                    point_of_track[tid], pycolmap.TrackElement(image.image_id, int(k))
                )
                stats["observations"] += 1


def colmap_params(lens: Lens, where: str = "camera") -> tuple[str, list[float]]:
    """COLMAP's model name and params of a lens: the same model, its principal point +0.5 px
    (COLMAP's pixel centres); SIMPLE_RADIAL and RADIAL, which have one focal length, become
    OPENCV where fx != fy. ValueError for a skewed K, which COLMAP's models cannot hold."""
    K = lens.K
    if lens.model in NOT_IN_COLMAP:
        raise ValueError(f"{where}.distortion: COLMAP has no {lens.model} camera model")
    if K[0, 1] != 0:
        raise ValueError(f"{where}.K: a skew of {K[0, 1]:g} px, which COLMAP's cameras do not have")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
    coeffs = [float(c) for c in lens.coeffs]
    if lens.model in ("SIMPLE_RADIAL", "RADIAL") and fx == fy:
        return lens.model, [fx, cx, cy, *coeffs]
    if lens.model in ("SIMPLE_RADIAL", "RADIAL"):
        return "OPENCV", [fx, fy, cx, cy, *opencv_coefficients(lens.model, lens.coeffs)[:4]]
    return lens.model, [fx, fy, cx, cy, *coeffs]
