"""triangulate + evaluate-pseudo: accuracy targets on synthetic scenes, cache layout, scoring."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from cli import main
from conftest import write_variant
from sfm_pseudo.cache import OPTIONAL_FIELDS, PSEUDO_DEPTH_FORMAT, TRACK_FIELDS
from sfm_pseudo.cache import PSEUDO_DEPTH_FIELDS as FIELDS
from sfm_pseudo.config import EvalConfig, TriangulateConfig
from sfm_pseudo.evaluate_pseudo import evaluate_pseudo, gt_at, metrics
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.triangulate import triangulate


@pytest.fixture(scope="module")
def pair_pseudo(pair_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("pair_pseudo")
    extract_matches(pair_scene, out)
    status, path, _ = triangulate(pair_scene, out)
    assert status == "done"
    return out, path


def _assert_accuracy(report):
    s = report["scene_metrics"]
    assert s["median_abs_rel"] <= 0.005
    assert s["p95_abs_rel"] <= 0.03
    assert s["frac_abs_rel_gt_0_1"] <= 0.005
    assert s["scored"] >= 0.98 * s["points"]


def test_pair_scene_targets(pair_scene, pair_pseudo):
    out, path = pair_pseudo
    _, report_path, _ = evaluate_pseudo(pair_scene, out)
    report = json.loads(report_path.read_text())
    _assert_accuracy(report)
    m = load_manifest(pair_scene)
    with h5py.File(path) as f:
        for fr in m.frames:
            for cam in m.ring:
                assert len(f[f"{fr.id}/{cam}/depth"]) >= 300, (fr.id, cam)


def test_surround_every_camera_gets_both_neighbours(surround_scene, surround_pseudo):
    m = load_manifest(surround_scene)
    _, report_path, _ = evaluate_pseudo(surround_scene, surround_pseudo)
    _assert_accuracy(json.loads(report_path.read_text()))
    with h5py.File(surround_pseudo / m.scene / "pseudo_depth.h5") as f:
        for fr in m.frames:
            tracks = {cam: set(f[f"{fr.id}/{cam}/track"][()].tolist()) for cam in m.ring}
            for i, cam in enumerate(m.ring):
                g = f[f"{fr.id}/{cam}"]
                # its tracks reach both neighbours at this frame, and no other camera
                shared = {j for j, c in enumerate(m.ring) if j != i and tracks[cam] & tracks[c]}
                assert shared == {(i - 1) % 6, (i + 1) % 6}, (fr.id, cam, shared)
                # partner -1 marks the points of tracks with more than two views, and only those.
                np.testing.assert_array_equal(g["partner"][()] == -1, g["views"][()] > 2)


def test_pseudo_depth_layout_is_the_design_contract(pair_scene, pair_pseudo):
    _, path = pair_pseudo
    m = load_manifest(pair_scene)
    with h5py.File(path) as f:
        assert f.attrs["format"] == PSEUDO_DEPTH_FORMAT
        for key in ("version", "manifest_sha256", "config", "scene", "created"):
            assert key in f.attrs
        g = f[f"{m.frames[0].id}/{m.ring[0]}"]
        assert set(g) == set(FIELDS) | set(TRACK_FIELDS) | set(OPTIONAL_FIELDS)
        assert g["track"].dtype == np.int32 and g["views"].dtype == np.uint8
        assert (g.attrs["width"], g.attrs["height"]) == (640, 384)
        assert g["uv"].dtype == np.float32 and g["uv"].shape[1] == 2
        assert g["partner"].dtype == np.int16
        for name in ("depth", "sigma", "angle", "reproj"):
            assert g[name].dtype == np.float32 and g[name].shape == (len(g["uv"]),)
        gate = json.loads(f.attrs["stats"])["reproj_gate_px"]
        assert (
            np.all(g["depth"][()] >= 0.5) and np.all(g["reproj"][()] <= gate) and 1.0 <= gate < 3.0
        )


def test_empty_image_keeps_its_group(pair_scene, tmp_path):
    extract_matches(pair_scene, tmp_path)
    status, path, stats = triangulate(
        pair_scene, tmp_path, TriangulateConfig(min_depth=500, max_depth=600)
    )
    with h5py.File(path) as f:
        g = f[f"{load_manifest(pair_scene).frames[0].id}/CAM_FRONT_LEFT"]
        assert len(g["depth"]) == 0 and g["uv"].shape == (0, 2)


def test_sigma_orders_the_error(surround_scene, surround_pseudo):
    _, report_path, _ = evaluate_pseudo(surround_scene, surround_pseudo)
    q = json.loads(report_path.read_text())["sigma_quartiles"]
    assert len(q) == 4
    assert q[3]["median_abs_rel"] > 2 * q[0]["median_abs_rel"]


def _yaw_dst_camera(deg):
    def edit(doc):
        from scipy.spatial.transform import Rotation

        T = np.array(doc["cameras"]["CAM_BACK_LEFT"]["T_rig_from_cam"])
        # about the camera's down axis
        T[:3, :3] = T[:3, :3] @ Rotation.from_euler("y", deg, degrees=True).as_matrix()
        doc["cameras"]["CAM_BACK_LEFT"]["T_rig_from_cam"] = T.tolist()

    return edit


def test_scene_calibration_recovers_a_yaw_error(pair_scene, tmp_path):
    """Calibration off by 0.4 degrees of yaw: points slide along the (near-horizontal) epipolar
    lines, so the epipolar filter keeps them and the depths are biased. The calibrate stage
    (spatial and temporal tracks through the rig poses) must remove most of the bias and
    recover the relative rotation (truth: the original manifest)."""
    import json

    from scipy.spatial.transform import Rotation

    from sfm_pseudo.cache import calibration_path
    from sfm_pseudo.manifest import load_manifest

    bad = write_variant(pair_scene, tmp_path, _yaw_dst_camera(0.4))
    extract_matches(bad, tmp_path)
    err = {}
    for on in (False, True):
        # the rig's points: motion stereo's are not moved by the rig's rotations
        cfg = TriangulateConfig(calibrate=on, motion_points=False)
        triangulate(bad, tmp_path, cfg, overwrite=True)
        err[on] = evaluate_pseudo(bad, tmp_path, EvalConfig(pictures=False))[2]["median_abs_rel"]
    assert err[False] > 0.01  # the error is real
    assert err[True] < 0.25 * err[False] and err[True] < 0.005
    m = load_manifest(pair_scene, check_images=False)
    doc = json.loads(calibration_path(tmp_path, m.scene).read_text())
    assert doc["applied"]
    est = {n: np.array(doc["cameras"][n]["T_rig_from_cam"])[:3, :3] for n in m.ring}
    true = {n: m.cameras[n].rig_from_cam[:3, :3] for n in m.ring}
    a, b = m.ring
    rel_err = Rotation.from_matrix((true[a].T @ true[b]).T @ (est[a].T @ est[b])).magnitude()
    assert np.degrees(rel_err) < 0.08


def test_gt_window_median_reference():
    gt = np.zeros((10, 10), np.float32)
    gt[4, 4], gt[4, 5], gt[6, 6] = 10.0, 12.0, 30.0
    got = gt_at(gt, np.array([[4.4, 4.2], [0.0, 0.0], [6.0, 6.0]]), radius=2)
    np.testing.assert_allclose(got[[0, 2]], [12.0, 12.0])  # median of 10, 12, 30 (all in window)
    assert np.isnan(got[1])
    np.testing.assert_allclose(gt_at(gt, np.array([[4.4, 4.2]]), radius=0), [10.0])


def test_metrics_reference():
    pred, gt = np.array([10.0, 11.0, 8.0, 5.0]), np.array([10.0, 10.0, 10.0, np.nan])
    m = metrics(pred, gt, images=2)
    assert m["points"] == 4 and m["scored"] == 3 and m["points_per_image"] == 2.0
    np.testing.assert_allclose(m["median_abs_rel"], 0.1)
    np.testing.assert_allclose(m["mean_abs_rel"], 0.1)
    np.testing.assert_allclose(m["rmse"], np.sqrt(5 / 3))
    np.testing.assert_allclose(m["delta_1_25"], 2 / 3)  # 10 / 8 = 1.25 is not < 1.25
    np.testing.assert_allclose(m["frac_abs_rel_gt_0_1"], 1 / 3)  # 0.2 only; 0.1 is not > 0.1
    assert "error_over_sigma" not in m
    # abs rel 0, 0.1, 0.2 against sigma / depth 0.1 (1 / 10), 0.2 (2.2 / 11), 0.1 (0.8 / 8)
    m = metrics(pred, gt, sigma=np.array([1.0, 2.2, 0.8, 1.0]))
    np.testing.assert_allclose(m["error_over_sigma"], 0.5)  # of 0, 0.5, 2


def test_error_over_sigma_is_the_median_of_a_half_normal_where_sigma_is_honest():
    """Depth errors drawn with the stated sigma: 0.674 (the median of |N(0, 1)|); sigma
    stated 3x too large: a third of it."""
    rng = np.random.default_rng(0)
    gt = rng.uniform(5, 50, 20_000)
    sigma = gt * rng.uniform(0.005, 0.05, len(gt))
    pred = gt + sigma * rng.standard_normal(len(gt))
    # sigma of the depth, rel sigma = sigma / pred; abs rel = |pred - gt| / gt
    honest = metrics(pred, gt, sigma=sigma * pred / gt)["error_over_sigma"]
    assert honest == pytest.approx(0.674, abs=0.02)
    overstated = metrics(pred, gt, sigma=3 * sigma * pred / gt)["error_over_sigma"]
    assert overstated == pytest.approx(honest / 3, rel=1e-9)


def test_cli_chain_and_table(pair_scene, tmp_path):
    r = CliRunner()
    for verb in ("extract-matches", "triangulate", "evaluate-pseudo"):
        res = r.invoke(main, [verb, str(pair_scene), "--out", str(tmp_path), "-j", "1"])
        assert res.exit_code == 0, res.output
    assert "CAM_FRONT_LEFT-CAM_BACK_LEFT" in res.output and "scene" in res.output
    scene = tmp_path / load_manifest(pair_scene).scene
    assert (scene / "pseudo_depth_points.png").stat().st_size > 10_000
    # A rerun that fails prints no table: the pseudo_eval.json still there is the earlier run's.
    (scene / "pseudo_depth.h5").unlink()
    res = r.invoke(main, ["evaluate-pseudo", str(pair_scene), "--out", str(tmp_path), "-j", "1"])
    assert res.exit_code == 1 and f"{pair_scene}: failed, no table" in res.output
    assert (
        "CAM_FRONT_LEFT-CAM_BACK_LEFT" not in res.output and (scene / "pseudo_eval.json").is_file()
    )


def test_triangulate_without_matches_fails_the_scene(pair_scene, tmp_path):
    res = CliRunner().invoke(main, ["triangulate", str(pair_scene), "--out", str(tmp_path)])
    assert res.exit_code == 1
    report = json.loads((tmp_path / "triangulate_report.json").read_text())
    assert "cache not found" in report["scenes"][0]["error"]


def test_gamma_above_the_guided_band_of_the_matches_is_refused(pair_scene, tmp_path):
    """The cache holds only matches within the band: a wider gamma cannot be honoured."""
    r = CliRunner()
    res = r.invoke(
        main,
        [
            "extract-matches",
            str(pair_scene),
            "--out",
            str(tmp_path),
            "-j",
            "1",
            "--guided-band",
            "4",
        ],
    )
    assert res.exit_code == 0, res.output
    res = r.invoke(
        main, ["triangulate", str(pair_scene), "--out", str(tmp_path), "-j", "1", "--gamma", "6"]
    )
    assert res.exit_code == 1
    error = json.loads((tmp_path / "triangulate_report.json").read_text())["scenes"][0]["error"]
    assert "config.match.guided_band" in error and "--guided-band >= 6" in error
    res = r.invoke(
        main, ["triangulate", str(pair_scene), "--out", str(tmp_path), "-j", "1", "--gamma", "3"]
    )
    assert res.exit_code == 0, res.output


def test_cameras_per_track_counts_distinct_cameras():
    from sfm_pseudo.tracks import cameras_per_track

    track = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2])
    camera = np.array([3, 3, 70, 1, 2, 5, 5, 5, 5])  # a camera index beyond 64 too
    np.testing.assert_array_equal(cameras_per_track(track, camera, 4), [2, 2, 1, 0])
