"""The pipeline on raw images through a lens: SIFT on the distorted images, the geometry in
pixels of an ideal pinhole with the same K, pseudo depths stored at raw pixels with z depth,
scored against the ground truth rendered through the same lens; a pinhole rig of the same
street is the reference."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from sfm_pseudo.cache import pseudo_depth_path
from sfm_pseudo.config import EvalConfig, ExtractConfig
from sfm_pseudo.evaluate_pseudo import evaluate_pseudo
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.synthetic import make_synthetic
from sfm_pseudo.triangulate import triangulate

LENSES = {
    "pinhole": None,
    "OPENCV": ("OPENCV", (-0.3, 0.1, 1e-3, 1e-3)),  # the re-distorted DDAD lens
    "OPENCV_FISHEYE": ("OPENCV_FISHEYE", (0.05, 0.01, 0.0, 0.0)),
    "MEI": ("MEI", (0.6, -0.05, 0.01, 5e-4, 5e-4)),
}


@pytest.fixture(scope="module")
def scored(tmp_path_factory) -> dict:
    """Per lens: (manifest, output folder, scene metrics) of one street, 6 cameras, 3 frames:
    the rig's points (motion stereo through a lens: test_motion_points_through_a_lens)."""
    out = {}
    for name, lens in LENSES.items():
        root = tmp_path_factory.mktemp(name)
        manifest = make_synthetic(
            root / "scene", frames=3, size=(480, 288), seed=2, distortion=lens
        )
        extract_matches(manifest, root / "out", ExtractConfig(motion=False))
        triangulate(manifest, root / "out")
        _, _, metrics = evaluate_pseudo(manifest, root / "out", EvalConfig(pictures=False))
        out[name] = (manifest, root / "out", metrics)
    return out


@pytest.mark.parametrize("lens", ["OPENCV", "OPENCV_FISHEYE", "MEI"])
def test_pseudo_depth_through_a_lens_is_as_good_as_through_a_pinhole(scored, lens):
    pin, ours = scored["pinhole"][2], scored[lens][2]
    # measured at 480x288: OPENCV 1.55x the pinhole's points at 1.26x its error, the fisheye
    # 0.94x at 1.02x, MEI 0.95x at 1.20x (a lens that compresses its periphery has fewer
    # pixels there to match)
    assert ours["points"] >= 0.85 * pin["points"]
    assert ours["median_abs_rel"] <= 1.5 * pin["median_abs_rel"]


def test_pseudo_depth_uv_are_raw_pixels_with_z_depth(scored):
    """A stored point's (uv, depth), through the lens, lands on the surface the ground truth
    has at that raw pixel: uv are raw pixels, depth is z along the optical axis."""
    manifest, out, _ = scored["OPENCV"]
    m = load_manifest(manifest)
    frame = m.frames[0]
    cam = m.cameras[m.ring[1]]
    with h5py.File(pseudo_depth_path(out, m.scene), "r") as f:
        g = f[f"{frame.id}/{cam.name}"]
        uv, depth = g["uv"][()].astype(float), g["depth"][()].astype(float)
    gt = np.load(frame.depth[cam.name])
    r, c = np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)
    ok = gt[r, c] > 0
    assert ok.sum() > 100
    assert np.median(np.abs(depth[ok] / gt[r, c][ok] - 1)) < 0.005
    # far from the centre, where the ideal-pinhole pixel and the raw pixel are far apart
    far = ok & (np.hypot(uv[:, 0] - cam.K[0, 2], uv[:, 1] - cam.K[1, 2]) > 0.6 * cam.K[0, 0])
    assert far.sum() > 20
    assert np.median(np.abs(depth[far] / gt[r, c][far] - 1)) < 0.01


def test_motion_points_through_a_lens(scored, tmp_path):
    """Motion stereo on the raw images of a lens: its points, at raw pixels with z depth, land
    on the surface the ground truth has there, beside the rig's."""
    from sfm_pseudo.evaluate_pseudo import gt_at, one_camera_tracks

    manifest = scored["OPENCV"][0]
    extract_matches(manifest, tmp_path)
    _, _, stats = triangulate(manifest, tmp_path)
    assert stats["motion_tracks"] > 500
    m = load_manifest(manifest)
    with h5py.File(pseudo_depth_path(tmp_path, m.scene), "r") as f:
        images = [(fr, c, f[f"{fr.id}/{name}"]) for fr in m.frames for c, name in enumerate(m.ring)]
        points = [(fr, c, {k: g[k][()] for k in ("track", "uv", "depth")}) for fr, c, g in images]
    motion = one_camera_tracks(
        np.concatenate([p["track"] for _, _, p in points]),
        np.concatenate([np.full(len(p["track"]), c) for _, c, p in points]),
    )
    assert len(motion) == stats["motion_tracks"]
    rel = []
    for fr, c, p in points:
        mine = np.isin(p["track"], motion)
        uv, z = p["uv"][mine].astype(float), p["depth"][mine].astype(float)
        gt = gt_at(np.load(fr.depth[m.ring[c]]), uv, 0)  # the protocol's nearest pixel
        ok = gt > 0
        rel.append(np.abs(z[ok] / gt[ok] - 1))
    rel = np.concatenate(rel)
    assert len(rel) > 1000
    assert np.median(rel) < 0.005 and np.mean(rel > 0.1) < 0.01


def test_training_refuses_a_lens_with_the_camera_named(scored):
    from depth_train.data import SurroundDataset
    from sfm_pseudo.errors import InputError

    manifest, out, _ = scored["OPENCV"]
    with pytest.raises(InputError, match=r"cameras\.CAM_FRONT\.distortion: OPENCV: depth_train"):
        SurroundDataset([manifest], pseudo_dir=out)


def test_lidar_ground_truth_is_projected_through_the_lens(scored, tmp_path):
    """LiDAR returns placed on the rendered surfaces at known raw pixels come back at those
    pixels, with their z, when the LiDAR is rasterised into the lens camera."""
    from conftest import write_variant
    from sfm_pseudo.lidar import lidar_depth_image

    manifest, _, _ = scored["OPENCV"]
    m = load_manifest(manifest)
    frame, cam = m.frames[0], m.cameras[m.ring[2]]
    gt = np.load(frame.depth[cam.name])
    v, u = np.nonzero(gt > 0)
    pick = np.arange(0, len(u), 53)
    v, u = v[pick], u[pick]
    uv = np.stack([u + 0.25, v + 0.25], 1)  # rasterised at floor(u), floor(v)
    X = cam.lens.points_at_depth(uv, gt[v, u])
    world = frame.world_from_camera(cam)
    np.save(manifest.parent / "lidar_test.npy", X @ world[:3, :3].T + world[:3, 3])

    def edit(doc):
        doc["frames"][0]["lidar"] = {
            "path": "lidar_test.npy",
            "format": "npy",
            "T_world_from_lidar": np.eye(4).tolist(),
        }

    m2 = load_manifest(write_variant(manifest, tmp_path, edit))
    depth = lidar_depth_image(m2.frames[0], m2.cameras[cam.name])
    hit = depth[v, u] > 0
    assert hit.mean() > 0.99
    np.testing.assert_allclose(depth[v, u][hit], gt[v, u][hit], rtol=1e-5)


@pytest.fixture(scope="module")
def views(scored, tmp_path_factory):
    """`sfm-pseudo undistort` of the OPENCV scene, with its pseudo depths."""
    from click.testing import CliRunner

    from cli import main

    manifest, out, _ = scored["OPENCV"]
    folder = tmp_path_factory.mktemp("views")
    res = CliRunner().invoke(
        main, ["undistort", str(manifest), "--pseudo", str(out), "--out", str(folder)]
    )
    assert res.exit_code == 0, res.output
    m = load_manifest(manifest)
    return m, load_manifest(folder / m.scene / "manifest.json"), folder


def test_undistorted_views_are_the_pinholes_a_renderer_draws_there(views):
    """Each view's ground truth (remapped from the lens) is what a pinhole render at the view's
    K and the camera's pose draws: the same rays, the same z."""
    from sfm_pseudo.street import make_world, render
    from sfm_pseudo.synthetic import SURROUND, rig_from_cam, world_from_rig

    lens_m, view_m, _ = views
    spec = SURROUND[1]
    cam = view_m.cameras[spec.name]
    assert cam.lens.is_pinhole and cam.distortion is None
    _, depth, _ = render(
        make_world(2), cam.K, world_from_rig(0) @ rig_from_cam(spec), cam.width, cam.height
    )
    view_gt = np.load(view_m.frames[0].depth[spec.name])
    both = (depth > 0) & (view_gt > 0)
    assert both.mean() > 0.5
    assert np.median(np.abs(view_gt[both] / depth[both] - 1)) < 0.005


def test_pseudo_depths_are_mapped_into_the_views(views):
    from depth_train.data import SurroundDataset

    lens_m, view_m, folder = views
    with h5py.File(pseudo_depth_path(folder, view_m.scene), "r") as f:
        frame = view_m.frames[1]
        n_kept, rel = 0, []
        for name in view_m.ring:
            g = f[f"{frame.id}/{name}"]
            uv, z = g["uv"][()].astype(float), g["depth"][()].astype(float)
            gt = np.load(frame.depth[name])
            r, c = np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)
            ok = gt[r, c] > 0
            rel.append(np.abs(z[ok] / gt[r, c][ok] - 1))
            n_kept += len(z)
        stats = json.loads(f.attrs["stats"])
    assert stats["dropped"] <= 0.05 * (stats["points"] + stats["dropped"])
    with h5py.File(pseudo_depth_path(folder, view_m.scene), "r") as f:
        attrs = f[f"{frame.id}/{view_m.ring[0]}"].attrs
        assert attrs["model"] == "PINHOLE" and len(attrs["coeffs"]) == 0
        np.testing.assert_array_equal(attrs["K"], view_m.cameras[view_m.ring[0]].K)
    assert n_kept > 1000 and np.median(np.concatenate(rel)) < 0.005
    # the views train: no lens refused, the pseudo depths of the middle frame in the sample
    sample = SurroundDataset([folder / view_m.scene / "manifest.json"], pseudo_dir=folder)[0]
    assert sample["pseudo_weight"].sum() > 100


def test_the_pseudo_depth_cache_holds_its_cameras_lens(scored):
    for name, lens in LENSES.items():
        manifest, out, _ = scored[name]
        m = load_manifest(manifest)
        with h5py.File(pseudo_depth_path(out, m.scene), "r") as f:
            attrs = f[f"{m.frames[0].id}/{m.ring[0]}"].attrs
            assert attrs["model"] == (lens[0] if lens else "PINHOLE")
            assert list(attrs["coeffs"]) == (list(lens[1]) if lens else [])
            np.testing.assert_array_equal(attrs["K"], m.cameras[m.ring[0]].K)
