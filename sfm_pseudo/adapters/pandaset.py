"""PandaSet (its native sequence layout) to sfm-pseudo manifests; pandas reads its LiDAR.

SRC is one sequence folder (holding camera/ and lidar/) or a folder of them. Per sequence:

- camera/<name>/NN.jpg, already undistorted (pinhole); intrinsics.json {fx, fy, cx, cy};
  poses.json per frame {"position", "heading" (w, x, y, z)}: that camera's own T_world_from_cam
  at its own capture time, OpenCV camera frame. Each camera's pose goes into the frame's
  T_world_from_cam, so the cameras' different firing times are in the geometry.
- lidar/poses.json: the LiDAR pose per frame, taken as T_world_from_rig (PandaSet has no
  static extrinsics). The static T_rig_from_cam of the manifest is the mean over the frames of
  T_rig_from_cam at each frame (for a car that stands still they are the same; a moving car
  spreads them by its motion between the LiDAR's and the camera's timestamps).
- lidar/NN.pkl.gz: a pandas DataFrame (x, y, z in the WORLD frame, motion compensated; d = 0
  for the 360-degree Pandar64, 1 for the forward PandarGT). Its points are written as
  OUT/lidar/<scene>/NN.npy (float32 (N, 3), both sensors) with an identity T_world_from_lidar.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .. import safe_pickle
from ..atomic import atomic_path
from ..errors import InputError
from ..manifest_doc import manifest_dict
from ..owned import check_replaceable, record
from .common import at, guarded, image_root_for, pose_matrix, write_manifests

RING = [
    "front_camera",
    "front_left_camera",
    "left_camera",
    "back_camera",
    "right_camera",
    "front_right_camera",
]


def convert_pandaset(
    src: Path,
    out: Path,
    *,
    root_var: str | None = None,
    notes: list[str] | None = None,
    overwrite: bool = False,
) -> list[Path]:
    """Write OUT/<sequence>.json (and OUT/lidar/<sequence>/NN.npy) for every sequence under SRC;
    returns the manifest paths. A file of OUT that this tool did not write is refused (InputError)
    before anything is written, unless `overwrite`."""
    src, out = Path(src).resolve(), Path(out)
    if not src.is_dir():
        raise InputError(src, "", "not a folder: give a PandaSet sequence or a folder of them")
    seqs = (
        [src]
        if (src / "camera").is_dir()
        else sorted(p for p in src.iterdir() if (p / "camera").is_dir())
    )
    if not seqs:
        raise InputError(
            src, "", "neither a PandaSet sequence (camera/, lidar/) nor a folder of sequences"
        )
    root = src if seqs != [src] else src.parent
    scenes = [guarded(s, _sequence, s, out, dataset_root=root, root_var=root_var) for s in seqs]
    clouds = {path: pkl for _, sweeps in scenes for path, pkl in sweeps.items()}
    check_replaceable(list(clouds), out, overwrite=overwrite)

    def write_clouds():  # once every manifest passes; each cloud is ours once it is written
        for path, pkl in clouds.items():
            _write_points(pkl, path)
            record([path], out)

    paths, absent = write_manifests(
        out, [doc for doc, _ in scenes], src, overwrite=overwrite, before=write_clouds
    )
    if notes is not None:
        notes += absent
    return paths


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, "", "file not found") from None
    except json.JSONDecodeError as exc:
        raise InputError(path, "", f"invalid JSON ({exc})") from None


def _poses(path: Path, n: int | None = None) -> list[np.ndarray]:
    doc = _read_json(path)
    if not isinstance(doc, list) or not doc or (n is not None and len(doc) < n):
        raise InputError(path, "", f"expected a list of {n or 'some'} poses")
    out = []
    for i, p in enumerate(doc):
        h, t = at(p, "heading", path, f"[{i}]"), at(p, "position", path, f"[{i}]")
        try:
            out.append(
                pose_matrix(
                    *(at(h, k, path, f"[{i}].heading") for k in "wxyz"),
                    [at(t, k, path, f"[{i}].position") for k in "xyz"],
                )
            )
        except ValueError as exc:
            raise InputError(path, f"[{i}]", str(exc)) from None
    return out


def _sequence(
    seq: Path, out: Path, *, dataset_root: Path, root_var: str | None
) -> tuple[dict, dict]:
    """(the manifest document, {OUT/lidar/<scene>/NN.npy: its source .pkl.gz})."""
    names = [n for n in RING if (seq / "camera" / n).is_dir()]
    if len(names) < 2:
        raise InputError(seq / "camera", "", f"fewer than two of the cameras {', '.join(RING)}")
    frame_ids = sorted(p.name[: -len(".pkl.gz")] for p in (seq / "lidar").glob("*.pkl.gz"))
    if not frame_ids:
        raise InputError(seq / "lidar", "", "no NN.pkl.gz sweeps")
    lidar_poses = _poses(seq / "lidar" / "poses.json", len(frame_ids))
    times = (
        _read_json(seq / "meta" / "timestamps.json")
        if (seq / "meta" / "timestamps.json").is_file()
        else None
    )
    scene = seq.name
    cameras, cam_poses = {}, {}
    for name in names:
        d = seq / "camera" / name
        cam_poses[name] = _poses(d / "poses.json", len(frame_ids))
        cameras[name] = _camera(
            d, name, frame_ids[0], lidar_poses, cam_poses[name][: len(frame_ids)]
        )
    image_root = image_root_for(seq, out, dataset_root=dataset_root, root_var=root_var)
    clouds, frames = {}, []
    for i, fid in enumerate(frame_ids):
        npy = out / "lidar" / scene / f"{fid}.npy"
        clouds[npy] = seq / "lidar" / f"{fid}.pkl.gz"
        frames.append(
            {
                "id": fid,
                "timestamp": float(times[i])
                if isinstance(times, list) and i < len(times)
                else None,
                "images": {n: f"camera/{n}/{fid}.jpg" for n in names},
                "T_world_from_rig": lidar_poses[i],
                "T_world_from_cam": {n: cam_poses[n][i] for n in names},
                "lidar": {
                    "path": Path(os.path.relpath(npy.resolve(), seq)).as_posix(),
                    "format": "npy",
                    "T_world_from_lidar": np.eye(4),
                },
            }
        )
    doc = manifest_dict(
        dataset="pandaset",
        scene=scene,
        cameras=cameras,
        ring=names,
        frames=frames,
        ring_closed=len(names) == len(RING),
        image_root=image_root,
    )
    return doc, clouds


def _camera(d: Path, name: str, first: str, lidar_poses: list, cam_poses: list) -> dict:
    intr = _read_json(d / "intrinsics.json")
    fx, fy, cx, cy = (
        _finite(at(intr, k, d / "intrinsics.json"), d, k) for k in ("fx", "fy", "cx", "cy")
    )
    img = _image_size(d / f"{first}.jpg")
    rig_from_cam = [np.linalg.inv(w_l) @ w_c for w_l, w_c in zip(lidar_poses, cam_poses)]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_matrix([p[:3, :3] for p in rig_from_cam]).mean().as_matrix()
    T[:3, 3] = np.mean([p[:3, 3] for p in rig_from_cam], axis=0)
    return {
        "width": img[0],
        "height": img[1],
        "K": [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]],
        "distortion": None,
        "T_rig_from_cam": T,
    }


def _finite(value, d: Path, key: str) -> float:
    """A number of intrinsics.json: InputError naming that file (not the manifest it makes)."""
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):
        x = math.nan
    if not math.isfinite(x):
        raise InputError(d / "intrinsics.json", key, f"must be a finite number, got {value!r}")
    return x


def _image_size(path: Path) -> tuple[int, int]:
    import cv2

    full = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)  # once a camera
    if full is None:
        raise InputError(path, "", "not a readable image (the camera's first frame gives its size)")
    return int(full.shape[1]), int(full.shape[0])


def _write_points(pkl: Path, npy: Path) -> None:
    try:
        import pandas as pd
    except ImportError:
        raise InputError(
            pkl, "", "reading PandaSet's LiDAR needs pandas: pip install 'sfm-pseudo[pandaset]'"
        ) from None
    # PandaSet ships pickles: read without running code, pandas' own classes only (safe_pickle)
    df = safe_pickle.load(pkl, safe_pickle.DATAFRAME_CLASSES, what="a PandaSet LiDAR DataFrame")
    try:
        if not isinstance(df, pd.DataFrame):
            raise TypeError(f"holds a {type(df).__name__}, not a DataFrame")
        pts = df[["x", "y", "z"]].to_numpy(np.float32)
    except Exception as exc:  # pandas raises many kinds for a frame without those columns
        raise InputError(
            pkl, "x, y, z", f"not a PandaSet LiDAR DataFrame ({type(exc).__name__}: {exc})"
        ) from None
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    npy.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(npy) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, pts)
