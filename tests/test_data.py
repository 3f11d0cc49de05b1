"""SurroundDataset: sample contents against the manifest and the caches, workers, augmentation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from depth_train.data import DataConfig, SurroundDataset
from depth_train.losses import sparse_depth_loss
from sfm_pseudo.manifest import load_manifest


def test_sample_contents(surround_scene, surround_pseudo):
    ds = SurroundDataset(
        [surround_scene], pseudo_dir=surround_pseudo, cfg=DataConfig(height=96, width=160)
    )
    assert len(ds) == 1  # three frames: only the middle one has both temporal neighbours
    s = ds[0]
    assert s["images"].shape == s["prev"].shape == s["next"].shape == (6, 3, 96, 160)
    m = load_manifest(surround_scene)
    np.testing.assert_allclose(s["K"][0, 0, 0].item(), m.cameras[m.ring[0]].K[0, 0] / 4, rtol=1e-6)
    assert s["neighbours"][0].tolist() == [5, 1] and s["nbr_valid"].all()
    R = ds.rotations[0]  # the scene calibration's rotations (identity where it was refused)
    world = [m.frames[1].world_from_camera(m.cameras[c]) for c in m.ring]
    for k in (0, 1):
        world[k][:3, :3] = world[k][:3, :3] @ R[k]
    np.testing.assert_allclose(
        s["nbr_from_cam"][0, 1].numpy(), np.linalg.inv(world[1]) @ world[0], atol=1e-6
    )
    assert s["masks"].shape == (6, 1, 96, 160) and not s["masks"][3].all() and s["masks"][0].all()
    assert s["pseudo_weight"].sum(1).min() > 50


def test_rescaled_pseudo_points_match_the_gt_depth_at_training_size(
    surround_scene, surround_pseudo
):
    """uv rescaled to 160x96 still lands where the dense GT (resized alike) has that depth."""
    import cv2

    ds = SurroundDataset(
        [surround_scene], pseudo_dir=surround_pseudo, cfg=DataConfig(height=96, width=160)
    )
    s = ds[0]
    m = load_manifest(surround_scene)
    for k, cam in enumerate(m.ring):
        gt = np.load(m.frames[1].depth[cam])
        small = torch.from_numpy(cv2.resize(gt, (160, 96), interpolation=cv2.INTER_NEAREST))[
            None, None
        ]
        w = s["pseudo_weight"][k : k + 1] * (
            small[0, 0][
                s["pseudo_uv"][k, :, 1].round().long().clamp(0, 95),
                s["pseudo_uv"][k, :, 0].round().long().clamp(0, 159),
            ]
            > 0
        )
        err = sparse_depth_loss(
            small.float(), s["pseudo_uv"][k : k + 1], s["pseudo_depth"][k : k + 1], w
        )
        assert err / (s["pseudo_depth"][k][w[0] > 0].mean()) < 0.1, cam


def test_workers_and_augmentation(surround_scene, surround_pseudo):
    ds = SurroundDataset(
        [surround_scene],
        pseudo_dir=surround_pseudo,
        cfg=DataConfig(height=64, width=96, jitter=1.0),
    )
    loader = torch.utils.data.DataLoader(ds, batch_size=1, num_workers=2)
    a = next(iter(loader))
    b = ds[0]
    # deterministic per sample, in any process
    torch.testing.assert_close(a["images_aug"][0], b["images_aug"])
    plain = SurroundDataset(
        [surround_scene], pseudo_dir=surround_pseudo, cfg=DataConfig(height=64, width=96)
    )[0]
    # the loss images stay clean; only the networks' input is jittered
    for k in ("images", "prev", "next"):
        torch.testing.assert_close(b[k], plain[k])
        torch.testing.assert_close(plain[f"{k}_aug"], plain[k])
    ratio = (b["images_aug"] + 1e-3) / (plain["images"] + 1e-3)
    assert not torch.allclose(b["images_aug"], plain["images"])
    # The same colour change for every view: per-view mean ratios agree. With probability 0.5
    # about half the samples are jittered.
    half = SurroundDataset(
        [surround_scene],
        pseudo_dir=surround_pseudo,
        cfg=DataConfig(height=64, width=96, jitter=0.5),
    )
    drawn = [half._jitter(i) is not None for i in range(200)]
    assert 70 < sum(drawn) < 130
    per_view = ratio.mean((1, 2, 3))
    assert per_view.std() < 0.05 * per_view.mean()


def test_missing_cache_is_named(surround_scene, tmp_path):
    from sfm_pseudo.errors import CacheError

    with pytest.raises(CacheError, match="pseudo_depth.h5"):
        SurroundDataset([surround_scene], pseudo_dir=tmp_path)


def test_open_chain_neighbours_come_from_the_manifest_pairs(surround_scene, tmp_path):
    from conftest import write_variant
    from depth_train.data import ring_neighbours

    closed = load_manifest(surround_scene)
    nbrs, valid = ring_neighbours(closed)
    assert nbrs.tolist() == [[(k - 1) % 6, (k + 1) % 6] for k in range(6)] and valid.all()

    def open_chain(doc):
        doc["ring_closed"] = False

    m = load_manifest(write_variant(surround_scene, tmp_path, open_chain), check_images=False)
    nbrs, valid = ring_neighbours(m)
    # 0 - 1 - 2 - 3 - 4 - 5 without the closing pair 5 - 0: the ends have one neighbour each.
    assert (
        valid[0].tolist() == [False, True]
        and valid[5].tolist() == [True, False]
        and valid[1:5].all()
    )
    assert nbrs[0].tolist() == [0, 1] and nbrs[5].tolist() == [4, 5]


def test_the_scene_calibration_refines_the_extrinsics(surround_scene, surround_pseudo, tmp_path):
    import json
    import shutil

    from scipy.spatial.transform import Rotation

    from sfm_pseudo.cache import calibration_path

    m = load_manifest(surround_scene)
    cal = tmp_path / m.scene / "calibration.json"
    cal.parent.mkdir(parents=True)
    shutil.copy(calibration_path(surround_pseudo, m.scene), cal)
    doc = json.loads(cal.read_text())
    doc["applied"] = True
    rotvec = np.radians([0.0, 0.5, 0.0])
    for name in m.ring:
        doc["cameras"][name]["rotvec"] = rotvec.tolist() if name == m.ring[2] else [0.0, 0.0, 0.0]
    cal.write_text(json.dumps(doc))
    ds = SurroundDataset(
        [surround_scene],
        pseudo_dir=surround_pseudo,
        calibration_dir=tmp_path,
        cfg=DataConfig(height=64, width=96),
    )
    s = ds[0]
    want = m.cameras[m.ring[2]].rig_from_cam.copy()
    want[:3, :3] = want[:3, :3] @ Rotation.from_rotvec(rotvec).as_matrix()
    np.testing.assert_allclose(s["rig_from_cam"][2].numpy(), want, atol=1e-6)
    np.testing.assert_allclose(
        s["rig_from_cam"][1].numpy(), m.cameras[m.ring[1]].rig_from_cam, atol=1e-6
    )
    # The spatial pose into the re-oriented neighbour turns by the same 0.5 degrees.
    turned = Rotation.from_matrix(
        s["nbr_from_cam"][1, 1, :3, :3].double().numpy()
        @ m.cam_from_cam(m.frames[1], src=m.ring[1], dst=m.ring[2])[:3, :3].T
    ).magnitude()
    assert np.degrees(turned) == pytest.approx(0.5, abs=1e-3)


def test_pseudo_depth_of_another_manifest_is_refused(surround_scene, surround_pseudo, tmp_path):
    from conftest import write_variant
    from sfm_pseudo.errors import CacheError

    def edit(doc):
        doc["frames"][0]["timestamp"] = 123.0  # same scene name, another manifest

    with pytest.raises(CacheError, match="manifest_sha256"):
        SurroundDataset([write_variant(surround_scene, tmp_path, edit)], pseudo_dir=surround_pseudo)


def test_track_partners_are_where_the_true_motion_moves_the_pseudo_points(
    surround_scene, surround_pseudo
):
    """Each pseudo point with a track seen by the same camera at t-1 / t+1: lifted at its pseudo
    depth, moved by the true motion and projected, it lands on its partner (within a pixel at
    160x96), so the track loss is zero at the true motion."""
    from depth_train.losses import track_loss

    s = SurroundDataset(
        [surround_scene], pseudo_dir=surround_pseudo, cfg=DataConfig(height=96, width=160)
    )[0]
    assert (
        s["track_weight"].sum() > 300 and (s["track_weight"] <= s["pseudo_weight"][:, None]).all()
    )
    for side, key in enumerate(("prev_from_cam", "next_from_cam")):
        w = s["track_weight"][:, side]
        K, T = s["K"], s[key]
        rays = (
            torch.linalg.inv(K)
            @ torch.cat([s["pseudo_uv"], torch.ones_like(s["pseudo_uv"][..., :1])], -1).mT
        )
        X = T[:, :3, :3] @ (rays * s["pseudo_depth"][:, None]) + T[:, :3, 3:]
        uv = (K @ (X / X[:, 2:3]))[:, :2].mT
        err = (uv - s["track_uv"][:, side]).norm(dim=-1)[w > 0]
        assert err.median() < 0.3 and (err < 1.0).float().mean() > 0.95, (
            key,
            err.median(),
            err.max(),
        )
        at_truth = track_loss(
            s["pseudo_uv"], s["pseudo_depth"], K, T, s["track_uv"][:, side], w, width=160
        )
        ident = track_loss(
            s["pseudo_uv"],
            s["pseudo_depth"],
            K,
            torch.eye(4).expand_as(T),
            s["track_uv"][:, side],
            w,
            width=160,
        )
        # 0.002 x 160 px: a third of a pixel
        assert at_truth < 0.002 < 0.01 < ident, (at_truth, ident)
