"""sfm_pseudo.camera_models: every model's project / unproject, in kornia's pattern (smoke,
shapes, exceptions, reference values): round trips over the whole image to 1e-6 px, the
forward models against OpenCV's and pycolmap's, and the refusals of coefficients that are not
finite or whose mapping folds back inside the image."""

from __future__ import annotations

import cv2
import numpy as np
import pycolmap
import pytest

from sfm_pseudo.camera_models import MODELS, Lens, check_lens, project, unproject

K = np.array([[500.0, 0.0, 320.0], [0.0, 510.0, 240.0], [0.0, 0.0, 1.0]])
W, H = 640, 480
LENSES = {
    "PINHOLE": [],
    "SIMPLE_RADIAL": [-0.1],
    "RADIAL": [-0.1, 0.02],
    "OPENCV": [-0.3, 0.1, 1e-3, 1e-3],  # the lens
    "FULL_OPENCV": [-0.3, 0.1, 1e-3, 1e-3, 0.01, 0.02, 0.0, 0.001],
    "OPENCV_FISHEYE": [0.05, 0.01, 0.0, 0.0],
    "MEI": [0.8, -0.1, 0.02, 1e-3, 1e-3],  # xi, k1, k2, p1, p2
}
IN_COLMAP = [name for name in LENSES if name != "MEI"]


def _pixels(n: int = 20000, seed: int = 0) -> np.ndarray:
    """(n, 2) pixels spread over the whole image, its edges included."""
    rng = np.random.default_rng(seed)
    uv = np.stack([rng.uniform(-0.5, W - 0.5, n), rng.uniform(-0.5, H - 0.5, n)], 1)
    corners = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [-0.5, H - 0.5], [W - 0.5, H - 0.5]])
    return np.concatenate([uv, corners])


def _points(n: int = 2000, max_deg: float = 60.0, seed: int = 1) -> np.ndarray:
    """(n, 3) points in front of the camera within max_deg of the axis, at 1-50 m."""
    rng = np.random.default_rng(seed)
    theta = np.radians(max_deg) * np.sqrt(rng.random(n))
    phi = rng.uniform(0, 2 * np.pi, n)
    rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)
    return rays * rng.uniform(1, 50, (n, 1))


def test_the_models_are_colmaps_names():
    assert set(LENSES) == set(MODELS)
    assert all(name in pycolmap.CameraModelId.__members__ for name in IN_COLMAP)
    assert "MEI" not in pycolmap.CameraModelId.__members__


@pytest.mark.parametrize("model", LENSES)
def test_smoke_and_shapes(model):
    lens = Lens(K=K, width=W, height=H, model=model, coeffs=np.array(LENSES[model]))
    rays = lens.unproject(np.array([[320.0, 240.0], [0.0, 0.0]]))
    assert rays.shape == (2, 3) and np.allclose(np.linalg.norm(rays, axis=1), 1)
    assert np.allclose(rays[0], [0, 0, 1])  # the principal point is the optical axis
    uv, valid = lens.project(rays)
    assert uv.shape == (2, 2) and valid.shape == (2,) and valid.all()


@pytest.mark.parametrize("model", LENSES)
def test_unproject_inverts_project_over_the_image(model):
    lens = Lens(K=K, width=W, height=H, model=model, coeffs=np.array(LENSES[model]))
    uv = _pixels()
    back, valid = lens.project(lens.unproject(uv))
    assert valid.all()
    assert np.abs(back - uv).max() < 1e-6


@pytest.mark.parametrize("model", LENSES)
def test_project_inverts_unproject_for_points(model):
    p = _points()
    uv, valid = project(model, np.array(LENSES[model]), K, p)
    rays = unproject(model, np.array(LENSES[model]), K, uv)
    assert valid.all()
    assert np.abs(rays - p / np.linalg.norm(p, axis=1, keepdims=True)).max() < 1e-9


@pytest.mark.parametrize("model", ["SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"])
def test_radial_tangential_is_opencvs_project_points(model):
    from sfm_pseudo.camera_models import opencv_coefficients

    p = _points()
    c = np.array(LENSES[model])
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, opencv_coefficients(model, c))
    assert np.abs(project(model, c, K, p)[0] - ref.reshape(-1, 2)).max() < 1e-8


def test_fisheye_is_opencvs_fisheye_within_its_range():
    c = np.array(LENSES["OPENCV_FISHEYE"])
    p = _points(max_deg=85)
    ref, _ = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, c)
    assert np.abs(project("OPENCV_FISHEYE", c, K, p)[0] - ref.reshape(-1, 2)).max() < 1e-8


@pytest.mark.parametrize("model", IN_COLMAP)
def test_project_is_pycolmaps_camera(model):
    """COLMAP's pixel centres are at +0.5 (its image origin is the corner of the first pixel)."""
    c = list(LENSES[model])
    k = [K[0, 0], K[1, 1]] if model not in ("SIMPLE_RADIAL", "RADIAL") else [K[0, 0]]
    Kc = K.copy()
    Kc[1, 1] = Kc[0, 0] if len(k) == 1 else Kc[1, 1]
    cam = pycolmap.Camera(
        model=model, width=W, height=H, params=[*k, K[0, 2] + 0.5, K[1, 2] + 0.5, *c]
    )
    p = _points()
    ours, _ = project(model, np.array(c), Kc, p)
    assert np.abs(cam.img_from_cam(p) - 0.5 - ours).max() < 1e-8


def test_fisheye_beyond_180_degrees():
    """A 190-degree lens: a ray 5 degrees behind the image plane projects inside the image and
    comes back; cv2.fisheye (x / z) cannot see it."""
    f = 320 / np.radians(95)  # the image circle's edge at 95 degrees from the axis
    Kf = np.array([[f, 0, 319.5], [0, f, 319.5], [0, 0, 1]])
    lens = Lens(
        K=Kf, width=640, height=640, model="OPENCV_FISHEYE", coeffs=np.array([0.0, 0.0, 0.0, 1e-6])
    )
    behind = np.array([[np.cos(np.radians(-3)), 0.0, np.sin(np.radians(-3))]])  # 93 deg
    uv, valid = lens.project(behind)
    assert valid.all() and 0 <= uv[0, 0] < 640
    assert np.allclose(lens.unproject(uv), behind, atol=1e-12)
    assert np.degrees(lens.max_angle) == pytest.approx(180)


def test_radial_tangential_does_not_see_behind_the_camera():
    uv, valid = project("OPENCV", np.array(LENSES["OPENCV"]), K, np.array([[0.1, 0.0, -1.0]]))
    assert not valid.any()


@pytest.mark.parametrize(
    "model, coeffs, message",
    [
        ("OPENCV", [-0.3, 0.1, 0.0, 0.0, 0.0], "takes 4 coefficients"),
        ("OPENCV", [-0.3, 0.1, 0.0, 0.0, 0.0], "use FULL_OPENCV"),
        ("OPENCV_FISHEYE", [0.05, 0.01], "takes 4 coefficients"),
        ("OPENCV", [np.nan, 0.0, 0.0, 0.0], "finite"),
        ("KANNALA", [0.0], "unknown model"),
        # barrel distortion whose radius r (1 - 0.6 r^2) peaks at r = 1 / sqrt(1.8), 248 px out,
        # inside the image (398 px to its corners)
        ("OPENCV", [-0.6, 0.0, 0.0, 0.0], "not monotonic over the image"),
        ("OPENCV_FISHEYE", [-0.5, 0.0, 0.0, 0.0], "not monotonic over the image"),
    ],
)
def test_exceptions(model, coeffs, message):
    assert message in check_lens(model, np.array(coeffs), K, W, H)
    with pytest.raises(ValueError, match=message):
        Lens(K=K, width=W, height=H, model=model, coeffs=np.array(coeffs))


def test_a_fold_outside_the_image_is_accepted():
    """The same barrel lens on a smaller image, whose corners (200 px out) lie inside its
    monotonic range (248 px)."""
    small = np.array([[500.0, 0.0, 159.5], [0.0, 510.0, 119.5], [0.0, 0.0, 1.0]])
    assert check_lens("OPENCV", np.array([-0.6, 0.0, 0.0, 0.0]), small, 320, 240) is None


@pytest.mark.parametrize("model", IN_COLMAP)
@pytest.mark.parametrize("fy", [500.0, 510.0], ids=["fx=fy", "fx!=fy"])
def test_export_colmap_camera_reads_back_and_projects_as_ours(model, fy, tmp_path):
    """export-colmap's camera, written as a COLMAP model and read back with pycolmap, projects
    points to our pixels (+0.5: COLMAP's pixel centres)."""
    from sfm_pseudo.export_colmap import colmap_params

    Kx = np.array([[500.0, 0.0, 320.0], [0.0, fy, 240.0], [0.0, 0.0, 1.0]])
    lens = Lens(K=Kx, width=W, height=H, model=model, coeffs=np.array(LENSES[model]))
    name, params = colmap_params(lens)
    rec = pycolmap.Reconstruction()
    rec.add_camera(pycolmap.Camera(model=name, width=W, height=H, camera_id=1, params=params))
    rec.write(str(tmp_path))
    cam = pycolmap.Reconstruction(str(tmp_path)).cameras[1]
    assert cam.model.name == name
    p = _points()
    assert np.abs(cam.img_from_cam(p) - 0.5 - lens.project(p)[0]).max() < 1e-8


def test_mei_is_opencvs_omnidir():
    c = np.array(LENSES["MEI"])
    p = _points(max_deg=85)
    ref, _ = cv2.omnidir.projectPoints(
        p.reshape(1, -1, 3), np.zeros((1, 3)), np.zeros((1, 3)), K, float(c[0]), c[1:].reshape(1, 4)
    )
    assert np.abs(project("MEI", c, K, p)[0] - ref.reshape(-1, 2)).max() < 1e-8


def test_mei_with_xi_above_one_sees_behind_its_image_plane():
    lens = Lens(K=K, width=W, height=H, model="MEI", coeffs=np.array([1.5, 0.0, 0.0, 0.0, 0.0]))
    behind = np.array([[1.0, 0.0, -0.2]]) / np.hypot(1.0, 0.2)  # 101 degrees from the axis
    uv, valid = lens.project(behind)
    assert valid.all()
    assert np.allclose(lens.unproject(uv), behind, atol=1e-12)


def test_export_colmap_refuses_a_model_colmap_does_not_have():
    from sfm_pseudo.export_colmap import colmap_params

    lens = Lens(K=K, width=W, height=H, model="MEI", coeffs=np.array(LENSES["MEI"]))
    with pytest.raises(ValueError, match="cameras.CAM_X.distortion: COLMAP has no MEI"):
        colmap_params(lens, "cameras.CAM_X")


def test_export_colmap_refuses_a_skewed_camera():
    from sfm_pseudo.export_colmap import colmap_params

    skewed = K.copy()
    skewed[0, 1] = 0.3
    with pytest.raises(ValueError, match="cameras.CAM_X.K: a skew of 0.3 px"):
        colmap_params(Lens(K=skewed, width=W, height=H), "cameras.CAM_X")


@pytest.mark.parametrize("model", LENSES)
def test_ideal_pinhole_pixels_see_the_same_rays(model):
    """to_ideal: the pixel of a pinhole with the same K on the raw pixel's ray; from_ideal its
    inverse; the identity for a pinhole."""
    lens = Lens(K=K, width=W, height=H, model=model, coeffs=np.array(LENSES[model]))
    uv = _pixels(2000)
    ideal = lens.to_ideal(uv)
    rays = np.concatenate([np.linalg.solve(K, np.c_[ideal, np.ones(len(ideal))].T).T], 1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    assert np.abs(rays - lens.unproject(uv)).max() < 1e-9
    assert np.abs(lens.from_ideal(ideal) - uv).max() < 1e-6
    if model == "PINHOLE":
        assert np.array_equal(ideal, uv)


def test_rays_past_80_degrees_have_no_ideal_pixel():
    f = 320 / np.radians(95)
    Kf = np.array([[f, 0, 319.5], [0, f, 319.5], [0, 0, 1]])
    lens = Lens(K=Kf, width=640, height=640, model="OPENCV_FISHEYE", coeffs=np.zeros(4))
    at = np.array([[319.5 + f * np.radians(a), 319.5] for a in (79.0, 81.0, 93.0)])
    ideal = lens.to_ideal(at)
    assert np.isfinite(ideal[0]).all() and np.isnan(ideal[1:]).all()
    assert ideal[0, 0] == pytest.approx(319.5 + f * np.tan(np.radians(79.0)))
