"""One rig, one calibration (issue 52): scenes of one rig pooled into one fit, refused when their
rigs differ, and the rig's rotations applied where a scene cannot check its own."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from sfm_pseudo.calibrate import solve
from sfm_pseudo.calibration.evidence import positions
from sfm_pseudo.calibration.file import RIG_ROTATION_TOL_DEG, describe, difference
from sfm_pseudo.calibration.rig import check_one_rig, merge_graphs
from sfm_pseudo.config import CalibrateConfig
from sfm_pseudo.errors import InputError
from sfm_pseudo.geometry import rotation_matrices
from sfm_pseudo.testing import aligned_errors_deg, depth_errors, rig_scene


def _errors(magnitude: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    e = rng.normal(size=(6, 3))
    return magnitude * e / np.linalg.norm(e, axis=1, keepdims=True)


def _refined(doc: dict) -> dict[str, np.ndarray]:
    return {n: np.array(c["T_rig_from_cam"]) for n, c in doc["cameras"].items()}


@pytest.fixture(scope="module")
def one_rig():
    """Two scenes of one rig, off by 1 degree a camera: one frame (seed 1), four frames (seed 2)."""
    errors = _errors(1.0, 7)
    return rig_scene(errors, frames=1, seed=1), rig_scene(errors, frames=4, seed=2)


def test_merged_graph_keeps_each_scene_s_matches(one_rig):
    (gA, _, _), (gB, _, _) = one_rig
    g = merge_graphs([gA, gB])
    assert g.n_images == gA.n_images + gB.n_images and len(g.edges) == len(gA.edges) + len(gB.edges)
    # each edge joins the same two keypoints, in the same images' cameras, as before
    np.testing.assert_array_equal(g.uv[g.edges[len(gA.edges) :]], gB.uv[gB.edges])
    np.testing.assert_array_equal(
        g.camera[g.image[g.edges[: len(gA.edges)]]], gA.camera[gA.image[gA.edges]]
    )
    np.testing.assert_array_equal(g.scene, np.repeat([0, 1], [gA.n_images, gB.n_images]))
    # no image has a next frame in the other scene (the trigger model looks there)
    last_of_a = int(gA.frame.max())
    assert all(g.image_index(last_of_a + 1, c) == -1 for c in range(len(g.ring)))


def test_pooled_scenes_share_no_position(one_rig):
    """Both scenes start at the same world origin; their images are still different places."""
    (gA, _, _), (gB, _, _) = one_rig
    pa, pb = positions(gA, tolerance=0.05), positions(gB, tolerance=0.05)
    pooled = positions(merge_graphs([gA, gB]), tolerance=0.05)
    assert np.allclose(gA.world_from_cam[0], gB.world_from_cam[0])
    assert pooled.max() + 1 == (pa.max() + 1) + (pb.max() + 1)


def test_the_rig_s_moving_scene_calibrates_its_one_frame_scene(one_rig):
    """Alone, the one-frame scene may apply only a depth-neutral part (no check sees depth) and
    its depths keep the miscalibration's error; pooled with the same rig's four frames, the
    held-out tracks see depth, and the rig's rotations bring the one frame's depth error down
    to the matching noise."""
    (gA, mA, tA), (gB, mB, _) = one_rig
    alone = solve(gA, mA, CalibrateConfig())
    pooled = solve(merge_graphs([gA, gB]), mA, CalibrateConfig())
    assert not alone["decision"]["sees_depth"]
    assert pooled["applied"] and pooled["decision"]["sees_depth"]
    assert aligned_errors_deg(_refined(pooled), tA["T_rig_from_cam"]).max() < 0.05
    err_alone, err_rig = depth_errors(gA, mA, tA, alone), depth_errors(gA, mA, tA, pooled)
    assert err_rig["applied"] < 0.1 * err_alone["applied"]
    assert err_alone["applied"] > 0.9 * err_alone["given"]  # alone, the depth error stays


def test_scenes_of_another_rig_are_refused_naming_the_camera_and_the_field(one_rig):
    (_, mA, _), (_, mB, _) = one_rig
    check_one_rig([mA, mB])  # one rig
    cam = mB.ring[2]

    def edited(**fields):
        cameras = {**mB.cameras, cam: dataclasses.replace(mB.cameras[cam], **fields)}
        return dataclasses.replace(mB, cameras=cameras)

    K = mB.cameras[cam].K.copy()
    K[0, 0] *= 1.01
    with pytest.raises(InputError, match=rf"cameras\.{cam}\.K"):
        check_one_rig([mA, edited(K=K)])
    turned = mB.cameras[cam].rig_from_cam.copy()
    turned[:3, :3] = (
        turned[:3, :3] @ rotation_matrices(np.radians([[0, 2 * RIG_ROTATION_TOL_DEG, 0]]))[0]
    )
    with pytest.raises(InputError, match=rf"cameras\.{cam}\.T_rig_from_cam"):
        check_one_rig([mA, edited(rig_from_cam=turned)])
    # a turn under the tolerance, or a moved centre, is the same rig
    turned[:3, :3] = (
        mB.cameras[cam].rig_from_cam[:3, :3]
        @ rotation_matrices(np.radians([[0, 0.5 * RIG_ROTATION_TOL_DEG, 0]]))[0]
    )
    turned[:3, 3] += 0.2
    assert difference(describe(mA), describe(edited(rig_from_cam=turned))) is None
    with pytest.raises(InputError, match="ring"):
        check_one_rig([mA, dataclasses.replace(mB, ring=mB.ring[::-1])])


@pytest.fixture(scope="module")
def miscalibrated(tmp_path_factory):
    """A rendered surround ring whose manifest is off by 0.5 degrees a camera (3 frames), a
    one-frame scene of the same rig (its first frame), and their matches in one folder."""
    from sfm_pseudo.extract_matches import extract_matches
    from sfm_pseudo.synthetic import Miscalibration, make_synthetic

    tmp = tmp_path_factory.mktemp("rig")
    moving = make_synthetic(
        tmp / "ring", frames=3, seed=3, miscalib=Miscalibration(rotation_deg=0.5, seed=2)
    )
    doc = json.loads(moving.read_text())
    one = tmp / "one_frame.json"
    one.write_text(
        json.dumps(
            dict(doc, scene="ring_frame0", image_root=str(moving.parent), frames=doc["frames"][:1])
        )
    )
    out = tmp / "out"
    for m in (moving, one):
        extract_matches(m, out)
    return moving, one, out


def _median(manifest, out) -> float:
    from sfm_pseudo.config import EvalConfig
    from sfm_pseudo.evaluate_pseudo import evaluate_pseudo

    return evaluate_pseudo(manifest, out, EvalConfig(pictures=False))[2]["median_abs_rel"]


def test_calibrate_rig_then_triangulate_with_it_from_the_cli(miscalibrated):
    from click.testing import CliRunner

    from cli import main

    moving, one, out = miscalibrated
    res = CliRunner().invoke(main, ["calibrate", str(moving), "--out", str(out), "--rig", "ring"])
    assert res.exit_code == 0, res.output
    assert "calibrate --rig ring: done, 1 scene, applied" in res.output
    rig_file = out / "ring.calibration.json"
    doc = json.loads(rig_file.read_text())
    assert doc["format"] == "sfm-pseudo/rig-calibration@1" and doc["rig"]["scenes"] == [
        json.loads(moving.read_text())["scene"]
    ]
    res = CliRunner().invoke(main, ["triangulate", str(one), "--out", str(out), "-j", "1"])
    assert res.exit_code == 0, res.output
    given = _median(one, out)
    args = ["triangulate", str(one), "--out", str(out), "-j", "1", "--calibration", str(rig_file)]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    report = json.loads((out / "triangulate_report.json").read_text())
    used = report["scenes"][0]["stats"]["calibration"]["used"]
    assert used["source"] == "rig" and used["rig"] == "ring", used
    assert _median(one, out) < 0.5 * given
    # training and the COLMAP export see the cameras the depths were made with: the rig's
    from sfm_pseudo.calibration.file import load_rig_calibration, load_rotations, used_rotations
    from sfm_pseudo.manifest import load_manifest

    m = load_manifest(one, check_images=False)
    rig_rotations = load_rig_calibration(rig_file, m)[0]
    np.testing.assert_allclose(used_rotations(out, m), rig_rotations, atol=1e-9)
    assert not np.allclose(load_rotations(out / m.scene / "calibration.json", m), rig_rotations)
    import pycolmap

    from sfm_pseudo.export_colmap import export_colmap

    model = pycolmap.Reconstruction(str(export_colmap(one, out)[1]))
    assert model.compute_mean_reprojection_error() < 1.0  # the points fit the rig's cameras
    image = next(im for im in model.images.values() if im.camera_id == 3)
    c = m.ring[2]
    W = m.frames[0].world_from_camera(m.cameras[c]).copy()
    W[:3, :3] = W[:3, :3] @ rig_rotations[2]
    np.testing.assert_allclose(image.cam_from_world().matrix(), np.linalg.inv(W)[:3], atol=1e-6)
    # the moving scene confirms its own correction: it keeps it, and says so
    res = CliRunner().invoke(
        main,
        ["triangulate", str(moving), "--out", str(out), "-j", "1", "--calibration", str(rig_file)],
    )
    report = json.loads((out / "triangulate_report.json").read_text())
    assert report["scenes"][0]["stats"]["calibration"]["used"]["source"] == "scene"


def test_a_rig_calibration_of_another_rig_is_refused_at_the_door(
    miscalibrated, pair_scene, tmp_path
):
    from click.testing import CliRunner

    from cli import main

    moving, _, out = miscalibrated
    rig_file = out / "ring.calibration.json"
    if not rig_file.exists():
        from sfm_pseudo.calibration.rig import calibrate_rig

        calibrate_rig([moving], out, name="ring")
    args = [
        "triangulate",
        str(pair_scene),
        "--out",
        str(tmp_path / "o"),
        "--calibration",
        str(rig_file),
    ]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2 and "--calibration" in res.output and "rig.ring" in res.output, (
        res.output
    )
    assert not (tmp_path / "o").exists()  # before any scene ran
    res = CliRunner().invoke(
        main, ["calibrate", str(moving), str(pair_scene), "--out", str(out), "--rig", "two"]
    )
    assert res.exit_code == 2 and "not one rig" in res.output, res.output
    assert not (out / "two.calibration.json").exists()


def test_the_rig_and_the_motion_agree_on_depth_once_a_true_turn_is_corrected():
    """kinds_agreement: on a rig off by half a degree a camera, its true correction brings each
    keypoint's rig depth and motion depth together (a large positive z); the same correction
    with its sign flipped drives them apart (negative), and no change has nothing to compare."""
    from sfm_pseudo.calibration.evidence import kinds_agreement
    from sfm_pseudo.tracks import rotate_cameras

    errors = _errors(0.5, 11)
    g, m, truth = rig_scene(errors, frames=3, seed=4)
    # the stated rotation is the true one turned by errors: undoing it is the turn by -errors
    fix = rotation_matrices(np.radians(-errors))
    corrected = rotate_cameras(g.world_from_cam, g.camera, fix)
    z, n = kinds_agreement(g, corrected, g.world_from_cam)
    assert n > 1000 and z > 20
    worse = rotate_cameras(g.world_from_cam, g.camera, rotation_matrices(np.radians(errors)))
    assert kinds_agreement(g, worse, g.world_from_cam)[0] < -20
    assert np.isnan(kinds_agreement(g, g.world_from_cam, g.world_from_cam)[0])
