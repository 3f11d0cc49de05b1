"""Motion stereo: points seen by one camera over frames, triangulated with the world poses.

Truth: the rendered depth of the synthetic surround scene; a car standing still (every frame
the same images and pose) has no baseline and must make none of them; the rig's own points
must be the same with and without them. The pairs across time (camera i at t, its neighbour at
t+1) add tracks that rest on the world poses too."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import write_variant
from sfm_pseudo.config import EXTRACT_PRESETS, ExtractConfig, RegionConfig, TriangulateConfig
from sfm_pseudo.evaluate_pseudo import gt_at
from sfm_pseudo.extract_matches import (
    detection_masks,
    extract_matches,
    motion_stereo,
    scene_regions,
)
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.triangulate import triangulate


def _observations(out, m) -> dict:
    """Per image (frame, camera): track, depth, uv; and per track the number of cameras."""
    obs, cams_of = {}, {}
    with h5py.File(out / m.scene / "pseudo_depth.h5") as f:
        for fr in m.frames:
            for name in m.ring:
                g = f[f"{fr.id}/{name}"]
                obs[(fr.id, name)] = {k: g[k][()] for k in ("track", "depth", "uv")}
                for t in np.unique(g["track"][()]):
                    cams_of.setdefault(int(t), set()).add(name)
    return obs, {t: len(c) for t, c in cams_of.items()}


def _rig_seen(obs: dict) -> set[int]:
    """The tracks that two cameras see at one time (their depth rests on the rig's baseline):
    a track that two cameras see only at different times rests on the world poses, as one
    camera's over frames does (a keypoint whose same-time partner the gates dropped leaves
    one)."""
    cams: dict = {}
    for (fid, name), o in obs.items():
        for t in np.unique(o["track"]):
            cams.setdefault((int(t), fid), set()).add(name)
    return {t for (t, _), c in cams.items() if len(c) >= 2}


@pytest.fixture(scope="module")
def no_cross(surround_scene, surround_pseudo, tmp_path_factory):
    """The surround scene with motion stereo but without the pairs across time: its output.
    The default's matches less their cross groups are what --no-cross-time writes (those
    groups are matched last, from the same features, and touch nothing else), at a fraction
    of an extraction's time."""
    out = tmp_path_factory.mktemp("no_cross")
    return _triangulated_without("cross", surround_scene, surround_pseudo, out, calibration=True)


def _triangulated_without(group: str, manifest, pseudo, out, *, calibration: bool = False) -> Path:
    """The matches of `pseudo` less every frame's `group` (and its calibration.json, if asked),
    triangulated into `out`: the output folder."""
    scene = load_manifest(manifest).scene
    (out / scene).mkdir()
    for name in ("matches.h5", "calibration.json") if calibration else ("matches.h5",):
        (out / scene / name).write_bytes((pseudo / scene / name).read_bytes())
    with h5py.File(out / scene / "matches.h5", "r+") as mf:
        for fid in list(mf):
            if isinstance(mf[fid], h5py.Group) and group in mf[fid]:
                del mf[fid][group]
    triangulate(manifest, out)
    return out


@pytest.fixture(scope="module")
def rig_only(surround_scene, no_cross, tmp_path_factory):
    """The same matches, triangulated without motion points."""
    out = tmp_path_factory.mktemp("rig_only")
    scene = load_manifest(surround_scene).scene
    (out / scene).mkdir()
    for name in ("matches.h5", "calibration.json"):
        (out / scene / name).write_bytes((no_cross / scene / name).read_bytes())
    triangulate(surround_scene, out, TriangulateConfig(motion_points=False))
    return out


def test_motion_points_cover_the_middles_at_the_rendered_depth(surround_scene, surround_pseudo):
    m = load_manifest(surround_scene)
    obs, n_cams = _observations(surround_pseudo, m)
    overlap = detection_masks(m, scene_regions(m, RegionConfig()))
    rel, outside, total = [], 0, 0
    for (fid, name), o in obs.items():
        motion = np.array([n_cams[int(t)] == 1 for t in o["track"]], bool)
        fr = next(fr for fr in m.frames if fr.id == fid)
        gt = gt_at(np.load(fr.depth[name]), o["uv"][motion], 0)
        ok = np.isfinite(gt) & (gt > 0)
        rel.append(np.abs(o["depth"][motion][ok] / gt[ok] - 1))
        px = np.round(o["uv"][motion]).astype(int)
        inside = overlap[name][px[:, 1].clip(0, 383), px[:, 0].clip(0, 639)]
        outside += int((~inside).sum())
        total += int(motion.sum())
    rel = np.concatenate(rel)
    assert total >= 2000
    assert outside >= 0.3 * total  # where no neighbour sees: what the rig alone cannot give
    assert np.median(rel) <= 0.005
    assert np.mean(rel > 0.1) <= 0.01


def test_motion_points_add_and_never_change_the_rigs(surround_scene, no_cross, rig_only):
    """--set motion_points=false keeps exactly the tracks two cameras see at one time, and the
    motion points leave those tracks' observations and depths as they were."""
    m = load_manifest(surround_scene)
    full, _ = _observations(no_cross, m)
    rig, _ = _observations(rig_only, m)
    assert set(np.concatenate([o["track"] for o in rig.values()]).tolist()) == _rig_seen(rig)
    seen = _rig_seen(full)
    gained = 0
    for key, o in full.items():
        spatial = np.isin(o["track"], list(seen))
        order = np.lexsort(o["uv"][spatial].T)
        mine = np.lexsort(rig[key]["uv"].T)
        np.testing.assert_array_equal(o["uv"][spatial][order], rig[key]["uv"][mine])
        np.testing.assert_array_equal(o["depth"][spatial][order], rig[key]["depth"][mine])
        gained += int((~spatial).sum())
    assert gained > 0


def test_pairs_across_time_add_points_at_the_rendered_depth(
    surround_scene, surround_pseudo, no_cross
):
    """Camera i at t against its neighbour at t+1: tracks that two cameras see only at
    different times, at the rendered depth and within the motion points' sigma bound, and more
    points than without them at no worse an error."""
    m = load_manifest(surround_scene)
    with h5py.File(surround_pseudo / m.scene / "matches.h5") as mf:
        cross = [
            f"{fr.id}/cross/{k}{r}" for fr in m.frames[:-1] for k in range(6) for r in ("", "r")
        ]
        # every group matched (the narrowest, front-right at t to front at t+1, has 16-63);
        # what they add is judged below
        counts = [len(mf[key]["matches"]) for key in cross]
        assert min(counts) >= 10 and sum(counts) >= 5000, dict(zip(cross, counts))
        assert not any("cross" in mf[fr.id] for fr in m.frames[-1:])  # no next frame
    scores = {}
    for name, out in (("cross", surround_pseudo), ("none", no_cross)):
        obs, _ = _observations(out, m)
        frames_of, rel, sigma = {}, [], []
        with h5py.File(out / m.scene / "pseudo_depth.h5") as f:
            for (fid, cam), o in obs.items():
                fr = next(fr for fr in m.frames if fr.id == fid)
                gt = gt_at(np.load(fr.depth[cam]), o["uv"], 0)
                rel.append(np.abs(o["depth"] / np.where(gt > 0, gt, np.nan) - 1))
                sigma.append(f[f"{fid}/{cam}/sigma"][()] / o["depth"])
                for t in o["track"]:
                    frames_of.setdefault(int(t), set()).add((fid, cam))
        tracks = np.concatenate([o["track"] for o in obs.values()])
        rel, sigma = np.concatenate(rel), np.concatenate(sigma)
        # two cameras, never at one frame
        only_across = np.array(
            [
                len({c for _, c in v}) == 2 and len({f for f, _ in v}) == len(v)
                for v in (frames_of[int(t)] for t in tracks)
            ]
        )
        scores[name] = (len(rel), np.nanmedian(rel), only_across, rel, sigma)
    n, med, across, rel, sigma = scores["cross"]
    assert across.sum() >= 300
    assert np.nanmedian(rel[across]) <= 0.005
    assert np.all(sigma[across] <= TriangulateConfig().motion_max_rel_sigma + 1e-6)
    assert n >= 1.03 * scores["none"][0] and med <= 1.1 * scores["none"][1]


def test_a_car_standing_still_makes_no_motion_points(surround_scene, tmp_path):
    def stand(doc):
        first = doc["frames"][0]
        for fr in doc["frames"][1:]:
            for k, v in first.items():
                if k not in ("id", "timestamp"):
                    fr[k] = v

    manifest = write_variant(surround_scene, tmp_path, stand)
    extract_matches(manifest, tmp_path / "out")
    _, _, stats = triangulate(manifest, tmp_path / "out")
    m = load_manifest(manifest)
    obs, n_cams = _observations(tmp_path / "out", m)
    assert stats["motion_tracks"] == 0
    assert min(n_cams.values()) >= 2
    assert stats["tracks"] >= 1000  # the rig's points stand
    # no baseline, no motion stereo matching: only the rig's keypoints are matched over time,
    # with the next frame only (what the frame after would add is the same chain again)
    with h5py.File(tmp_path / "out" / m.scene / "matches.h5") as mf:
        groups = list(_temporal_groups(mf))
        assert groups and all(g["tracked"][()].all() for g in groups)
        assert all(g.parent.name.endswith("/temporal") for g in groups)
        assert not any("cross" in mf[fr.id] for fr in m.frames)  # the pairs at t again


def test_motion_stereo_needs_temporal_matches_and_world_poses(surround_scene, tmp_path):
    m = load_manifest(surround_scene)
    assert motion_stereo(m, ExtractConfig())
    assert not motion_stereo(m, ExtractConfig(motion=False))
    assert not motion_stereo(m, ExtractConfig(temporal=False))
    assert not motion_stereo(m, EXTRACT_PRESETS["paper"])

    def one_frame(doc):
        doc["frames"] = doc["frames"][:1]

    assert not motion_stereo(
        load_manifest(write_variant(surround_scene, tmp_path, one_frame)), ExtractConfig()
    )

    def no_poses(doc):
        for fr in doc["frames"]:
            fr.pop("T_world_from_rig", None)
            fr.pop("T_world_from_cam", None)

    assert not motion_stereo(
        load_manifest(write_variant(surround_scene, tmp_path, no_poses, "np.json")), ExtractConfig()
    )


def test_whole_image_detection_is_the_occlusion_mask(surround_scene):
    m = load_manifest(surround_scene)
    regions = scene_regions(m, RegionConfig())
    overlap, whole = detection_masks(m, regions), detection_masks(m, regions, whole=True)
    for name in m.ring:
        assert whole[name].sum() > overlap[name].sum()
        assert np.all(whole[name] >= overlap[name])  # a superset, within the same mask


def test_calibration_reads_only_the_rigs_evidence(surround_scene, surround_pseudo):
    from sfm_pseudo.tracks import CROSS, SPATIAL, TEMPORAL, load_graph

    m = load_manifest(surround_scene)
    with h5py.File(surround_pseudo / m.scene / "matches.h5") as mf:
        every, rig = load_graph(mf, m), load_graph(mf, m, motion=False)
        tracked = sum(int(g["tracked"][()].sum()) for g in _temporal_groups(mf))
        total = sum(len(g["tracked"]) for g in _temporal_groups(mf))
    assert (rig.kind == TEMPORAL).sum() <= tracked < total
    assert (every.kind == TEMPORAL).sum() > (rig.kind == TEMPORAL).sum()
    assert ((every.kind == SPATIAL).sum()) == ((rig.kind == SPATIAL).sum())
    # the pairs across time rest on the world poses: not the calibration's evidence
    assert (every.kind == CROSS).sum() > 0 == (rig.kind == CROSS).sum()
    cal = json.loads((surround_pseudo / m.scene / "calibration.json").read_text())
    assert cal["evidence"]["temporal_matches"] == int((rig.kind == TEMPORAL).sum())


def _temporal_groups(mf):
    """Every camera's matches with itself at a later frame, whatever the gap."""
    from sfm_pseudo.cache import temporal_gap

    for fid in mf:
        if isinstance(mf[fid], h5py.Group):
            for group in filter(temporal_gap, mf[fid]):
                yield from (mf[fid][group][c] for c in mf[fid][group])


def test_motion_sigma_bound_is_checked():
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="motion_max_rel_sigma"):
            TriangulateConfig(motion_max_rel_sigma=bad)
    assert (
        dataclasses.replace(TriangulateConfig(), motion_max_rel_sigma=1.0).motion_max_rel_sigma == 1
    )


def test_evaluate_pseudo_scores_motion_points_apart(surround_scene, surround_pseudo, tmp_path):
    import shutil

    from sfm_pseudo.config import EvalConfig
    from sfm_pseudo.evaluate_pseudo import ACROSS, MOTION, MULTI_VIEW, RIG, evaluate_pseudo

    m = load_manifest(surround_scene)
    out = tmp_path / "out"
    shutil.copytree(surround_pseudo / m.scene, out / m.scene)
    _, path, _ = evaluate_pseudo(surround_scene, out, EvalConfig(pictures=False))
    pairs = json.loads(path.read_text())["pairs"]
    obs, n_cams = _observations(out, m)
    motion = sum(sum(n_cams[int(t)] == 1 for t in o["track"]) for o in obs.values())
    with h5py.File(out / m.scene / "pseudo_depth.h5") as f:
        assert sum(v == 1 for v in n_cams.values()) == json.loads(f.attrs["stats"])["motion_tracks"]
    assert pairs[MOTION]["points"] == motion > 0
    total = sum(len(o["track"]) for o in obs.values())
    two_view = sum(v["points"] for k, v in pairs.items() if k not in (MOTION, MULTI_VIEW, ACROSS))
    assert pairs[ACROSS]["points"] > 0  # the pairs across time: apart from the rig's pairs
    # how honest each kind's sigma is: the rendered scene's matches are better than the 0.5 px
    # that sigma assumes
    assert all(0 < pairs[k]["error_over_sigma"] < 0.674 for k in (MULTI_VIEW, MOTION, ACROSS))
    # the kinds: the rig's points pooled, then the two that rest on the poses; all of the scene's
    kinds = json.loads(path.read_text())["kinds"]
    assert list(kinds) == [RIG, MOTION, ACROSS]
    assert kinds[RIG]["points"] == two_view + pairs[MULTI_VIEW]["points"]
    assert sum(k["points"] for k in kinds.values()) == total
    rig_median = kinds[RIG]["median_abs_rel"]
    rows = [pairs[k]["median_abs_rel"] for k in pairs if k not in (MOTION, ACROSS)]
    assert min(rows) <= rig_median <= max(rows)
    assert two_view + pairs[MULTI_VIEW]["points"] + motion + pairs[ACROSS]["points"] == total


@pytest.fixture(scope="module")
def next_frame_only(surround_scene, surround_pseudo, tmp_path_factory):
    """The default's matches less the groups two frames ahead (what --set temporal_window=1
    writes: each gap is matched on its own), triangulated."""
    out = tmp_path_factory.mktemp("next_frame_only")
    return _triangulated_without("temporal2", surround_scene, surround_pseudo, out)


def test_each_camera_is_matched_two_frames_ahead_at_the_rendered_depth(
    surround_scene, surround_pseudo
):
    """temporal_window=2 (default): frame t against t+2 too, true matches (the rendered depth at
    t carried by the world poses lands on the keypoint at t+2), loaded as temporal edges."""
    from sfm_pseudo.cache import temporal_key
    from sfm_pseudo.geometry import relative_pose
    from sfm_pseudo.gt import true_correspondences
    from sfm_pseudo.tracks import TEMPORAL, load_graph

    m = load_manifest(surround_scene)
    f0, f2 = m.frames[0], m.frames[2]
    with h5py.File(surround_pseudo / m.scene / "matches.h5") as mf:
        assert not any("temporal2" in mf[fr.id] for fr in m.frames[1:])  # no frame 3
        for name in m.ring:
            g, cam = mf[temporal_key(f0.id, name, 2)], m.cameras[name]
            assert g.attrs["next"] == f2.id
            idx = g["matches"][()][g["inlier"][()]]
            uv0 = mf[f"{f0.id}/{name}/keypoints"][()][idx[:, 0]]
            uv2 = mf[f"{f2.id}/{name}/keypoints"][()][idx[:, 1]]
            T = relative_pose(f0.world_from_camera(cam), f2.world_from_camera(cam))
            _, there, visible = true_correspondences(
                cam.K, cam.K, T, np.load(f0.depth[name]), np.load(f2.depth[name]), uv_i=uv0
            )
            true = visible & (np.linalg.norm(there - uv2, axis=1) < 1.5)
            assert len(idx) >= 300 and true.mean() >= 0.9, (name, len(idx), true.mean())
        graph = load_graph(mf, m)
    far = (graph.kind == TEMPORAL) & (np.ptp(graph.frame[graph.image[graph.edges]], 1) == 2)
    assert set(graph.camera[graph.image[graph.edges[far, 0]]]) == set(range(len(m.ring)))


def test_matches_two_frames_ahead_add_points_at_no_worse_error(
    surround_scene, surround_pseudo, next_frame_only
):
    scores = {}
    for name, out in (("window 2", surround_pseudo), ("window 1", next_frame_only)):
        m = load_manifest(surround_scene)
        obs, _ = _observations(out, m)
        rel = []
        for (fid, cam), o in obs.items():
            fr = next(fr for fr in m.frames if fr.id == fid)
            gt = gt_at(np.load(fr.depth[cam]), o["uv"], 0)
            rel.append(np.abs(o["depth"] / np.where(gt > 0, gt, np.nan) - 1))
        rel = np.concatenate(rel)
        scores[name] = (len(rel), np.nanmedian(rel))
    (n, med), (n1, med1) = scores["window 2"], scores["window 1"]
    assert n >= 1.03 * n1 and med <= 1.1 * med1, scores


def test_the_motion_bound_holds_for_each_depth_written(surround_scene, surround_pseudo):
    """A track whose depth rests on the world poses keeps the images where its sigma / depth
    meets motion_max_rel_sigma and only those; the rig's tracks keep every view."""
    m = load_manifest(surround_scene)
    obs, _ = _observations(surround_pseudo, m)
    seen = _rig_seen(obs)
    parts = {k: [] for k in ("track", "sigma", "depth", "views", "rel")}
    with h5py.File(surround_pseudo / m.scene / "pseudo_depth.h5") as f:
        for (fid, cam), o in obs.items():
            fr = next(fr for fr in m.frames if fr.id == fid)
            for k in ("track", "sigma", "depth", "views"):
                parts[k].append(f[f"{fid}/{cam}/{k}"][()])
            gt = gt_at(np.load(fr.depth[cam]), o["uv"], 0)
            parts["rel"].append(np.abs(o["depth"] / np.where(gt > 0, gt, np.nan) - 1))
    track, sigma, depth, views, rel = (np.concatenate(parts[k]) for k in parts)
    posed = ~np.isin(track, list(seen))
    assert np.all(sigma[posed] <= TriangulateConfig().motion_max_rel_sigma * depth[posed] + 1e-6)
    partial = np.bincount(track)[track] < views
    assert not partial[~posed].any()
    assert partial.sum() >= 100 and np.nanmedian(rel[partial]) <= 0.005
