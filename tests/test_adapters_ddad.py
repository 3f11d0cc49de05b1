"""DDAD (DGP) adapter on the real sample: matrices, ring, LiDAR against the camviz GT depth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import REPO
from sfm_pseudo import geometry as geo
from sfm_pseudo.adapters.common import ring_chain
from sfm_pseudo.adapters.ddad import convert_ddad
from sfm_pseudo.lidar import cam_from_lidar, lidar_depth_image, load_points
from sfm_pseudo.manifest import load_manifest

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def converted(realdata, tmp_path_factory):
    out = tmp_path_factory.mktemp("ddad")
    paths = convert_ddad(realdata, out, masks=realdata / "extras" / "vidar_masks")
    return {p.stem: load_manifest(p) for p in paths}


def test_scenes_rings_and_frames(converted):
    s1, s2 = converted["scene_01"], converted["scene_02"]
    assert s2.ring == ("CAMERA_01", "CAMERA_05", "CAMERA_07", "CAMERA_09", "CAMERA_08", "CAMERA_06")
    assert s2.ring_closed and len(s2.pairs()) == 6
    assert s1.ring == ("CAMERA_06", "CAMERA_01", "CAMERA_05") and not s1.ring_closed
    assert s1.pairs() == [("CAMERA_06", "CAMERA_01"), ("CAMERA_01", "CAMERA_05")]
    assert [f.id for f in s2.frames] == [
        "15616458249936530",
        "15616458250936520",
        "15616458251936472",
    ]
    assert all(f.lidar is not None and len(f.world_from_cam) == 6 for f in s2.frames)


def test_matrices_match_the_calibration_summary(converted, realdata):
    """calib_summary.json was derived from the same upstream files independently of our code:
    every K, T_vehicle_from_cam, per-image T_world_from_cam and LiDAR pose must agree."""
    summary = json.loads((realdata / "calib_summary.json").read_text())
    for scene, m in converted.items():
        sensors = summary[scene]["sensors"]
        for name, cam in m.cameras.items():
            np.testing.assert_allclose(cam.K, sensors[name]["K"], atol=1e-9)
            np.testing.assert_allclose(
                cam.rig_from_cam, sensors[name]["T_vehicle_from_sensor"], atol=1e-9
            )
        for sample in summary[scene]["samples"]:
            frame = next(
                f
                for f in m.frames
                if str(f.images["CAMERA_01"]).endswith(sample["CAMERA_01"]["file"])
            )
            for name in m.cameras:
                np.testing.assert_allclose(
                    frame.world_from_cam[name], sample[name]["T_world_from_sensor"], atol=1e-9
                )
            np.testing.assert_allclose(
                frame.lidar.world_from_lidar, sample["LIDAR"]["T_world_from_sensor"], atol=1e-9
            )
            assert str(frame.lidar.path).endswith(sample["LIDAR"]["file"])


def test_lidar_lands_in_images_and_matches_camviz_gt(converted, realdata):
    m = converted["scene_02"]
    frame = next(f for f in m.frames if f.id == "15616458250936520")
    cam = m.cameras["CAMERA_01"]
    depth = lidar_depth_image(frame, cam)
    gt = np.load(realdata / "extras" / "camviz_ddad_eval.npz")["gt_depth"]
    both = (depth > 0) & (gt > 0)
    assert both.sum() > 5000
    assert np.mean(np.abs(depth[both] - gt[both]) <= 0.05) >= 0.99
    for f in m.frames:  # every camera of every frame sees LiDAR points inside its image
        for name, c in m.cameras.items():
            X = geo.transform_points(
                cam_from_lidar(f, c), load_points(f.lidar.path, f.lidar.format)
            )
            uv, z = geo.project(c.K, X[X[:, 2] > 0.1])
            inside = (
                (uv[:, 0] >= 0) & (uv[:, 0] < c.width) & (uv[:, 1] >= 0) & (uv[:, 1] < c.height)
            )
            assert inside.sum() > 1000, (f.id, name)


def test_shipped_sample_manifests_are_current(converted, realdata, tmp_path):
    """data_manifests/ddad_sample is a conversion of the sample: it must load and agree."""
    for name, fresh in converted.items():
        shipped = load_manifest(REPO / "data_manifests" / "ddad_sample" / f"{name}.json")
        assert shipped.ring == fresh.ring and [f.id for f in shipped.frames] == [
            f.id for f in fresh.frames
        ]
        for c in fresh.cameras:
            np.testing.assert_array_equal(shipped.cameras[c].K, fresh.cameras[c].K)
            np.testing.assert_array_equal(
                shipped.cameras[c].rig_from_cam, fresh.cameras[c].rig_from_cam
            )
        assert shipped.frames[0].images == fresh.frames[0].images


def test_ring_chain_rules():
    order = ["A", "B", "C", "D", "E", "F"]
    assert ring_chain(order, set(order)) == (order, True)
    assert ring_chain(order, {"A", "B", "F"}) == (["F", "A", "B"], False)
    assert ring_chain(order, {"B", "C", "E"}) == (["B", "C"], False)


def test_cli_convert_ddad_single_scene_folder(realdata, tmp_path):
    from click.testing import CliRunner

    from cli import main

    res = CliRunner().invoke(
        main,
        ["convert", "ddad", str(realdata / "scene_01"), str(tmp_path), "--root-var", "MY_DDAD"],
    )
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "scene_01.json").read_text())
    assert doc["image_root"].startswith("${MY_DDAD:-") and doc["ring_closed"] is False
    assert len(load_manifest(tmp_path / "scene_01.json").frames) == 3
    help_text = CliRunner().invoke(main, ["convert", "--help"]).output
    assert "scene_dataset_v1.0.json" in help_text and "samples/" in help_text


def test_vfdepth_mask_sets_are_picked_by_the_scene_index(realdata, tmp_path):
    """VFDepth's masks: set folders and mask_idx_dict.pkl. DDAD names scene folders by index;
    the sample's scene_02 is val scene 000150 (set 0)."""
    import pickle

    import cv2

    from conftest import shared_folder
    from sfm_pseudo.errors import InputError

    masks = shared_folder("ddad_masks_vfdepth")
    sets = pickle.loads((masks / "mask_idx_dict.pkl").read_bytes())
    scene = tmp_path / "000150"
    scene.symlink_to((realdata / "scene_02").resolve(), target_is_directory=True)
    (path,) = convert_ddad(scene, tmp_path / "out", masks=masks)
    m = load_manifest(path)
    for name in m.ring:
        assert m.cameras[name].mask == (masks / str(sets[150]) / f"{name}_mask.png").resolve()
        img = cv2.imread(str(m.cameras[name].mask), cv2.IMREAD_GRAYSCALE)
        assert img.shape == (m.cameras[name].height, m.cameras[name].width)
    # A folder not named by its index cannot pick a set: the error says what to pass instead.
    with pytest.raises(InputError, match="not a DDAD scene index.*--masks"):
        convert_ddad(realdata, tmp_path / "out2", masks=masks)
    # A pickle that would run code is not loaded.
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "mask_idx_dict.pkl").write_bytes(
        pickle.dumps({150: __import__("fractions").Fraction(1, 2)})
    )
    with pytest.raises(InputError, match="not a plain dict|fractions"):
        convert_ddad(scene, tmp_path / "out3", masks=bad)


def test_ddad_distortion_uses_colmaps_models():
    """DDAD's (k1, k2, p1, p2, k3): COLMAP's OPENCV has no k3, FULL_OPENCV has it (k4-k6 = 0)."""
    from sfm_pseudo.adapters.ddad import _distortion
    from sfm_pseudo.camera_models import MODELS

    assert _distortion({"fx": 1000.0, "k1": 0.0}) is None
    d = _distortion({"k1": -0.1, "p2": 1e-3})
    assert d == {"model": "OPENCV", "coeffs": [-0.1, 0.0, 0.0, 1e-3]}
    d = _distortion({"k1": -0.1, "k3": 0.02})
    assert d["model"] == "FULL_OPENCV" and len(d["coeffs"]) == len(MODELS["FULL_OPENCV"])
    assert d["coeffs"][4] == 0.02 and d["coeffs"][5:] == [0.0, 0.0, 0.0]
