"""Calibration and tracks on geometric truth: known rotations, exact points, known outliers."""

from __future__ import annotations

import numpy as np
import pytest

from sfm_pseudo.calibrate import solve
from sfm_pseudo.config import CalibrateConfig
from sfm_pseudo.robust import robust_spread
from sfm_pseudo.testing import aligned_errors_deg, depth_errors, rig_scene
from sfm_pseudo.tracks import (
    SPATIAL,
    SceneGraph,
    connected_tracks,
    triangulate_tracks,
)


def _refined(doc: dict) -> dict:
    return {n: np.array(c["T_rig_from_cam"]) for n, c in doc["cameras"].items()}


def _errors(magnitude: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    axes = rng.standard_normal((6, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    out = axes * magnitude
    out[0] = 0.0  # the reference camera is right; the solver does not know which one it is
    return out


def test_robust_spread_finds_the_inliers_among_band_outliers():
    rng = np.random.default_rng(0)
    inliers = np.abs(rng.normal(0, 0.5, 7000))
    outliers = rng.uniform(0, 16, 3000)
    assert robust_spread(np.concatenate([inliers, outliers])) == pytest.approx(0.5, rel=0.1)
    # a plain median is fooled
    assert np.median(np.concatenate([inliers, outliers])) / 0.6745 > 0.75
    assert np.isnan(robust_spread(np.zeros(0)))


def test_tracks_join_views_and_triangulate_the_true_points():
    g, m, truth = rig_scene(None, frames=2, noise_px=0.0, outliers=0.0, n_points=1500)
    track = connected_tracks(g, np.ones(len(g.edges), bool))
    pts = triangulate_tracks(g, track, g.world_from_cam)
    point = truth["point_of_node"][pts.node]
    # A track is one world point: every node of it observes the same point.
    first = np.full(len(pts.X), -1)
    first[pts.track] = point
    assert np.all(first[pts.track] == point)
    # what triangulate keeps; nearly parallel rays are ill-posed
    wide = pts.angle[pts.track] >= 0.25
    np.testing.assert_allclose(
        pts.X[pts.track][wide], truth["X"][point][wide], rtol=1e-6, atol=1e-6
    )
    assert pts.error[wide].max() < 1e-5
    assert (pts.views > 2).mean() > 0.2  # spatial and temporal matches make multi-view tracks
    # Depth in each observing camera: z of the true point in that camera.
    img = g.image[pts.node]
    cam_from_world = np.linalg.inv(g.world_from_cam[img])
    z = np.einsum("oj,oj->o", cam_from_world[:, 2, :3], truth["X"][point]) + cam_from_world[:, 2, 3]
    np.testing.assert_allclose(pts.depth[wide], z[wide], rtol=1e-6)
    assert np.all(pts.sigma > 0) and np.all(np.isfinite(pts.sigma))


def test_track_sigma_shrinks_with_views_and_grows_with_distance():
    g, m, truth = rig_scene(None, frames=3, noise_px=0.0, outliers=0.0, n_points=1500)
    pts = triangulate_tracks(g, connected_tracks(g, np.ones(len(g.edges), bool)), g.world_from_cam)
    rel = pts.sigma / pts.depth
    near, far = pts.depth < np.percentile(pts.depth, 25), pts.depth > np.percentile(pts.depth, 75)
    assert np.median(pts.sigma[far]) > 3 * np.median(pts.sigma[near])
    two, many = pts.views[pts.track] == 2, pts.views[pts.track] >= 4
    assert np.median(rel[many]) < np.median(rel[two])


def test_connected_tracks_drops_a_track_with_two_keypoints_in_one_image():
    # Image 0 holds nodes 0, 1; image 1 holds node 2; image 2 holds nodes 3, 4.
    g = SceneGraph(
        frame=np.zeros(3, int),
        camera=np.arange(3),
        K=np.repeat(np.eye(3)[None], 3, 0),
        world_from_cam=np.repeat(np.eye(4)[None], 3, 0),
        image=np.array([0, 0, 1, 2, 2]),
        uv=np.zeros((5, 2)),
        edges=np.array([[0, 2], [2, 1], [3, 4]]),
        kind=np.full(3, SPATIAL),
        group=np.zeros(3, int),
        frame_ids=("0",),
        ring=("a", "b", "c"),
    )
    # 0-2-1 chains two keypoints of image 0 into one point: a contradiction, dropped.
    np.testing.assert_array_equal(
        connected_tracks(g, np.array([True, True, False])), [-1, -1, -1, -1, -1]
    )
    np.testing.assert_array_equal(
        connected_tracks(g, np.array([True, False, False])), [0, -1, 0, -1, -1]
    )


def _calibrated(magnitude: float, seed: int, frames: int) -> tuple[dict, np.ndarray, np.ndarray]:
    """solve() on the geometric rig off by `magnitude` degrees: the calibration document and the
    gauge-free rotation errors (degrees, per camera) before and after."""
    g, m, truth = rig_scene(_errors(magnitude, seed), frames=frames, seed=seed)
    before = aligned_errors_deg(
        {n: m.cameras[n].rig_from_cam for n in m.ring}, truth["T_rig_from_cam"]
    )
    doc = solve(g, m, CalibrateConfig())
    return doc, before, aligned_errors_deg(_refined(doc), truth["T_rig_from_cam"])


@pytest.mark.parametrize("magnitude,seed", [(0.3, 1), (1.0, 2), (2.0, 3)])
def test_calibration_recovers_a_known_miscalibration_over_four_frames(magnitude, seed):
    doc, before, after = _calibrated(magnitude, seed, frames=4)
    assert doc["applied"]
    assert before.max() > 0.5 * magnitude
    assert after.max() < 0.03
    assert doc["held_out"]["spread_after_px"] < doc["held_out"]["spread_before_px"]


@pytest.mark.parametrize("axis", [1, 2])
def test_a_turn_of_the_whole_rig_is_corrected_where_depth_sees_it(axis):
    """The stated rig turned as a whole by 0.3 degrees in pitch (rig y) or yaw (rig z), at 0.3 px
    of matching noise. The ring's relative rotations are right, so the held-out residual spread
    drops only 3-10% (0.467 -> 0.452 px for the yaw): the noise floor dilutes it. The held-out
    tracks still prefer the correction one by one (sign test z 4-6), so it is applied: every
    camera recovers its absolute rotation, and the temporal pairs' depths are the true
    calibration's."""
    from scipy.spatial.transform import Rotation

    from sfm_pseudo.synthetic import SURROUND, rig_from_cam
    from sfm_pseudo.tracks import TEMPORAL

    turn = np.zeros(3)
    turn[axis] = 0.3
    errors = np.array([rig_from_cam(s)[:3, :3].T @ turn for s in SURROUND])  # camera frames
    g, m, truth = rig_scene(errors, frames=4, seed=0)
    doc = solve(g, m, CalibrateConfig())
    assert (
        doc["applied"] and doc["decision"]["held_out_z"] > doc["decision"]["held_out_z_threshold"]
    )
    spread = doc["held_out"]
    assert spread["spread_after_px"] > 0.85 * spread["spread_before_px"]  # a 10% rule refuses
    absolute = [
        np.degrees(
            Rotation.from_matrix(truth["T_rig_from_cam"][n][:3, :3].T @ r[:3, :3]).magnitude()
        )
        for n, r in _refined(doc).items()
    ]
    assert max(absolute) < 0.05
    true = {
        "cameras": {
            n: {"rotvec": list(-np.radians(e)), "fitted_rotvec": [0] * 3}
            for n, e in zip(m.ring, errors)
        },
        "applied": True,
    }
    err = depth_errors(g, m, truth, doc, kind=TEMPORAL)
    assert err["applied"] < err["given"]
    assert err["applied"] <= 1.01 * depth_errors(g, m, truth, true, kind=TEMPORAL)["applied"]


def test_a_reference_camera_fixes_the_rig_s_common_rotation():
    """Camera 0 is right (_errors). Without a reference the solver assumes no camera is, and a
    straight drive barely measures the rig's common roll: the absolute error is that roll
    (0.11 deg here) though the gauge-free one is 0.01. Held as the reference, as COLMAP holds
    its reference sensor, camera 0 keeps its calibration exactly, the others are corrected
    relative to it, and the absolute error is the gauge-free one."""
    from scipy.spatial.transform import Rotation

    g, m, truth = rig_scene(_errors(0.3, 1), frames=4, seed=1)
    docs = {ref: solve(g, m, CalibrateConfig(reference_camera=ref)) for ref in ("", m.ring[0])}
    absolute, free = {}, {}
    for ref, doc in docs.items():
        assert doc["applied"]
        refined = _refined(doc)
        absolute[ref] = max(
            np.degrees(
                Rotation.from_matrix(truth["T_rig_from_cam"][n][:3, :3].T @ T[:3, :3]).magnitude()
            )
            for n, T in refined.items()
        )
        free[ref] = aligned_errors_deg(refined, truth["T_rig_from_cam"]).max()
    assert docs[m.ring[0]]["cameras"][m.ring[0]]["rotvec"] == [0.0, 0.0, 0.0]
    assert absolute[""] > 0.08 and absolute[m.ring[0]] < 0.03
    assert free[m.ring[0]] < 0.015 and free[""] < 0.015


def test_a_reference_camera_not_in_the_ring_is_refused_naming_the_field():
    from sfm_pseudo.errors import InputError

    g, m, _ = rig_scene(None, frames=1, seed=3, n_points=600)
    with pytest.raises(
        InputError, match="calibration.reference_camera: 'CAM_NOSE' is not a camera"
    ):
        solve(g, m, CalibrateConfig(reference_camera="CAM_NOSE"))


@pytest.mark.parametrize("magnitude,seed", [(0.3, 4), (1.0, 5)])
def test_one_frame_applies_only_the_depth_neutral_part(magnitude, seed):
    """One frame has no check that sees depth: the part of the correction that turns matches
    across their epipolar lines is applied (the residuals fall), the turns
    that would move depths stay at the given calibration, and depth is no worse."""
    g, m, truth = rig_scene(_errors(magnitude, seed), frames=1, seed=seed)
    doc = solve(g, m, CalibrateConfig())
    assert (
        doc["applied"]
        and doc["summary"]["part"] == "depth-neutral"
        and not doc["decision"]["sees_depth"]
    )
    # 1.25 -> 0.66 px and 7.97 -> 5.37 px: what is left would move depths.
    assert doc["held_out"]["spread_after_px"] < 0.7 * doc["held_out"]["spread_before_px"]
    assert doc["decision"]["depth_moved_sigma"] < CalibrateConfig().neutral_tolerance
    err = depth_errors(g, m, truth, doc)
    assert err["applied"] <= 1.02 * err["given"]


def test_frames_without_temporal_matches_calibrate_as_one_frame_and_say_so():
    """Matches made with --no-temporal: several frames of the same spatial ring observe what one
    frame does (no track is seen from three positions), so the one-frame rule applies, and the
    document says why. Here the depth-neutral part would move the depths that triangulate
    gives one pair (the raw rays meet elsewhere once their offset is gone) by 1.5 noise sigma,
    so it is refused."""
    import dataclasses

    g, m, truth = rig_scene(_errors(1.0, 4), frames=3, seed=4)
    spatial = g.kind == SPATIAL
    g = dataclasses.replace(g, edges=g.edges[spatial], kind=g.kind[spatial], group=g.group[spatial])
    doc = solve(g, m, CalibrateConfig())
    assert any("no temporal matches" in w for w in doc["warnings"])
    assert doc["fit"]["spatial_only"] and doc["decision"]["part"] == "depth-neutral"
    assert not doc["applied"] and doc["decision"]["depth_moved_sigma"] > 0.5
    assert any("moved the held-out depths of pair" in w for w in doc["warnings"])


def test_a_correction_that_does_not_generalise_is_refused():
    g, m, truth = rig_scene(None, frames=4, seed=6)  # the calibration is right: nothing to gain
    doc = solve(g, m, CalibrateConfig())
    assert not doc["applied"]
    # the normal outcome on a right rig: information, not a warning (issue 51)
    assert any(n.startswith("the given calibration is kept") for n in doc["notes"])
    assert not any("refused" in w for w in doc["warnings"]) and doc["summary"]["notes"] == 1
    for name in m.ring:  # refused: the refined rig is the given one
        np.testing.assert_array_equal(
            doc["cameras"][name]["T_rig_from_cam"], m.cameras[name].rig_from_cam
        )


def test_too_few_matches_keep_the_calibration():
    g, m, truth = rig_scene(_errors(0.5, 7), frames=1, seed=7, n_points=60)
    doc = solve(g, m, CalibrateConfig(min_edges=500))
    assert not doc["applied"] and "not corrected" in doc["warnings"][0]


def test_calibrate_config_refuses_bad_values():
    for bad in (
        {"max_rotation_deg": float("nan")},
        {"holdout": 1.0},
        {"prior_deg": -1.0},
        {"loss_scales": ()},
    ):
        with pytest.raises(ValueError):
            CalibrateConfig(**bad)


def test_export_colmap_reads_back_with_pycolmap(surround_pseudo, surround_scene):
    import h5py
    import pycolmap

    from sfm_pseudo.cache import pseudo_depth_path
    from sfm_pseudo.export_colmap import export_colmap
    from sfm_pseudo.manifest import load_manifest

    _, path, stats = export_colmap(surround_scene, surround_pseudo)
    rec = pycolmap.Reconstruction(str(path))
    m = load_manifest(surround_scene, check_images=False)
    assert rec.num_rigs() == 1 and rec.num_frames() == len(m.frames) and rec.num_images() == 18
    with h5py.File(pseudo_depth_path(surround_pseudo, m.scene)) as f:
        tracks = {int(t) for fr in m.frames for n in m.ring for t in f[f"{fr.id}/{n}/track"][()]}
    assert rec.num_points3D() == stats["points"] == len(tracks) > 1000
    # The model is consistent: the points reproject onto their keypoints (COLMAP +0.5 px).
    assert rec.compute_mean_reprojection_error() < 1.0
    # Each image's pose is the refined world pose of its camera at its frame.
    image = next(im for im in rec.images.values() if im.camera_id == 3)
    frame = m.frames[image.frame_id - 1]
    cam_from_world = np.linalg.inv(frame.world_from_rig @ m.cameras[m.ring[2]].rig_from_cam)
    np.testing.assert_allclose(image.cam_from_world().matrix(), cam_from_world[:3], atol=5e-3)


def test_sampson_jacobian_matches_finite_differences():
    from scipy.spatial.transform import Rotation

    from sfm_pseudo.tracks import SampsonResiduals, rotate_cameras

    g, m, truth = rig_scene(_errors(0.5, 8), frames=2, seed=8, n_points=800)
    sampson = SampsonResiduals(g, g.edges)
    poses = rotate_cameras(
        g.world_from_cam, g.camera, Rotation.from_rotvec(np.full((6, 3), 0.01)).as_matrix()
    )
    J = sampson.jacobian(poses, 6)
    h = 1e-7
    for col in range(18):
        d = np.zeros((6, 3))
        d.flat[col] = h
        plus = rotate_cameras(poses, g.camera, Rotation.from_rotvec(d).as_matrix())
        minus = rotate_cameras(poses, g.camera, Rotation.from_rotvec(-d).as_matrix())
        numeric = (sampson(plus) - sampson(minus)) / (2 * h)
        np.testing.assert_allclose(J[:, col], numeric, atol=1e-5 * np.abs(numeric).max() + 1e-6)
    # The residual itself: the Sampson error of the pixel-space F (geometry.sampson_distance).
    from sfm_pseudo import geometry as geo

    e = g.edges[g.kind == 0][:50]
    ia, ib = g.image[e[0, 0]], g.image[e[0, 1]]
    same = (g.image[e[:, 0]] == ia) & (g.image[e[:, 1]] == ib)
    T = np.linalg.inv(poses[ib]) @ poses[ia]
    F = geo.fundamental_matrix(g.K[ia], g.K[ib], T)
    want = geo.sampson_distance(F, g.uv[e[same, 0]], g.uv[e[same, 1]])
    got = SampsonResiduals(g, e[same])(poses)
    np.testing.assert_allclose(np.abs(got), want, rtol=1e-9)


@pytest.mark.parametrize("seed", [1, 2, 4])
def test_a_fit_to_pure_mismatches_is_refused_by_the_held_out_matches(seed):
    """Every match wrong: with nothing left out of the fit (observable_deg huge), the fit
    chases the mismatches and even lowers the held-out spread a little by chance (6-7% for
    these seeds); the guard needs a real gain."""
    g, m, truth = rig_scene(None, frames=1, seed=seed, outliers=1.0, n_points=3000)
    doc = solve(g, m, CalibrateConfig(observable_deg=100.0))
    fitted = np.degrees(
        np.linalg.norm([c["fitted_rotvec"] for c in doc["cameras"].values()], axis=1)
    )
    assert fitted.max() > 0.5  # it did move
    assert not doc["applied"] and any("correction refused" in w for w in doc["warnings"])


def _common_deg(doc: dict, m) -> float:
    """The fitted corrections' common turn of the rig (degrees): the truth here is none."""
    from scipy.spatial.transform import Rotation

    from sfm_pseudo.geometry import rotation_matrices

    R = [
        (rig := m.cameras[n].rig_from_cam[:3, :3])
        @ rotation_matrices(np.array([doc["cameras"][n]["fitted_rotvec"]]))[0]
        @ rig.T
        for n in m.ring
    ]
    return float(np.degrees(Rotation.from_matrix(R).mean().magnitude()))


def test_a_model_error_does_not_walk_a_weakly_measured_direction(monkeypatch):
    """Exact rotations, cameras that fire 0.1-0.2 frame periods off their stated times: the
    rotations cannot express that, and the track adjustment, free, absorbs it along the one
    direction the scene barely measures (a common turn of the rig). The held-out tracks do not
    prefer that move, so it stays at the Sampson fit; forced (a check that always prefers it),
    the common turn is four times larger."""
    from sfm_pseudo.calibration.held_out import HeldOut

    trigger = np.array([0.0, 0.2, -0.1, 0.15, 0.05, -0.2])
    g, m, truth = rig_scene(None, frames=4, seed=0, trigger=trigger)
    doc = solve(g, m, CalibrateConfig())
    tracks = doc["fit"]["tracks"]
    assert tracks["weak_part"] == "held at the fit" and len(tracks["weak_sigma_deg"]) == 1
    assert tracks["weak_sigma_deg"][0] > CalibrateConfig().observable_deg
    assert abs(tracks["weak_preferred_z"]) < 3.09 and abs(tracks["weak_move_deg"][0]) > 0.5
    held = _common_deg(doc, m)
    assert not doc["applied"]  # trigger offsets explain the scene: a turn would mimic them
    monkeypatch.setattr(HeldOut, "preference", lambda self, a, b: 1e9)
    forced = solve(g, m, CalibrateConfig())
    assert forced["fit"]["tracks"]["weak_part"] == "adjusted"
    assert held < 0.2 and _common_deg(forced, m) > 3 * held


def test_the_held_out_preference_is_a_sign_test_of_the_tracks_errors():
    """The true correction against a 0.3-degree wrong one: nearly every held-out track prefers
    it (z near sqrt(n), n the tracks seen from three positions); a correction against itself is
    no preference; without multi-view tracks the held-out matches' Sampson errors are tested
    the same way, and nearly every one of them prefers the true correction too."""
    from sfm_pseudo.calibration.evidence import positions
    from sfm_pseudo.calibration.held_out import HeldOut

    errors = _errors(0.3, 3)
    g, m, truth = rig_scene(errors, frames=4, seed=3, outliers=0.0)
    track = connected_tracks(g, np.ones(len(g.edges), bool))
    pos = positions(g, tolerance=0.05)
    check = HeldOut(g, track, g.edges[:0], 50, pos)
    true = -np.radians(errors)  # the correction undoes the rotation error (small angles)
    wrong = true + np.radians(_errors(0.3, 9))
    z = check.preference(true, wrong)
    n = int(check.track.max()) + 1  # the tracks seen from 3+ positions
    assert z > 0.8 * np.sqrt(n)
    assert check.preference(wrong, true) == pytest.approx(-z)
    assert check.preference(true, true) == 0.0
    one = rig_scene(errors, frames=1, seed=3)[0]
    lonely = HeldOut(
        one, connected_tracks(one, np.ones(len(one.edges), bool)), one.edges, 10**9, pos
    )
    assert not lonely.sees_depth
    inliers = rig_scene(errors, frames=1, seed=3, outliers=0.0)[0]
    clean = HeldOut(inliers, np.full(len(inliers.uv), -1), inliers.edges, 10**9, pos)
    assert clean.preference(true, wrong) > 0.8 * np.sqrt(len(inliers.edges))
    assert clean.preference(wrong, true) == pytest.approx(-clean.preference(true, wrong))
    assert lonely.preference(true, wrong) > 0  # 10% of its matches are wrong partners


def test_a_camera_no_multi_view_track_sees_keeps_the_given_calibration():
    """The track adjustment refines the cameras its tracks see. One they do not see (here:
    camera 5's observations taken out of every track) is seen by no held-out track either, so
    no check sees its depth: it keeps the given calibration, whatever the Sampson fit said, and
    the others are refined all the same. So does one whose tracks all contradict its fit."""
    from sfm_pseudo.calibration.evidence import distinct_positions, positions
    from sfm_pseudo.calibration.fit import fit_rotations, refine_tracks
    from sfm_pseudo.calibration.held_out import HeldOut

    g, m, truth = rig_scene(_errors(0.5, 5), frames=4, seed=5, outliers=0.0)
    cfg = CalibrateConfig()
    track = connected_tracks(g, np.ones(len(g.edges), bool))
    pos = positions(g, tolerance=0.05)
    x, _, directions = fit_rotations(g, g.edges, cfg)
    check = HeldOut(g, track, g.edges[:0], cfg.min_edges, pos)
    unseen = np.where(g.camera[g.image] == 5, -1, track)
    out, info = refine_tracks(g, unseen, x, cfg, np.random.default_rng(0), pos, directions, check)
    assert info["unseen_cameras"] == [5]
    assert info["unseen_fit_deg"][0] == pytest.approx(np.degrees(np.linalg.norm(x[5])))
    assert info["unseen_fit_deg"][0] > 0.3  # the fit did correct it
    np.testing.assert_array_equal(out[5], 0.0)
    assert np.degrees(np.abs(out[:5] - x[:5]).max()) > 1e-3  # the others were refined
    assert info["unseen_misfit_tracks"] == [0]  # none reaches it
    # Tracks that reach it but reproject over 4 px under its fitted correction contradict the
    # fit: it is unseen all the same, and the report counts them (DDAD's CAMERA_06: 335).
    wrong = x.copy()
    wrong[5] += np.radians([0.0, 1.5, 0.0])
    out, info = refine_tracks(
        g, track, wrong, cfg, np.random.default_rng(0), pos, directions, check
    )
    assert info["unseen_cameras"] == [5]
    reaching = (distinct_positions(g, track, pos) >= 3) & np.isin(
        np.arange(int(track.max()) + 1), track[g.camera[g.image] == 5]
    )
    assert 0.5 * reaching.sum() < info["unseen_misfit_tracks"][0] <= reaching.sum()
    np.testing.assert_array_equal(out[5], 0.0)
