"""nuScenes adapter on a tiny table set written by the test: every matrix checked."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from cli import main
from sfm_pseudo.adapters.nuscenes import RING, convert_nuscenes
from sfm_pseudo.errors import InputError
from sfm_pseudo.manifest import load_manifest

W, H = 64, 36


def _quat_wxyz(R):
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return [w, x, y, z]


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@pytest.fixture()
def tiny(tmp_path):
    """Three keyframes, six cameras firing 8 ms apart while the ego drives 10 m/s."""
    root = tmp_path / "nusc"
    tables = {
        k: []
        for k in (
            "scene",
            "sample",
            "sample_data",
            "calibrated_sensor",
            "ego_pose",
            "sensor",
            "log",
        )
    }
    truth = {"rig_from_cam": {}, "world_from_cam": {}, "world_from_rig": [], "K": {}}
    tables["log"].append(
        {"token": "log0", "logfile": "l", "vehicle": "v", "date_captured": "d", "location": "x"}
    )
    channels = RING + ["LIDAR_TOP"]
    for k, ch in enumerate(channels):
        tables["sensor"].append(
            {
                "token": f"sen{k}",
                "channel": ch,
                "modality": "lidar" if ch == "LIDAR_TOP" else "camera",
            }
        )
        R = Rotation.from_euler("zyx", [60 * k, 1 + k, -90 + 0.5 * k], degrees=True).as_matrix()
        t = [1.0 + 0.1 * k, 0.2 * k - 0.5, 1.5 + 0.01 * k]
        K = (
            [[500.0 + k, 0.0, 32.0], [0.0, 501.0 + k, 18.0], [0.0, 0.0, 1.0]]
            if ch != "LIDAR_TOP"
            else []
        )
        tables["calibrated_sensor"].append(
            {
                "token": f"cal{k}",
                "sensor_token": f"sen{k}",
                "translation": t,
                "rotation": _quat_wxyz(R),
                "camera_intrinsic": K,
            }
        )
        truth["rig_from_cam"][ch] = _T(R, t)
        truth["K"][ch] = np.array(K)
    for s in range(3):
        tok = f"smp{s}"
        tables["sample"].append(
            {
                "token": tok,
                "timestamp": 1_000_000 * s + 1_500_000,
                "scene_token": "scn0",
                "prev": f"smp{s - 1}" if s else "",
                "next": f"smp{s + 1}" if s < 2 else "",
            }
        )
        for k, ch in enumerate(channels):
            time = 0.5 * s + 0.008 * k  # each sensor's own capture time
            yaw = 0.05 * time
            ego = _T(Rotation.from_euler("z", yaw).as_matrix(), [10.0 * time, 2.0, 0.3])
            ep = f"ep{s}_{k}"
            tables["ego_pose"].append(
                {
                    "token": ep,
                    "translation": ego[:3, 3].tolist(),
                    "rotation": _quat_wxyz(ego[:3, :3]),
                    "timestamp": int(time * 1e6),
                }
            )
            name = f"samples/{ch}/s{s}.{'bin' if ch == 'LIDAR_TOP' else 'jpg'}"
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            if ch == "LIDAR_TOP":
                np.zeros((10, 5), np.float32).tofile(root / name)
                truth["world_from_rig"].append(ego)
                truth.setdefault("world_from_lidar", []).append(ego @ truth["rig_from_cam"][ch])
            else:
                cv2.imwrite(str(root / name), np.full((H, W, 3), 40 * k, np.uint8))
                truth["world_from_cam"][(s, ch)] = ego @ truth["rig_from_cam"][ch]
            tables["sample_data"].append(
                {
                    "token": f"sd{s}_{k}",
                    "sample_token": tok,
                    "ego_pose_token": ep,
                    "calibrated_sensor_token": f"cal{k}",
                    "filename": name,
                    "fileformat": name.rsplit(".", 1)[1],
                    "width": 0 if ch == "LIDAR_TOP" else W,
                    "height": 0 if ch == "LIDAR_TOP" else H,
                    "timestamp": int(time * 1e6),
                    "is_key_frame": True,
                    "prev": "",
                    "next": "",
                }
            )
    tables["scene"].append(
        {
            "token": "scn0",
            "name": "scene-0001",
            "log_token": "log0",
            "nbr_samples": 3,
            "first_sample_token": "smp0",
            "last_sample_token": "smp2",
            "description": "",
        }
    )
    (root / "v1.0-mini").mkdir(parents=True)
    for name, rows in tables.items():
        (root / "v1.0-mini" / f"{name}.json").write_text(json.dumps(rows))
    return root, truth


def test_every_matrix_is_what_the_tables_say(tiny, tmp_path):
    root, truth = tiny
    [path] = convert_nuscenes(root, tmp_path / "out", version="v1.0-mini")
    m = load_manifest(path)
    assert m.ring == tuple(RING) and m.ring_closed and len(m.frames) == 3
    for ch in RING:
        np.testing.assert_allclose(m.cameras[ch].K, truth["K"][ch], atol=1e-12)
        np.testing.assert_allclose(m.cameras[ch].rig_from_cam, truth["rig_from_cam"][ch], atol=1e-9)
        assert (m.cameras[ch].width, m.cameras[ch].height) == (W, H)
    for s, fr in enumerate(m.frames):
        assert fr.id == f"smp{s}" and fr.timestamp == pytest.approx(1.5 + s)
        for ch in RING:
            np.testing.assert_allclose(
                fr.world_from_cam[ch], truth["world_from_cam"][(s, ch)], atol=1e-9
            )
        np.testing.assert_allclose(fr.world_from_rig, truth["world_from_rig"][s], atol=1e-9)
        np.testing.assert_allclose(
            fr.lidar.world_from_lidar, truth["world_from_lidar"][s], atol=1e-9
        )
        assert fr.lidar.format == "nuscenes-bin" and fr.lidar.path.is_file()
    # The cameras fire 8 ms apart: per-camera world poses differ from rig pose x calibration.
    fr = m.frames[1]
    static = fr.world_from_rig @ m.cameras["CAM_BACK"].rig_from_cam
    assert np.linalg.norm(fr.world_from_cam["CAM_BACK"][:3, 3] - static[:3, 3]) > 0.2


def test_static_frames_are_dropped(tiny, tmp_path):
    root, _ = tiny
    [path] = convert_nuscenes(root, tmp_path / "out", version="v1.0-mini", min_translation=6.0)
    # 5 m steps: every other kept
    assert [f.id for f in load_manifest(path).frames] == ["smp0", "smp2"]


def test_cli_and_errors(tiny, tmp_path):
    root, _ = tiny
    res = CliRunner().invoke(
        main,
        [
            "convert",
            "nuscenes",
            str(root),
            str(tmp_path / "o"),
            "--version",
            "v1.0-mini",
            "--scenes",
            "scene-0001",
        ],
    )
    assert res.exit_code == 0, res.output
    assert (tmp_path / "o" / "scene-0001.json").is_file()
    res = CliRunner().invoke(
        main, ["convert", "nuscenes", str(root), str(tmp_path / "o"), "--version", "v9"]
    )
    assert res.exit_code == 2 and "table not found" in res.output
    with pytest.raises(InputError, match="no scene named"):
        convert_nuscenes(root, tmp_path / "o", version="v1.0-mini", scenes=["scene-9999"])


def test_a_scene_name_that_is_not_a_folder_name_is_refused(tiny, tmp_path):
    root, _ = tiny
    tables = root / "v1.0-mini" / "scene.json"
    rows = json.loads(tables.read_text())
    rows[0]["name"] = "../outside"
    tables.write_text(json.dumps(rows))
    with pytest.raises(InputError, match="plain folder name"):
        convert_nuscenes(root, tmp_path / "out", version="v1.0-mini")
    assert not (tmp_path / "outside.json").exists()


def test_convert_writes_all_or_nothing(tiny, tmp_path):
    root, _ = tiny
    rows = json.loads((root / "v1.0-mini" / "scene.json").read_text())
    # no sample of it in the tables
    rows.append({**rows[0], "token": "scn_missing", "name": "scene-0002"})
    (root / "v1.0-mini" / "scene.json").write_text(json.dumps(rows))
    out = tmp_path / "out"
    res = CliRunner().invoke(
        main, ["convert", "nuscenes", str(root), str(out), "--version", "v1.0-mini"]
    )
    assert res.exit_code == 2 and "no sample of scene 'scene-0002'" in res.output
    assert not out.exists() or not list(out.iterdir())  # not even the good scene-0001
    res = CliRunner().invoke(
        main,
        [
            "convert",
            "nuscenes",
            str(root),
            str(out),
            "--version",
            "v1.0-mini",
            "--scenes",
            "scene-0001",
            "--root-var",
            "1BAD",
        ],
    )
    assert (
        res.exit_code == 2 and "--root-var" in res.output and not (out / "scene-0001.json").exists()
    )


def test_real_trimmed_lyft_tables(tmp_path):
    """mmdetection3d's Lyft L5 sample: samples listed that are not in the tables, seven cameras,
    three LiDARs, no image files. One manifest with the six ring cameras and LIDAR_TOP, and
    notes."""
    from conftest import realdata_root

    src = realdata_root() / "lyft_tables_mmdet3d"
    if not src.is_dir():
        pytest.skip(
            f"Lyft tables not found at {src} (set SFM_PSEUDO_REALDATA to the folder holding them)"
        )
    res = CliRunner().invoke(
        main, ["convert", "nuscenes", str(src), str(tmp_path), "--version", "v1.01-train"]
    )
    assert res.exit_code == 0, res.output
    assert "CAM_FRONT_ZOOMED is not one of the six ring cameras" in res.output
    assert "6 of 6 image files are absent" in res.output
    (path,) = tmp_path.glob("*.json")
    m = load_manifest(path, check_images=False)
    assert m.scene == "host-a101-lidar0-1240710366399037786-1240710391298976894"
    assert set(m.ring) == set(RING) and m.ring_closed and len(m.frames) == 1
    assert (m.cameras["CAM_FRONT"].width, m.cameras["CAM_FRONT"].height) == (1920, 1080)
    fr = m.frames[0]
    # LIDAR_TOP, not the two side LiDARs
    assert fr.lidar is not None and fr.lidar.format == "nuscenes-bin"
    assert set(fr.world_from_cam) == set(RING)
    # The extrinsics are a rig: every camera above the ground, about 1.5-2 m up.
    assert all(1.0 < m.cameras[c].rig_from_cam[2, 3] < 2.5 for c in RING)
