"""DDAD (TRI's DGP format) to sfm-pseudo manifests, with the standard library and numpy only.

SRC is one of:
- a DGP scene dataset JSON (e.g. scene_dataset_v1.0.json, listing scene JSON files per split),
- a folder that holds one,
- a single scene folder (holding scene_<hash>.json and calibration/).

DGP conventions: calibration extrinsics are T_vehicle_from_sensor (quaternion qw, qx, qy, qz +
translation); intrinsics fx, fy, cx, cy, skew; each datum's `pose` is T_world_from_sensor at
that datum's own time; LiDAR points are in the LiDAR frame. The rig frame of the manifest is
DGP's vehicle frame.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .. import safe_pickle
from ..errors import InputError
from ..images import mask_problem
from ..manifest_doc import manifest_dict
from .common import (
    at,
    guarded,
    image_root_for,
    pose_matrix,
    positive_int,
    ring_chain,
    write_manifests,
)

RING = ["CAMERA_01", "CAMERA_05", "CAMERA_07", "CAMERA_09", "CAMERA_08", "CAMERA_06"]
SPLITS = {"train": "0", "val": "1", "test": "2"}


def convert_ddad(
    src: Path,
    out: Path,
    *,
    split: str | None = None,
    masks: Path | None = None,
    root_var: str | None = None,
    notes: list[str] | None = None,
    overwrite: bool = False,
) -> list[Path]:
    """Write OUT/<scene>.json for every scene of SRC (of `split`, when given), all or nothing;
    returns the paths. `notes` (when given) receives the scenes whose image files are absent.
    overwrite: replace manifests that this tool did not write or that were edited since."""
    src, out = Path(src), Path(out)
    scene_files, dataset_root = _scene_files(src, split)
    docs = [
        guarded(
            f, _scene_manifest, f, out, dataset_root=dataset_root, masks=masks, root_var=root_var
        )
        for f in scene_files
    ]
    paths, absent = write_manifests(out, docs, src, overwrite=overwrite)
    if notes is not None:
        notes += absent
    return paths


def _read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(path, "", "file not found") from None
    except json.JSONDecodeError as exc:
        raise InputError(path, "", f"invalid JSON ({exc})") from None


def _scene_files(src: Path, split: str | None) -> tuple[list[Path], Path]:
    if src.is_dir():
        datasets = sorted(src.glob("scene_dataset*.json"))
        if not datasets:
            scenes = sorted(src.glob("scene_*.json"))
            if not scenes:
                raise InputError(
                    src,
                    "",
                    "neither a DGP dataset (scene_dataset*.json) nor a scene folder "
                    "(scene_<hash>.json)",
                )
            return scenes[-1:], src.parent
        src = datasets[0]
    doc = _read_json(src)
    splits = doc.get("scene_splits")
    if not isinstance(splits, dict):
        raise InputError(src, "scene_splits", "missing: not a DGP scene dataset JSON")
    keys = [SPLITS[split]] if split else sorted(splits)
    files: list[Path] = []
    for key in keys:
        if key not in splits:
            raise InputError(src, f"scene_splits.{key}", f"no '{split}' split in this dataset")
        for name in splits[key].get("filenames", []):
            path = (src.parent / name).resolve()
            if path not in files:
                files.append(path)
    return files, src.parent.resolve()


def _scene_manifest(
    scene_file: Path, out: Path, *, dataset_root: Path, masks: Path | None, root_var: str | None
) -> dict:
    scene_dir = scene_file.parent
    scene = _read_json(scene_file)
    if not isinstance(scene, dict):
        raise InputError(scene_file, "", "not a DGP scene (expected a JSON object)")
    data = {d["key"]: d for d in scene.get("data", [])}
    samples = scene.get("samples", [])
    if not samples:
        raise InputError(scene_file, "samples", "no samples")
    calib_path = (
        scene_dir
        / "calibration"
        / f"{at(samples[0], 'calibration_key', scene_file, 'samples[0]')}.json"
    )
    calib = _read_json(calib_path)
    names = at(calib, "names", calib_path)
    extr = {
        n: _pose(e, calib_path, f"extrinsics[{k}]")
        for k, (n, e) in enumerate(zip(names, at(calib, "extrinsics", calib_path)))
    }
    intr = dict(zip(names, at(calib, "intrinsics", calib_path)))
    frames, sizes = [], {}
    for i, sample in enumerate(samples):
        if sample.get("calibration_key") != samples[0]["calibration_key"]:
            raise InputError(
                scene_file, f"samples[{i}].calibration_key", "calibration changes within a scene"
            )
        frames.append(_frame(sample, data, extr, sizes, scene_file, i))
    frames.sort(key=lambda f: f["id"])
    cams = sorted(sizes)
    ring, closed = ring_chain(RING, set(cams))
    cameras = {}
    masks = _mask_folder(masks, scene_dir)
    for name in cams:
        if name not in intr or name not in extr:
            raise InputError(calib_path, "names", f"no calibration for camera {name}")
        c = intr[name]
        fx, fy, cx, cy = (
            at(c, k, calib_path, f"intrinsics[{name}]") for k in ("fx", "fy", "cx", "cy")
        )
        cameras[name] = {
            "width": sizes[name][0],
            "height": sizes[name][1],
            "K": [[fx, c.get("skew", 0.0), cx], [0.0, fy, cy], [0.0, 0.0, 1.0]],
            "distortion": _distortion(c),
            "T_rig_from_cam": extr[name],
        }
        mask = _mask_for(masks, name, tuple(sizes[name]))
        if mask is not None:
            cameras[name]["mask"] = Path(os.path.relpath(mask, scene_dir)).as_posix()
    return manifest_dict(
        dataset="ddad",
        scene=scene_dir.name,
        cameras=cameras,
        ring=ring,
        frames=frames,
        ring_closed=closed,
        image_root=image_root_for(scene_dir, out, dataset_root=dataset_root, root_var=root_var),
    )


def _pose(p: dict, file: Path, where: str) -> np.ndarray:
    r, t = at(p, "rotation", file, where), at(p, "translation", file, where)
    q = [at(r, k, file, f"{where}.rotation") for k in ("qw", "qx", "qy", "qz")]
    try:
        return pose_matrix(*q, [at(t, k, file, f"{where}.translation") for k in ("x", "y", "z")])
    except ValueError as exc:
        raise InputError(file, where, str(exc)) from None


def _frame(sample: dict, data: dict, extr: dict, sizes: dict, scene_file: Path, i: int) -> dict:
    images, world_from_cam, lidar = {}, {}, None
    for key in sample["datum_keys"]:
        if key not in data:
            raise InputError(scene_file, f"samples[{i}].datum_keys", f"unknown datum '{key}'")
        d, where = data[key], f"data[key={key}]"
        name = at(d, "id.name", scene_file, where)
        datum = at(d, "datum", scene_file, where)
        if "image" in datum:
            img, where = datum["image"], f"{where}.datum.image"
            images[name] = at(img, "filename", scene_file, where)
            world_from_cam[name] = _pose(
                at(img, "pose", scene_file, where), scene_file, f"{where}.pose"
            )
            sizes.setdefault(
                name,
                tuple(
                    positive_int(at(img, k, scene_file, where), scene_file, f"{where}.{k}")
                    for k in ("width", "height")
                ),
            )
        elif "point_cloud" in datum:
            pc, where = datum["point_cloud"], f"{where}.datum.point_cloud"
            lidar = {
                "path": at(pc, "filename", scene_file, where),
                "format": "dgp-npz",
                "T_world_from_lidar": _pose(
                    at(pc, "pose", scene_file, where), scene_file, f"{where}.pose"
                ),
                "T_rig_from_lidar": extr.get(name, np.eye(4)),
            }
    if not images:
        raise InputError(scene_file, f"samples[{i}]", "no camera datum")
    ref = images["CAMERA_01"] if "CAMERA_01" in images else images[sorted(images)[0]]
    fid = Path(ref).stem  # the image timestamp, 100 ns units: stable across runs
    frame = {
        "id": fid,
        "timestamp": int(fid) * 1e-7 if fid.isdigit() else None,
        "images": images,
        "T_world_from_cam": world_from_cam,
    }
    if lidar is not None:
        frame["lidar"] = lidar
        frame["T_world_from_rig"] = lidar["T_world_from_lidar"] @ np.linalg.inv(
            lidar["T_rig_from_lidar"]
        )
    return frame


def _distortion(c: dict):
    """COLMAP's OPENCV (k1, k2, p1, p2) when the calibration gives any coefficient, FULL_OPENCV
    (k4 = k5 = k6 = 0) when it has a k3; else pinhole."""
    coeffs = [float(c.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2", "k3")]
    if not any(coeffs):
        return None
    if coeffs[4] == 0:
        return {"model": "OPENCV", "coeffs": coeffs[:4]}
    return {"model": "FULL_OPENCV", "coeffs": coeffs + [0.0, 0.0, 0.0]}


# VFDepth's {DDAD scene index: mask set}, beside the set folders 0/, 1/, ...
MASK_SETS = "mask_idx_dict.pkl"


def _mask_folder(masks: Path | None, scene_dir: Path) -> Path | None:
    """The folder of this scene's masks: `masks` itself, or, where it holds VFDepth's
    mask_idx_dict.pkl, the set that the dict gives the scene (DDAD's folders are named by the
    scene index, 000000-000199)."""
    if masks is None or not (Path(masks) / MASK_SETS).is_file():
        return masks
    index = Path(masks) / MASK_SETS
    sets = _read_mask_sets(index)
    if not scene_dir.name.isdigit():
        raise InputError(
            index,
            "",
            f"scene folder '{scene_dir.name}' is not a DDAD scene index (000000-000199), so "
            "its mask set is unknown: pass one set's folder instead, e.g. --masks "
            f"{Path(masks) / '0'}",
        )
    if int(scene_dir.name) not in sets:
        raise InputError(index, str(int(scene_dir.name)), "no mask set for this scene")
    folder = Path(masks) / str(sets[int(scene_dir.name)])
    if not folder.is_dir():
        raise InputError(
            index,
            str(int(scene_dir.name)),
            f"names mask set {sets[int(scene_dir.name)]}, but {folder} is not a folder",
        )
    return folder


def _read_mask_sets(path: Path) -> dict[int, int]:
    """The pickled {scene index: set} dict, read without running code: plain containers only."""
    sets = safe_pickle.load(path, what="a plain dict of integers")
    if not isinstance(sets, dict) or not all(
        isinstance(k, int) and isinstance(v, int) for k, v in sets.items()
    ):
        raise InputError(path, "", "expected a dict {scene index (int): mask set (int)}")
    return sets


def _mask_for(masks: Path | None, camera: str, size: tuple[int, int]) -> Path | None:
    """The camera's mask in `masks` (None without a folder), checked as the manifest will be:
    exactly one of the names below, an 8-bit 0/255 image of the camera's size. InputError naming
    the folder or the file when it is missing, ambiguous or not such a mask."""
    if masks is None:
        return None
    # Ours / DDAD's CAMERA_01.png, vidar's 01.png, VFDepth's CAMERA_01_mask.png.
    names = (f"{camera}.png", f"{camera.split('_')[-1]}.png", f"{camera}_mask.png")
    found = [Path(masks) / n for n in names if (Path(masks) / n).is_file()]
    if not found:
        raise InputError(masks, camera, f"no mask for this camera (one of {', '.join(names)})")
    if len(found) > 1:
        raise InputError(
            masks, camera, f"two masks for this camera ({', '.join(p.name for p in found)})"
        )
    problem = mask_problem(found[0], size)
    if problem:
        raise InputError(found[0], "", problem)
    return found[0].resolve()
    # Ours / DDAD's CAMERA_01.png, vidar's 01.png, VFDepth's CAMERA_01_mask.png.
    for name in (f"{camera}.png", f"{camera.split('_')[-1]}.png", f"{camera}_mask.png"):
        if (Path(masks) / name).is_file():
            return (Path(masks) / name).resolve()
    return None
