"""The no-harm rule of calibrate (issue 30): a correction is applied only when a check that sees
depth confirms it. Rigs built from geometry (sfm_pseudo/testing.py), scored against their true
depths."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sfm_pseudo.calibrate import solve
from sfm_pseudo.calibration.evidence import (
    common_rotation,
    corrected_poses,
    distinct_positions,
    edge_depths,
    positions,
    temporal_baselines,
)
from sfm_pseudo.calibration.verify import depth_change
from sfm_pseudo.config import CalibrateConfig
from sfm_pseudo.synthetic import SURROUND
from sfm_pseudo.testing import depth_errors, rig_scene, stereo
from sfm_pseudo.tracks import SPATIAL, TEMPORAL, _fundamental, connected_tracks

SHAPES = {
    "6-camera ring": {},
    "stereo 0.3 m": {"specs": stereo(0.3)},
    "stereo 0.5 m": {"specs": stereo(0.5)},
    "5-camera partial ring": {"specs": SURROUND[:5], "closed": False},
}


@pytest.mark.parametrize("shape", list(SHAPES))
def test_a_clean_one_frame_rig_is_left_alone(shape):
    g, m, truth = rig_scene(None, frames=1, seed=3, **SHAPES[shape])
    doc = solve(g, m, CalibrateConfig())
    assert not doc["applied"] and not doc["decision"]["sees_depth"]
    assert any(w.startswith("correction refused") for w in doc["warnings"])
    assert all(
        c["T_rig_from_cam"] == m.cameras[n].rig_from_cam.tolist() for n, c in doc["cameras"].items()
    )


@pytest.mark.parametrize("baseline", [0.3, 0.5])
def test_a_stereo_pitch_is_corrected_without_moving_depth(baseline):
    """A relative pitch about the baseline moves matches across their (horizontal) epipolar
    lines and barely along them: depth-neutral, so one frame may correct it."""
    err = np.zeros((2, 3))
    err[1, 0] = 0.2  # degrees about the right camera's x axis
    g, m, truth = rig_scene(err, frames=1, specs=stereo(baseline), seed=2)
    doc = solve(g, m, CalibrateConfig())
    assert doc["applied"] and doc["summary"]["part"] == "depth-neutral"
    R = {n: np.array(doc["cameras"][n]["T_rig_from_cam"])[:3, :3] for n in m.ring}
    T = {n: truth["T_rig_from_cam"][n][:3, :3] for n in m.ring}
    rel = Rotation.from_matrix((T["LEFT"].T @ T["RIGHT"]).T @ (R["LEFT"].T @ R["RIGHT"]))
    # from 0.2 (0.085 and 0.084: the depth penalty shrinks it)
    assert np.degrees(rel.magnitude()) < 0.12
    err = depth_errors(g, m, truth, doc)
    assert err["applied"] <= 1.02 * err["given"]


def test_a_harmful_correction_is_refused():
    """One frame whose camera centres are 6-8 cm off: a rotation fitted to its epipolar
    residuals would more than double the depth error; the scene has no check that sees depth,
    and the depth-neutral part does not lower the residuals, so nothing is applied."""
    shift = np.zeros((6, 3))
    shift[2], shift[4] = [0.0, 0.08, 0.0], [0.06, 0.0, 0.0]
    g, m, truth = rig_scene(None, frames=1, seed=4, shift_m=shift)
    doc = solve(g, m, CalibrateConfig())
    err = depth_errors(g, m, truth, doc)
    assert err["fitted"] > 2 * err["given"]  # what applying the fit would have done
    assert not doc["applied"] and "no check in this scene sees depth" in " ".join(doc["warnings"])


def test_a_standing_car_calibrates_as_one_frame():
    """Three frames 3 mm apart: the temporal matches have no baseline, are left out and said
    so; tracks seen twice from one place do not count as a depth check. The depth-neutral part
    is judged as one frame's: here it would move pair 3's triangulated depths by 1.1 noise sigma,
    so the given calibration is kept."""
    rng = np.random.default_rng(5)
    err = np.vstack([np.zeros(3), rng.normal(0, 0.17, (5, 3))])
    g, m, truth = rig_scene(err, frames=3, speed=0.003, seed=5)
    doc = solve(g, m, CalibrateConfig())
    assert doc["evidence"]["temporal_without_baseline"] == doc["evidence"]["temporal_matches"] > 0
    assert any("moved 3 mm" in w and "left out of the calibration" in w for w in doc["warnings"])
    assert not doc["decision"]["sees_depth"] and doc["decision"]["part"] == "depth-neutral"
    assert not doc["applied"] and doc["decision"]["depth_moved_group"].startswith("pair 3 ")


def test_a_moving_rig_sees_depth_and_corrects_everything():
    rng = np.random.default_rng(1)
    err = np.vstack([np.zeros(3), rng.normal(0, 0.17, (5, 3))])
    g, m, truth = rig_scene(err, frames=4, seed=1)
    doc = solve(g, m, CalibrateConfig())
    assert doc["decision"]["sees_depth"] and doc["applied"] and doc["summary"]["part"] == "all"
    assert doc["decision"]["chi2"] > doc["decision"]["chi2_threshold"]
    err = depth_errors(g, m, truth, doc)
    assert err["applied"] < 0.5 * err["given"]


def test_a_turn_that_moves_one_pair_of_depths_is_not_depth_neutral():
    """The depth check judges each ring pair: a yaw of camera 3 slides the matches of pairs 2
    and 3 along their epipolar lines (their depths move) and leaves the other four pairs' where
    they were, so the median over every match barely moves, but the check names the pair."""
    g, m, _ = rig_scene(None, frames=1, seed=3)
    edges = g.edges[g.kind == SPATIAL]
    x = np.zeros((len(m.ring), 3))
    assert depth_change(g, edges, x, CalibrateConfig())[0] == 0.0
    x[3, 1] = np.radians(0.2)  # about camera 3's y axis (down): a yaw
    moved, group = depth_change(g, edges, x, CalibrateConfig())
    assert group in (f"pair {k} ({m.pairs()[k][0]}-{m.pairs()[k][1]})" for k in (2, 3))
    assert moved > 3 * CalibrateConfig().neutral_tolerance
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.abs(
            np.log(
                edge_depths(g, edges, corrected_poses(g, x))
                / edge_depths(g, edges, g.world_from_cam)
            )
        )
    camera = g.camera[g.image[edges]]
    touched = np.any(camera == 3, axis=1)
    assert np.nanmedian(d) < 0.1 * np.nanmedian(d[touched])  # what one median over all would see


def test_positions_join_images_taken_from_one_place():
    g, m, truth = rig_scene(None, frames=3, speed=0.003, seed=0, n_points=600)
    pos = positions(g, tolerance=0.01)
    assert pos.max() + 1 == 6  # six cameras, three frames each at the same place
    assert np.all(pos[g.camera == 0] == pos[g.camera == 0][0])
    track = connected_tracks(g, np.ones(len(g.edges), bool))
    seen = distinct_positions(g, track, pos)
    cams = np.zeros(seen.shape, int)
    np.add.at(cams, track[track >= 0], 0)
    assert seen.max() <= 3  # a track spans at most three neighbouring cameras of the ring
    moved = temporal_baselines(g)
    assert (
        np.allclose(moved[g.kind == TEMPORAL], 0.003) and np.isnan(moved[g.kind == SPATIAL]).all()
    )


def test_edge_depths_are_the_true_depths_and_ignore_offsets_across_the_line():
    g, m, truth = rig_scene(None, frames=1, seed=1, noise_px=0.0, outliers=0.0, n_points=900)
    e = g.edges[g.kind == SPATIAL]
    X = truth["X"][truth["point_of_node"][e[:, 0]]]
    W = g.world_from_cam[g.image[e[:, 0]]]
    z_true = np.einsum("ej,ej->e", W[:, :3, 2], X - W[:, :3, 3])
    np.testing.assert_allclose(edge_depths(g, e, g.world_from_cam), z_true, rtol=1e-6)
    # Move each keypoint in b by 0.5 px across its epipolar line: the depth barely changes
    # (it would move a far point's plain midpoint by much more).
    F = _fundamental(g, g.world_from_cam, g.image[e[:, 0]], g.image[e[:, 1]])
    line = np.einsum("eij,ej->ei", F, np.concatenate([g.uv[e[:, 0]], np.ones((len(e), 1))], 1))
    normal = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    uv = g.uv.copy()
    uv[e[:, 1]] += 0.5 * normal
    import dataclasses

    z = edge_depths(dataclasses.replace(g, uv=uv), e, g.world_from_cam)
    assert np.median(np.abs(z / z_true - 1)) < 1e-3


def test_common_rotation_splits_a_rig_turn_from_per_camera_turns():
    rig = np.stack([m for m in np.repeat(np.eye(4)[None], 3, 0)])
    for c, yaw in enumerate([0.0, 120.0, 240.0]):
        rig[c, :3, :3] = Rotation.from_euler("z", yaw, degrees=True).as_matrix()
    turn = Rotation.from_rotvec(np.radians([0.0, 0.5, 0.0]))  # rig frame, 0.5 deg
    # In camera frames: R_c = rig_R_c^T Q rig_R_c, the same rig-frame turn for every camera.
    rotvec = np.stack(
        [
            (
                Rotation.from_matrix(r[:3, :3]).inv() * turn * Rotation.from_matrix(r[:3, :3])
            ).as_rotvec()
            for r in rig
        ]
    )
    out = common_rotation(rotvec, rig)
    assert out["common_deg"] == pytest.approx(0.5, abs=1e-9) and out["share"] == pytest.approx(
        1.0, abs=1e-9
    )
    assert max(out["per_camera_deg"]) < 1e-9
    lone = np.zeros((3, 3))
    lone[1] = np.radians([0.3, 0.0, 0.0])  # one camera alone
    out = common_rotation(lone, rig)
    assert out["common_deg"] == pytest.approx(0.1, abs=1e-3) and out["share"] == pytest.approx(
        1 / 3, abs=1e-3
    )


def test_a_pair_that_fits_worse_under_the_correction_is_flagged():
    from sfm_pseudo.calibration.report import pair_health

    g, m, truth = rig_scene(None, frames=1, seed=2)
    bogus = np.zeros((6, 3))
    bogus[3] = np.radians([0.4, 0.0, 0.0])  # camera 3 turned by a correction it did not need
    warnings: list[str] = []
    pairs = pair_health(g, m, bogus, None, CalibrateConfig(), warnings)
    # camera 3's two pairs
    assert [k for k, p in pairs.items() if k != "temporal" and p["worse"]] == ["2", "3"]
    assert sum("fits worse" in w and "not triangulated" in w for w in warnings) == 2
    assert not any(
        p["worse"]
        for k, p in pair_health(g, m, np.zeros((6, 3)), None, CalibrateConfig(), []).items()
        if k != "temporal"
    )


def _rig_turn(rotvec_rig_deg) -> np.ndarray:
    """(6, 3) camera-frame rotation vectors (degrees) of one rig-frame turn of the surround rig."""
    from sfm_pseudo.synthetic import rig_from_cam

    q = Rotation.from_rotvec(np.radians(rotvec_rig_deg))
    return np.degrees(
        np.stack(
            [
                (
                    Rotation.from_matrix(rig_from_cam(s)[:3, :3]).inv()
                    * q
                    * Rotation.from_matrix(rig_from_cam(s)[:3, :3])
                ).as_rotvec()
                for s in SURROUND
            ]
        )
    )


@pytest.mark.parametrize("case", ["rig rotation", "per-camera rotations", "trigger offsets"])
def test_the_model_that_explains_the_scene_is_named(case):
    """Three scenes, each with one kind of error: the verdict names it (the fewest parameters
    within 5% of the best held-out spread), and the rig rotation and trigger offsets are
    recovered."""
    from test_calibrate import _errors

    kw = {
        "rig rotation": {"errors_deg": _rig_turn([0.0, 0.4, 0.0])},
        "per-camera rotations": {"errors_deg": _errors(0.3, 1)},
        "trigger offsets": {
            "errors_deg": None,
            "trigger": np.array([0.0, 0.05, -0.04, 0.03, -0.05, 0.04]),
        },
    }[case]
    g, m, truth = rig_scene(frames=4, seed=1, **kw)
    doc = solve(g, m, CalibrateConfig())
    ex = doc["explained"]
    assert ex["verdict"] == case and ex["measured_on"] == "multi-view tracks"
    if case == "rig rotation":
        assert ex["models"][case]["degrees"] == pytest.approx(0.4, abs=0.03)
        assert ex["share"] > 0.95
    if case == "trigger offsets":
        dt = np.array(ex["models"][case]["dt_frames"])
        np.testing.assert_allclose(dt - dt[0], kw["trigger"] - kw["trigger"][0], atol=0.01)


def test_a_standing_rig_has_no_trigger_model():
    g, m, truth = rig_scene(None, frames=3, speed=0.003, seed=2)
    ex = solve(g, m, CalibrateConfig())["explained"]
    assert "trigger offsets" not in ex["models"] and ex["trigger offsets"].startswith("not fitted")


def test_a_rendered_stereo_pitch_is_found_and_applied_only_when_the_user_allows_it(tmp_path):
    """On rendered images the penalised depth-neutral fit of a 0.2 degree stereo pitch wanders
    along the weak common turn; the candidate is then the fit along its well-measured
    directions: the pitch itself. It moves the held-out depths that triangulate gives (the raw
    rays, which meet elsewhere once the pitch's vertical offset is gone) by 3-4 noise sigma,
    more than the default's half, so it is refused and said so; neutral_tolerance=5 applies it,
    and the depths get better than with the given calibration."""
    from sfm_pseudo.calibrate import calibrate
    from sfm_pseudo.config import EvalConfig
    from sfm_pseudo.evaluate_pseudo import evaluate_pseudo
    from sfm_pseudo.extract_matches import extract_matches
    from sfm_pseudo.manifest import load_manifest
    from sfm_pseudo.synthetic import Miscalibration, make_synthetic, read_truth, stereo_rig
    from sfm_pseudo.triangulate import triangulate

    manifest = make_synthetic(
        tmp_path / "scene",
        frames=1,
        size=(480, 288),
        seed=5,
        miscalib=Miscalibration(rotation_deg=0.2, axis=(1.0, 0.0, 0.0), seed=4, noise=2.0),
        rig=stereo_rig(0.3),
        ring_closed=False,
    )
    m = load_manifest(manifest, check_images=False)
    truth = read_truth(manifest)["T_rig_from_cam"]

    def relative(R: dict) -> Rotation:
        return R["LEFT"].inv() * R["RIGHT"]

    true = relative({n: Rotation.from_matrix(np.array(truth[n])[:3, :3]) for n in m.ring})
    docs, scores = {}, {}
    for name, tolerance in (("default", 0.5), ("tolerant", 5.0)):
        out = tmp_path / name
        extract_matches(manifest, out)
        cfg = CalibrateConfig(neutral_tolerance=tolerance)
        docs[name] = doc = json.loads(calibrate(manifest, out, cfg)[1].read_text())
        triangulate(manifest, out, calibration=cfg)
        scores[name] = evaluate_pseudo(manifest, out, EvalConfig(pictures=False))[2]
        assert doc["decision"]["candidate"] == "the fit along its well-measured directions"
        # the candidate's relative turn (applied or not) is the true one
        candidate = {
            n: Rotation.from_matrix(m.cameras[n].rig_from_cam[:3, :3])
            * Rotation.from_rotvec(doc["cameras"][n]["rotvec"])
            for n in m.ring
        }
        assert np.degrees((true.inv() * relative(candidate)).magnitude()) < 0.01
        assert 0.5 < doc["decision"]["depth_moved_sigma"] < 5.0
        assert doc["applied"] == (name == "tolerant")
    assert "moved the held-out depths" in " ".join(docs["default"]["warnings"])
    assert scores["tolerant"]["median_abs_rel"] < 0.5 * scores["default"]["median_abs_rel"]


def test_a_rig_whose_error_is_timing_keeps_its_rotations():
    """Exact rotations, cameras firing 0.06-0.17 frame periods off their stated times. A turn of
    each camera fits much of it: the held-out tracks prefer the turn (their sign test passes),
    and a reprojection-only rule would apply it. But per-camera trigger offsets explain the
    held-out tracks better with fewer parameters, so the turns would mimic a timing error: the
    given rotations are kept, and the warning says why."""
    rng = np.random.default_rng(2)
    trigger = rng.uniform(0.05, 0.2, 6) * rng.choice([-1, 1], 6)
    g, m, truth = rig_scene(None, frames=4, seed=2, trigger=trigger)
    doc = solve(g, m, CalibrateConfig())
    assert doc["explained"]["verdict"] == "trigger offsets"
    assert doc["decision"]["held_out_z"] > doc["decision"]["held_out_z_threshold"]
    assert not doc["applied"] and doc["decision"]["model"] == "trigger offsets"
    assert any("trigger offsets" in w for w in doc["warnings"])
    assert max(c["degrees"] for c in doc["cameras"].values()) > 0.5  # what was refused


def test_a_rolling_shutter_is_part_of_the_time_model():
    """Exact rotations, cameras firing off their times and reading their rows over a quarter of
    a frame period. Trigger offsets alone leave each image's rows at different times; the time
    model adjusts its offsets and one readout on the fit tracks' reprojection errors, recovers
    the readout, explains the held-out tracks better than per-camera turns, and the given
    rotations stay."""
    trigger = np.array([0.0, 0.08, -0.12, 0.1, -0.05, 0.15])
    g, m, truth = rig_scene(None, frames=4, seed=3, trigger=trigger, readout=0.25)
    doc = solve(g, m, CalibrateConfig())
    ex = doc["explained"]
    timing = ex["models"]["trigger offsets"]
    assert ex["verdict"] == "trigger offsets" and timing["parameters"] == 7
    assert timing["readout_frames"] == pytest.approx(0.25, abs=0.02)
    dt = np.array(timing["dt_frames"])  # a common offset moves nothing: compare differences
    np.testing.assert_allclose(dt - dt[0], trigger - trigger[0], atol=0.01)
    held = {k: v["held_out_spread_px"] for k, v in ex["models"].items()}
    assert held["trigger offsets"] < 0.8 * held["per-camera rotations"]
    assert not doc["applied"]
    # the offsets are applied (the held-out tracks prefer them), the readout is reported only
    assert doc["timing"]["applied"] and not doc["timing"]["readout_applied"]


def test_a_rotated_rig_is_not_explained_by_time():
    """The other way round: turned cameras on a global shutter. The time model, fitted with its
    readout, explains less than the turns, and the turns are applied."""
    from test_calibrate import _errors

    g, m, truth = rig_scene(_errors(0.3, 2), frames=4, seed=4)
    doc = solve(g, m, CalibrateConfig())
    ex = doc["explained"]
    assert ex["verdict"] == "per-camera rotations" and doc["applied"]
    held = {k: v["held_out_spread_px"] for k, v in ex["models"].items()}
    assert held["per-camera rotations"] < 0.8 * held["trigger offsets"]
    assert doc["timing"] == {"applied": False} and not doc["summary"]["timing_applied"]


def test_a_turn_that_moves_the_rig_s_depths_from_the_motion_s_is_refused(monkeypatch):
    """The guard that sees depth directly: on an exact rig that drives, a fit that came out as
    a 0.3-degree turn of each camera (forced here) moves the rig pairs' depths away from motion
    stereo's on the keypoints both see, which rest on the world poses alone: refused, and the
    warning says so before anything else."""
    from test_calibrate import _errors

    import sfm_pseudo.calibrate as stage

    g, m, truth = rig_scene(None, frames=4, seed=1)
    turn = np.radians(_errors(0.3, 3))
    real = stage.fit_rotations

    def forced(g, edges, cfg, reference=None):
        _, info, directions = real(g, edges, cfg, reference=reference)
        return turn, info, directions

    monkeypatch.setattr(stage, "fit_rotations", forced)
    monkeypatch.setattr(stage, "refine_tracks", lambda g, t, rotvec, *a, **k: (rotvec, {}))
    doc = solve(g, m, CalibrateConfig())
    assert doc["decision"]["rig_motion_apart"] and doc["decision"]["rig_motion_z"] < -3
    assert not doc["applied"]
    assert any("away from the car's motion" in w for w in doc["warnings"])


def test_the_true_turn_brings_the_rig_s_depths_to_the_motion_s():
    """The other way round: a rig turned 0.3 degrees; its fitted correction brings the two
    kinds together (z well above the threshold) and is applied."""
    from test_calibrate import _errors

    g, m, truth = rig_scene(_errors(0.3, 3), frames=4, seed=1)
    doc = solve(g, m, CalibrateConfig())
    assert doc["applied"] and not doc["decision"]["rig_motion_apart"]
    assert doc["decision"]["rig_motion_z"] > doc["decision"]["held_out_z_threshold"]
