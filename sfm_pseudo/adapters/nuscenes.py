"""nuScenes to sfm-pseudo manifests, reading the official JSON tables with the standard library.

SRC is the dataset root: it holds samples/, sweeps/ and the table folder (v1.0-mini,
v1.0-trainval, ...) with scene, sample, sample_data, calibrated_sensor, ego_pose, sensor and
log JSON files. nuscenes-devkit is not used (it pins numpy<2 and pulls a second OpenCV).

Per keyframe sample: the six cameras in ring order, calibrated_sensor (sensor-to-ego,
quaternion w, x, y, z) as T_rig_from_cam, and the ego pose of each camera's own sample_data
composed into T_world_from_cam (the cameras fire at different times: at 10 m/s, 40 ms is
0.4 m). LIDAR_TOP with its own ego pose gives `lidar` (nuscenes-bin) and T_world_from_rig.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..manifest_doc import manifest_dict
from .common import guarded, image_root_for, pose_matrix, positive_int, write_manifests

RING = [
    "CAM_FRONT",
    "CAM_FRONT_LEFT",
    "CAM_BACK_LEFT",
    "CAM_BACK",
    "CAM_BACK_RIGHT",
    "CAM_FRONT_RIGHT",
]
LIDAR = "LIDAR_TOP"
TABLES = ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", "log")


def convert_nuscenes(
    src: Path,
    out: Path,
    *,
    version: str = "v1.0-trainval",
    scenes: list[str] | None = None,
    split: str | None = None,
    root_var: str | None = None,
    min_translation: float = 0.0,
    notes: list[str] | None = None,
    overwrite: bool = False,
) -> list[Path]:
    """Write OUT/<scene name>.json for every scene (or the named ones), all or nothing; returns
    the paths. `notes` (when given) receives what a user should know: cameras left out of the
    ring, image files that are absent.

    Real trimmed exports (Lyft's nuScenes-format tables) list first/last/prev/next samples that
    are not in sample.json: a scene's frames are the samples present, in time order.

    min_translation: drop a keyframe whose ego position moved less than this many metres since
    the last kept one (static frames teach a depth network nothing, as the seed paper notes).
    overwrite: replace manifests that this tool did not write or that were edited since.
    """
    if split is not None:
        raise InputError(
            src,
            "split",
            "nuScenes splits live in the devkit's code, not in the tables: name the scenes instead",
        )
    src, out = Path(src), Path(out)
    t = guarded(src / version, _Tables, src / version)
    wanted = t.scene.values() if not scenes else [_by_name(t, n, src / version) for n in scenes]
    found: list[str] = []
    docs = [
        guarded(
            t.folder,
            _scene_manifest,
            t,
            scene,
            src,
            out,
            root_var=root_var,
            min_translation=min_translation,
            notes=found,
        )
        for scene in wanted
    ]
    paths, absent = write_manifests(out, docs, src / version / "scene.json", overwrite=overwrite)
    if notes is not None:
        notes += found + absent
    return paths


class _Tables:
    """The JSON tables, indexed by token."""

    def __init__(self, folder: Path):
        self.folder = folder
        for name in TABLES:
            path = folder / f"{name}.json"
            try:
                rows = json.loads(path.read_text())
            except FileNotFoundError:
                raise InputError(
                    path,
                    "",
                    "nuScenes table not found (is SRC the dataset root and "
                    "--version the table folder?)",
                ) from None
            except json.JSONDecodeError as exc:
                raise InputError(path, "", f"invalid JSON ({exc})") from None
            if not isinstance(rows, list):
                raise InputError(
                    path, "", f"expected a list of records, found a JSON {type(rows).__name__}"
                )
            bad = next(
                (i for i, r in enumerate(rows) if not isinstance(r, dict) or "token" not in r), None
            )
            if bad is not None:
                raise InputError(path, f"[{bad}].token", "missing: every record needs a token")
            setattr(self, name, {r["token"]: r for r in rows})
        self.channel = {tok: s["channel"] for tok, s in self.sensor.items()}
        self.by_sample: dict[str, list[dict]] = {}
        for sd in self.sample_data.values():
            if sd.get("is_key_frame"):
                self.by_sample.setdefault(sd["sample_token"], []).append(sd)

    def channel_of(self, sd: dict) -> str:
        return self.channel[self.calibrated_sensor[sd["calibrated_sensor_token"]]["sensor_token"]]

    def modality_of(self, sd: dict) -> str:
        return self.sensor[
            self.calibrated_sensor[sd["calibrated_sensor_token"]]["sensor_token"]
        ].get("modality", "")


def _by_name(t: _Tables, name: str, folder: Path) -> dict:
    for s in t.scene.values():
        if s["name"] == name:
            return s
    raise InputError(folder / "scene.json", "name", f"no scene named '{name}'")


def _pose(row: dict) -> np.ndarray:
    w, x, y, z = row["rotation"]
    return pose_matrix(w, x, y, z, row["translation"])


def _scene_manifest(
    t: _Tables, scene: dict, src: Path, out: Path, *, root_var, min_translation, notes: list[str]
) -> dict:
    cameras: dict[str, dict] = {}
    frames, last = [], None
    samples = sorted(
        (s for s in t.sample.values() if s.get("scene_token") == scene["token"]),
        key=lambda s: float(s["timestamp"]),
    )
    if not samples:
        raise InputError(
            t.folder / "sample.json", "scene_token", f"no sample of scene '{scene['name']}'"
        )
    others: set[str] = set()
    for sample in samples:
        frame = _frame(t, sample, cameras, others)
        pos = frame["T_world_from_rig"][:3, 3] if "T_world_from_rig" in frame else None
        if last is None or pos is None or np.linalg.norm(pos - last) >= min_translation:
            frames.append(frame)
            last = pos if pos is not None else last
    notes += [
        f"{scene['name']}: camera {c} is not one of the six ring cameras: left out"
        for c in sorted(others)
    ]
    ring = [c for c in RING if c in cameras]
    return manifest_dict(
        dataset="nuscenes",
        scene=scene["name"],
        cameras=cameras,
        ring=ring,
        frames=frames,
        ring_closed=len(ring) == len(RING),
        image_root=image_root_for(src, out, dataset_root=src, root_var=root_var),
    )


def _frame(t: _Tables, sample: dict, cameras: dict, others: set[str]) -> dict:
    images, world_from_cam, lidar, world_from_rig = {}, {}, None, None
    for sd in t.by_sample.get(sample["token"], []):
        channel = t.channel_of(sd)
        calib = t.calibrated_sensor[sd["calibrated_sensor_token"]]
        ego = _pose(t.ego_pose[sd["ego_pose_token"]])
        if channel in RING:
            table = t.folder / "sample_data.json"
            cam = {
                "width": positive_int(sd.get("width"), table, f"token={sd['token']}.width"),
                "height": positive_int(sd.get("height"), table, f"token={sd['token']}.height"),
                "K": np.asarray(calib["camera_intrinsic"], dtype=np.float64),
                "distortion": None,
                "T_rig_from_cam": _pose(calib),
            }
            if channel in cameras and not _same_camera(cameras[channel], cam):
                raise InputError(
                    sd["filename"],
                    "calibrated_sensor",
                    f"{channel} calibration changes within the scene",
                )
            cameras.setdefault(channel, cam)
            images[channel] = sd["filename"]
            world_from_cam[channel] = ego @ cam["T_rig_from_cam"]
        elif t.modality_of(sd) == "camera":
            others.add(channel)
        elif channel == LIDAR:
            lidar = {
                "path": sd["filename"],
                "format": "nuscenes-bin",
                "T_world_from_lidar": ego @ _pose(calib),
                "T_rig_from_lidar": _pose(calib),
            }
            world_from_rig = ego
    frame = {
        "id": sample["token"],
        "timestamp": sample["timestamp"] * 1e-6,
        "images": images,
        "T_world_from_cam": world_from_cam,
    }
    if lidar is not None:
        frame["lidar"] = lidar
        frame["T_world_from_rig"] = world_from_rig
    return frame


def _same_camera(a: dict, b: dict) -> bool:
    return (
        (a["width"], a["height"]) == (b["width"], b["height"])
        and np.allclose(a["K"], b["K"])
        and np.allclose(a["T_rig_from_cam"], b["T_rig_from_cam"])
    )
