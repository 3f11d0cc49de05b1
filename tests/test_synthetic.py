"""Synthetic renderer: determinism, GT depth against independent geometry, photo-consistency."""

from __future__ import annotations

import numpy as np

from sfm_pseudo import geometry as geo
from sfm_pseudo.gt import true_correspondences
from sfm_pseudo.images import read_image
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.synthetic import (
    SURROUND,
    intrinsics,
    make_world,
    render,
    rig_from_cam,
    world_from_rig,
)


def test_render_is_deterministic_and_seeded():
    spec = SURROUND[1]
    K, pose = intrinsics(spec, 160, 96), world_from_rig(0) @ rig_from_cam(spec)
    a = render(make_world(5), K, pose, 160, 96)
    b = render(make_world(5), K, pose, 160, 96)
    c = render(make_world(6), K, pose, 160, 96)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])


def test_gt_depth_never_below_ground_and_equal_on_visible_ground(pair_scene):
    """Independent truth: the ground plane z = 0 hit along each pixel ray, computed here."""
    m = load_manifest(pair_scene)
    fr = m.frames[1]
    for name, cam in m.cameras.items():
        depth = np.load(fr.depth[name])
        world_from_cam = fr.world_from_camera(cam)
        H, W = depth.shape
        v, u = np.mgrid[H // 2 : H, 0:W]
        uv = np.stack([u.ravel(), v.ravel()], 1).astype(float)
        rays = geo.pixel_rays(cam.K, uv) @ world_from_cam[:3, :3].T
        ground = -world_from_cam[2, 3] / rays[:, 2]  # depth (z_cam) where the ray meets z = 0
        d = depth[v.ravel(), u.ravel()]
        valid = (d > 0) & (ground > 0)
        assert np.all(d[valid] <= ground[valid] * (1 + 1e-5))  # nothing lies under the ground
        on_ground = np.isclose(d[valid], ground[valid], rtol=1e-5)
        assert on_ground.mean() > 0.3  # and much of the lower half is the ground itself


def test_true_correspondences_are_photo_consistent(surround_scene):
    """Where GT depth says two pixels see the same surface point, the images agree."""
    m = load_manifest(surround_scene)
    fr = m.frames[0]
    for src, dst in m.pairs():
        a, b = m.cameras[src], m.cameras[dst]
        uv_i, uv_j, vis = true_correspondences(
            a.K,
            b.K,
            m.cam_from_cam(fr, src=src, dst=dst),
            np.load(fr.depth[src]),
            np.load(fr.depth[dst]),
        )
        assert vis.mean() > 0.03, f"{src}-{dst}: overlap too small"
        img_i = read_image(fr.images[src], grayscale=True).astype(float)
        img_j = read_image(fr.images[dst], grayscale=True).astype(float)
        p, q = uv_i[vis].round().astype(int), uv_j[vis].round().astype(int)
        diff = np.abs(img_i[p[:, 1], p[:, 0]] - img_j[q[:, 1], q[:, 0]])
        unrelated = np.abs(img_i[p[:, 1], p[:, 0]] - np.roll(img_j[q[:, 1], q[:, 0]], 997))
        assert np.median(diff) < 8, f"{src}-{dst}"
        assert np.median(diff) < 0.35 * np.median(unrelated)


def test_masks_mark_ego_body_and_depth_is_invalid_there(surround_scene):
    m = load_manifest(surround_scene)
    back = m.cameras["CAM_BACK"]
    mask = read_image(back.mask, grayscale=True)
    assert set(np.unique(mask)) <= {0, 255} and (mask == 0).mean() > 0.05
    depth = np.load(m.frames[0].depth["CAM_BACK"])
    assert np.all(depth[mask == 0] == 0)
    front = read_image(m.cameras["CAM_FRONT"].mask, grayscale=True)
    assert np.all(front == 255)


def test_surround_rig_matches_the_brief():
    """Six cameras around the car, 60-85 degree fields of view (DDAD's side cameras have about
    85), 10-25 degree overlaps between neighbours."""
    yaws = np.array([s.yaw_deg for s in SURROUND])
    fovs = np.array([s.hfov_deg for s in SURROUND])
    assert np.all((fovs >= 60) & (fovs <= 85))
    for k in range(6):
        n = (k + 1) % 6
        gap = (yaws[n] - yaws[k] + 180) % 360 - 180
        overlap = fovs[k] / 2 + fovs[n] / 2 - abs(gap)
        assert 10 <= overlap <= 25
    assert len(set(fovs)) > 1  # front and side focal lengths differ
