"""Geometry core: property tests on random rigs (hypothesis) and hand-computed references."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from sfm_pseudo import geometry as geo

SETTINGS = settings(max_examples=40, deadline=None)


@st.composite
def rigs(draw):
    """Two cameras with random intrinsics, a random relative pose (baseline 0.2-3 m) and
    random points in front of both."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)

    def K():
        f = rng.uniform(300, 2500)
        return np.array(
            [
                [f, rng.uniform(-1, 1), rng.uniform(200, 1000)],
                [0, f * rng.uniform(0.95, 1.05), rng.uniform(150, 700)],
                [0, 0, 1],
            ]
        )

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(
        rng.normal(size=3) * np.radians(draw(st.floats(1, 70)))
    ).as_matrix()
    T[:3, 3] = _unit(rng) * rng.uniform(0.2, 3.0)
    X = rng.uniform([-10, -10, 2], [10, 10, 60], (64, 3))
    keep = np.min(geo.depths_in_both(X, T), axis=0) > 0.5  # in front of both cameras
    assume(keep.sum() >= 4)
    return K(), K(), T, X[keep]


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _observe(K_i, K_j, T, X):
    uv_i, _ = geo.project(K_i, X)
    uv_j, _ = geo.project(K_j, geo.transform_points(T, X))
    return uv_i, uv_j


@SETTINGS
@given(rigs())
def test_projected_points_satisfy_epipolar_constraint(rig):
    K_i, K_j, T, X = rig
    uv_i, uv_j = _observe(K_i, K_j, T, X)
    F = geo.fundamental_matrix(K_i, K_j, T)
    xi = np.c_[uv_i, np.ones(len(uv_i))]
    xj = np.c_[uv_j, np.ones(len(uv_j))]
    residual = np.einsum("ni,ij,nj->n", xj, F, xi)
    scale = np.linalg.norm(F) * np.linalg.norm(xi, axis=1) * np.linalg.norm(xj, axis=1)
    assert np.all(np.abs(residual) <= 1e-10 * scale)


@SETTINGS
@given(rigs())
def test_noise_free_epipolar_distances_are_zero(rig):
    K_i, K_j, T, X = rig
    uv_i, uv_j = _observe(K_i, K_j, T, X)
    F = geo.fundamental_matrix(K_i, K_j, T)
    d_j, d_i = geo.epipolar_distances(F, uv_i, uv_j)
    assert np.all(d_j < 1e-6) and np.all(d_i < 1e-6)
    assert np.all(geo.sampson_distance(F, uv_i, uv_j) < 1e-6)


@SETTINGS
@given(rigs(), st.sampled_from(["midpoint", "dlt"]))
def test_triangulate_inverts_projection(rig, method):
    K_i, K_j, T, X = rig
    uv_i, uv_j = _observe(K_i, K_j, T, X)
    X_hat = geo.TRIANGULATORS[method](K_i, K_j, T, uv_i, uv_j)
    np.testing.assert_allclose(X_hat, X, rtol=1e-6, atol=1e-6)
    e_i, e_j = geo.reprojection_errors(K_i, K_j, T, X_hat, uv_i, uv_j)
    assert e_i.max() < 1e-5 and e_j.max() < 1e-5


@SETTINGS
@given(st.integers(0, 2**32 - 1))
def test_relative_pose_composition(seed):
    rng = np.random.default_rng(seed)

    def pose():
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        T[:3, 3] = rng.normal(size=3) * 5
        return T

    world_from = [pose() for _ in range(3)]
    j_from_i = geo.relative_pose(world_from[0], world_from[1])
    k_from_j = geo.relative_pose(world_from[1], world_from[2])
    np.testing.assert_allclose(
        k_from_j @ j_from_i, geo.relative_pose(world_from[0], world_from[2]), atol=1e-9
    )
    np.testing.assert_allclose(
        geo.invert_pose(j_from_i), geo.relative_pose(world_from[1], world_from[0]), atol=1e-9
    )
    # The relative pose does not depend on the common frame it is expressed from.
    G = pose()
    np.testing.assert_allclose(
        geo.relative_pose(G @ world_from[0], G @ world_from[1]), j_from_i, atol=1e-9
    )


def test_epipolar_distance_reference_value():
    """Rectified stereo: baseline along x, F maps to horizontal lines; a 3 px vertical offset
    is 3 px from its epipolar line in both images."""
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = -0.5
    F = geo.fundamental_matrix(K, K, T)
    d_j, d_i = geo.epipolar_distances(F, np.array([[100.0, 200.0]]), np.array([[80.0, 203.0]]))
    np.testing.assert_allclose([d_j[0], d_i[0]], [3.0, 3.0], atol=1e-9)
    # Sampson distance of a pure vertical offset split over two images: 3 / sqrt(2).
    np.testing.assert_allclose(
        geo.sampson_distance(F, np.array([[100.0, 200.0]]), np.array([[80.0, 203.0]])),
        [3 / np.sqrt(2)],
        atol=1e-9,
    )


def test_depth_sigma_matches_stereo_formula():
    """Fronto-parallel stereo: sigma_z = z^2 / (f b) * sigma_disparity, sigma_disp = sqrt(2)
    sigma_px."""
    f, b, z, sigma = 800.0, 0.6, 20.0, 0.5
    K = np.array([[f, 0, 640], [0, f, 360], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = -b
    X = np.array([[1.0, 0.5, z]])
    uv_i, uv_j = _observe(K, K, T, X)
    s_i, s_j = geo.depth_sigma(K, K, T, uv_i, uv_j, pixel_sigma=sigma)
    expected = z**2 / (f * b) * np.sqrt(2) * sigma
    np.testing.assert_allclose(s_i, [expected], rtol=1e-3)
    np.testing.assert_allclose(s_j, [expected], rtol=1e-3)


def test_depth_sigma_predicts_monte_carlo_spread():
    rng = np.random.default_rng(3)
    K = np.array([[600.0, 0, 320], [0, 600, 190], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("y", -55, degrees=True).as_matrix()
    T[:3, 3] = [0.8, 0.0, -0.4]
    X = np.array([[4.0, 0.3, 9.0]])
    uv_i, uv_j = _observe(K, K, T, X)
    s_i, _ = geo.depth_sigma(K, K, T, uv_i, uv_j, pixel_sigma=0.3)
    noisy = geo.triangulate_midpoint(
        K, K, T, uv_i + rng.normal(0, 0.3, (4000, 2)), uv_j + rng.normal(0, 0.3, (4000, 2))
    )
    np.testing.assert_allclose(noisy[:, 2].std(), s_i[0], rtol=0.1)


def test_triangulation_angle_and_cheirality():
    T = np.eye(4)
    T[0, 3] = -2.0  # camera j sits 2 m to the right of camera i
    X = np.array([[1.0, 0.0, 1.0], [1.0, 0.0, -1.0]])
    np.testing.assert_allclose(geo.triangulation_angle(X[:1], T), [90.0], atol=1e-9)
    assert (np.min(geo.depths_in_both(X, T), axis=0) > 0).tolist() == [True, False]


def test_scale_intrinsics_pixel_centre_convention():
    """Halving a 4-pixel-wide image: old pixel centres 0.5 and 2.5 (between pairs) map to 0 and
    1."""
    K = np.array([[10.0, 0, 1.5], [0, 10, 1.5], [0, 0, 1]])
    K2 = geo.scale_intrinsics(K, 0.5, 0.5)
    assert K2[0, 0] == 5.0 and K2[0, 2] == 0.5 and K2[1, 2] == 0.5


def test_skew_is_cross_product():
    a, b = np.array([1.0, -2.0, 0.5]), np.array([0.3, 4.0, -1.0])
    np.testing.assert_allclose(geo.skew(a) @ b, np.cross(a, b))


@pytest.mark.parametrize("shape", [(3,), (5, 3), (2, 4, 3)])
def test_shapes_broadcast(shape):
    rng = np.random.default_rng(0)
    v = rng.normal(size=shape)
    assert geo.skew(v).shape == shape[:-1] + (3, 3)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    if len(shape) >= 2:
        X = np.abs(v) + [0, 0, 1]
        uv, z = geo.project(K, X)
        assert uv.shape == shape[:-1] + (2,) and z.shape == shape[:-1]
        np.testing.assert_allclose(geo.backproject(K, uv, z), X, atol=1e-9)


def test_rotation_matrices_follow_rodrigues():
    """Reference values: a quarter turn about z by hand, and scipy's rotations (any shape)."""
    from scipy.spatial.transform import Rotation

    from sfm_pseudo.geometry import rotation_matrices

    np.testing.assert_allclose(
        rotation_matrices([0, 0, np.pi / 2]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15
    )
    np.testing.assert_array_equal(rotation_matrices(np.zeros(3)), np.eye(3))
    r = np.random.default_rng(0).normal(size=(4, 2, 3))
    np.testing.assert_allclose(
        rotation_matrices(r),
        Rotation.from_rotvec(r.reshape(-1, 3)).as_matrix().reshape(4, 2, 3, 3),
        atol=1e-14,
    )
