"""PandaSet adapter on the shared real frames (sequence 002, frames 00-09)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import shared_folder
from sfm_pseudo.adapters.pandaset import RING, convert_pandaset
from sfm_pseudo.errors import InputError
from sfm_pseudo.lidar import lidar_depth_image, load_points
from sfm_pseudo.manifest import load_manifest

pytestmark = pytest.mark.realdata
pytest.importorskip(
    "pandas", reason="PandaSet's LiDAR is a pandas pickle: pip install 'sfm-pseudo[pandaset]'"
)


@pytest.fixture(scope="module")
def pandaset():
    return shared_folder("pandaset_002_head")


@pytest.fixture(scope="module")
def converted(pandaset, tmp_path_factory):
    out = tmp_path_factory.mktemp("pandaset")
    (path,) = convert_pandaset(pandaset, out)
    return load_manifest(path), out


def _pose(p: dict) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    h = p["heading"]
    T[:3, :3] = Rotation.from_quat([h["x"], h["y"], h["z"], h["w"]]).as_matrix()
    T[:3, 3] = [p["position"][k] for k in "xyz"]
    return T


def test_ring_frames_and_intrinsics(converted, pandaset):
    m, _ = converted
    assert m.ring == tuple(RING) and m.ring_closed and len(m.pairs()) == 6
    assert [f.id for f in m.frames] == [f"{i:02d}" for i in range(10)]
    for name in RING:
        intr = json.loads((pandaset / "camera" / name / "intrinsics.json").read_text())
        K = m.cameras[name].K
        assert (K[0, 0], K[1, 1], K[0, 2], K[1, 2]) == (
            intr["fx"],
            intr["fy"],
            intr["cx"],
            intr["cy"],
        )
        assert (m.cameras[name].width, m.cameras[name].height) == (1920, 1080)
        assert all(f.images[name].is_file() for f in m.frames)


def test_each_camera_keeps_its_own_pose_and_the_rig_agrees(converted, pandaset):
    m, _ = converted
    for name in RING:
        poses = json.loads((pandaset / "camera" / name / "poses.json").read_text())
        for i, f in enumerate(m.frames):
            np.testing.assert_allclose(f.world_from_cam[name], _pose(poses[i]), atol=1e-12)
            # The static calibration through the LiDAR's pose lands within 2 cm of the
            # camera's own pose: the car stands (1-7 mm a frame).
            via_rig = f.world_from_rig @ m.cameras[name].rig_from_cam
            assert np.linalg.norm(via_rig[:3, 3] - f.world_from_cam[name][:3, 3]) < 0.02


def test_lidar_is_world_points_that_land_in_every_camera(converted, pandaset):
    import pandas as pd

    m, _ = converted
    f = m.frames[3]
    pts = load_points(f.lidar.path, f.lidar.format)
    df = pd.read_pickle(pandaset / "lidar" / "03.pkl.gz")
    # float32 of the world points
    np.testing.assert_allclose(pts, df[["x", "y", "z"]].to_numpy(), atol=1e-5)
    np.testing.assert_array_equal(f.lidar.world_from_lidar, np.eye(4))
    for name in RING:
        depth = lidar_depth_image(f, m.cameras[name])
        hit = depth > 0
        assert hit.mean() > 0.01, name  # thousands of returns per camera
        assert 1.0 < np.median(depth[hit]) < 60.0


def test_a_second_convert_replaces_only_its_own_files(converted, pandaset):
    m, out = converted
    convert_pandaset(pandaset, out)  # its own files: replaced
    mine = out / "lidar" / m.scene / "05.npy"
    mine.write_bytes(b"a user's file")
    with pytest.raises(InputError, match="05.npy"):
        convert_pandaset(pandaset, out)
    assert mine.read_bytes() == b"a user's file"
    convert_pandaset(pandaset, out, overwrite=True)
    assert np.load(mine).shape[1] == 3


def test_a_folder_that_is_not_pandaset_is_refused(tmp_path):
    with pytest.raises(InputError, match="neither a PandaSet sequence"):
        convert_pandaset(tmp_path, tmp_path / "out")
