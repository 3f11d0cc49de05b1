"""Synthetic renderer: determinism, GT depth against independent geometry, photo-consistency."""

from __future__ import annotations

import numpy as np
import pytest

from sfm_pseudo import geometry as geo
from sfm_pseudo.gt import true_correspondences
from sfm_pseudo.images import read_image
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.street import make_world, render
from sfm_pseudo.synthetic import SURROUND, intrinsics, rig_from_cam, world_from_rig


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


# --- rendering through a lens ----------------------------------------------------------------


def _through_lens(model: str, coeffs, hfov: float = 82.0, size=(320, 192), zoom: int = 3):
    """One camera of the surround rig rendered through a lens and as a pinhole of the same hfov,
    at the same pose (zoom x the size): (lens, rgb, depth, pinhole K, rgb, depth)."""
    from sfm_pseudo.camera_models import FISHEYE, Lens
    from sfm_pseudo.street import render
    from sfm_pseudo.synthetic import CameraSpec, intrinsics, rig_from_cam, world_from_rig

    world = make_world(3)
    spec = CameraSpec("CAM", 60.0, hfov, (0.9, 0.7, 1.55))
    pose = world_from_rig(1) @ rig_from_cam(spec)
    K = intrinsics(spec, *size, fisheye=model in FISHEYE, xi=coeffs[0] if model == "MEI" else 0.0)
    lens = Lens(K=K, width=size[0], height=size[1], model=model, coeffs=np.array(coeffs))
    rgb, depth, _ = render(world, K, pose, *size, lens=lens)
    wide = CameraSpec("CAM", 60.0, min(hfov, 150.0), (0, 0, 0))
    K0 = intrinsics(wide, zoom * size[0], zoom * size[1])
    rgb0, depth0, _ = render(world, K0, pose, zoom * size[0], zoom * size[1])
    return lens, rgb, depth, K0, rgb0, depth0


def _seen_by_the_pinhole(lens, depth, K0, shape0):
    """Each valid pixel of the lens image, moved to its 3D point and projected into the pinhole
    image: (lens pixel rows, cols, pinhole rows, cols, z)."""
    v, u = np.nonzero(depth > 0)
    rays = lens.unproject(np.stack([u, v], 1).astype(float))
    X = rays * (depth[v, u] / rays[:, 2])[:, None]
    uv0 = (X / X[:, 2:]) @ K0.T
    r0, c0 = np.round(uv0[:, 1]).astype(int), np.round(uv0[:, 0]).astype(int)
    inside = (r0 >= 0) & (r0 < shape0[0]) & (c0 >= 0) & (c0 < shape0[1])
    return v[inside], u[inside], r0[inside], c0[inside], X[inside, 2]


def test_a_lens_render_sees_what_a_pinhole_sees_at_the_same_rays():
    """Barrel distortion (the issue's OPENCV lens): every pixel's depth, moved to 3D through
    the lens and projected into a pinhole render of the same pose, meets the pinhole's depth
    and colour there (an independent path: the pinhole's rays are K^-1 of its pixels)."""
    lens, rgb, depth, K0, rgb0, depth0 = _through_lens("OPENCV", [-0.3, 0.1, 1e-3, 1e-3])
    v, u, r0, c0, z = _seen_by_the_pinhole(lens, depth, K0, depth0.shape)
    assert len(z) > 0.5 * depth.size
    ok = depth0[r0, c0] > 0
    rel = np.abs(depth0[r0, c0][ok] / z[ok] - 1)
    assert np.median(rel) < 0.005 and np.mean(rel < 0.02) > 0.95  # edges round differently
    # colours at the same texture footprint: the pinhole at the lens's K and size, near the
    # centre, where the lens scales the image by less than 3%
    lens, rgb, depth, K0, rgb0, depth0 = _through_lens("OPENCV", [-0.3, 0.1, 1e-3, 1e-3], zoom=1)
    v, u, r0, c0, z = _seen_by_the_pinhole(lens, depth, K0, depth0.shape)
    centre = np.hypot(u - K0[0, 2], v - K0[1, 2]) < 0.2 * K0[0, 0]
    diff = np.abs(rgb[v, u].astype(int) - rgb0[r0, c0].astype(int)).mean(1)[centre]
    assert centre.sum() > 1000 and np.median(diff) < 4  # grey levels


def test_barrel_distortion_shows_more_than_the_pinhole_of_its_k():
    lens, _, depth, _, _, _ = _through_lens("OPENCV", [-0.3, 0.1, 1e-3, 1e-3])
    edge = lens.unproject(np.array([[-0.5, 95.5]]))[0]
    assert np.degrees(np.arctan2(-edge[0], edge[2])) > 41 + 5  # hfov 82: 41 deg through K


@pytest.mark.parametrize(
    "model, coeffs",
    [("OPENCV_FISHEYE", [0.05, 0.01, 0.0, 0.0]), ("MEI", [1.2, -0.05, 0.0, 0.0, 0.0])],
)
def test_a_190_degree_fisheye_sees_behind_its_image_plane(model, coeffs):
    """Kannala-Brandt and the unified model at 190 degrees: rays past 90 degrees from the axis
    see the street (no z-depth: 0 there), and within 90 degrees the depths agree with a pinhole
    render."""
    lens, rgb, depth, K0, rgb0, depth0 = _through_lens(model, coeffs, hfov=190.0, size=(256, 256))
    v, u = np.mgrid[: depth.shape[0], : depth.shape[1]]
    rays = lens.unproject(np.stack([u.ravel(), v.ravel()], 1).astype(float))
    behind = (rays[:, 2] <= 0).reshape(depth.shape)
    assert behind.mean() > 0.05
    assert (depth[behind] == 0).all()
    assert rgb[behind].std() > 10  # not one flat colour: the street beyond 90 degrees
    v, u, r0, c0, z = _seen_by_the_pinhole(lens, depth, K0, depth0.shape)
    ok = depth0[r0, c0] > 0
    assert ok.sum() > 1000
    assert np.median(np.abs(depth0[r0, c0][ok] / z[ok] - 1)) < 0.005


def test_make_synthetic_writes_the_lens_into_the_manifest(tmp_path):
    from click.testing import CliRunner

    from cli import main

    res = CliRunner().invoke(
        main,
        [
            "make-synthetic",
            str(tmp_path / "s"),
            "--cameras",
            "4",
            "--frames",
            "1",
            "--size",
            "160x128",
            "--hfov",
            "190",
            "--distortion",
            "OPENCV_FISHEYE:0,0,0,0",
        ],
    )
    assert res.exit_code == 0, res.output
    m = load_manifest(tmp_path / "s" / "manifest.json")
    lens = m.cameras[m.ring[0]].lens
    assert lens.model == "OPENCV_FISHEYE" and list(lens.coeffs) == [0.0, 0.0, 0.0, 0.0]
    assert not lens.is_pinhole  # equidistant: the image's edge is 95 degrees from the axis
    assert lens.unproject(np.array([[-0.5, 63.5]]))[0] @ [0, 0, 1] < 0
    bad = CliRunner().invoke(
        main, ["make-synthetic", str(tmp_path / "t"), "--distortion", "OPENCV:-2,0,0,0"]
    )
    assert bad.exit_code == 2 and "not monotonic over the image" in bad.output
    assert not (tmp_path / "t" / "manifest.json").exists()


def test_a_rolling_shutter_reads_each_row_where_the_rig_was_then(tmp_path):
    """The rig drives 1 m a frame period (10 m/s). With a readout of 30 ms (0.3 periods) each
    band of rows is read from where the rig was then: lifted with that pose, the top rows'
    depths are points of the world that a global-shutter image of the middle row's time sees
    (its depth where they reproject); lifted with the middle row's pose they are not (they are
    15 cm off along the drive)."""
    import json

    from sfm_pseudo.synthetic import FRAME_DT, SHUTTER_ROWS, Miscalibration, make_synthetic

    size, readout_ms = (160, 96), 30.0
    still = make_synthetic(tmp_path / "g", cameras=6, frames=1, size=size, seed=1)
    rolling = make_synthetic(
        tmp_path / "r",
        cameras=6,
        frames=1,
        size=size,
        seed=1,
        miscalib=Miscalibration(readout_ms=readout_ms),
    )
    doc = json.loads(still.read_text())
    front = doc["ring"][0]
    K = np.array(doc["cameras"][front]["K"])
    rig = np.array(doc["cameras"][front]["T_rig_from_cam"])
    z_g = np.load(still.parent / "depth" / front / "000000.npy")
    z_r = np.load(rolling.parent / "depth" / front / "000000.npy")
    W, H = size
    still_pose = world_from_rig(0) @ rig

    def disagreement(rows: slice, pose: np.ndarray) -> float:
        """|Median relative depth gap| of the rows' points, lifted at `pose`, in the still image."""
        v, u = np.mgrid[rows, 0:W]
        z = z_r[rows].ravel()
        ok = (z > 0) & (z < 60)
        uv1 = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)[ok]
        X = geo.transform_points(pose, (uv1 @ np.linalg.inv(K).T) * z[ok, None])
        uv, zc = geo.project(K, geo.transform_points(np.linalg.inv(still_pose), X))
        ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        seen = z_g[vi[inside], ui[inside]]
        has = seen > 0
        # signed: the lookup's rounding scatters both ways, a wrong pose moves every point one way
        return abs(float(np.median((seen[has] - zc[inside][has]) / zc[inside][has])))

    # the top rows see the facades ahead (the road below is the same from anywhere along it)
    rows = slice(0, SHUTTER_ROWS)
    read_at = readout_ms / 1000 / FRAME_DT * ((rows.start + rows.stop) / 2 / H - 0.5)
    right = disagreement(rows, world_from_rig(read_at) @ rig)
    assert right < 0.002 and disagreement(rows, still_pose) > 5 * right
    with pytest.raises(ValueError, match="pinholes only"):
        make_synthetic(
            tmp_path / "lens",
            frames=1,
            size=size,
            miscalib=Miscalibration(readout_ms=5.0),
            distortion=("OPENCV", (-0.1, 0.0, 0.0, 0.0)),
        )
