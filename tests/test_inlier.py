"""sfm_pseudo.inlier: each point's chance of being right, from its relative sigma and its gap
to its image neighbours' depths. Reference values by hand, properties (the scale of the rig
cancels), and planted gross errors on a rendered-like surface as the truth."""

from __future__ import annotations

import numpy as np
import pytest

from sfm_pseudo.inlier import CUT, MIN_POINTS, NEIGHBOURS, SUPPORT, inlier_prob, neighbour_gap


def _grid(n: int = 20, step: float = 10.0) -> np.ndarray:
    u, v = np.meshgrid(np.arange(n) * step, np.arange(n) * step)
    return np.stack([u.ravel(), v.ravel()], 1)


def _plane(seed: int = 0, noise: float = 0.01):
    """A receding plane seen on a 20x20 grid of points: depth from 8 to 30 m along v, relative
    noise `noise`, sigma honest (noise x depth)."""
    rng = np.random.default_rng(seed)
    uv = _grid()
    truth = 8.0 + 22.0 * uv[:, 1] / uv[:, 1].max()
    depth = truth * np.exp(noise * rng.standard_normal(len(truth)))
    return uv, depth, noise * depth, truth


def test_gap_shapes_and_small_images():
    assert neighbour_gap(np.zeros((0, 2)), np.zeros(0)).shape == (0,)
    np.testing.assert_array_equal(neighbour_gap(np.zeros((1, 2)), np.ones(1)), [0.0])
    # two points: each one's only neighbour is the other
    np.testing.assert_allclose(
        neighbour_gap(np.array([[0, 0], [5, 0]]), np.array([2, 8])), [np.log(4), np.log(4)]
    )


def test_gap_reference_values():
    """One point at twice the depth of a flat wall: its gap is log 2, and its neighbours' are 0
    (one odd value among NEIGHBOURS does not move a median)."""
    uv = _grid(9)
    depth = np.full(len(uv), 10.0)
    odd = 40  # the centre of the 9x9 grid
    depth[odd] = 20.0
    gap = neighbour_gap(uv, depth)
    assert gap[odd] == pytest.approx(np.log(2.0))
    np.testing.assert_allclose(np.delete(gap, odd), 0.0, atol=1e-12)
    assert NEIGHBOURS >= 3  # a median of three or more ignores one odd value


def test_a_small_object_is_a_surface_and_a_lone_point_is_not():
    """A few points at 3 m in front of a 30 m wall (a pole, a passing car): the median of their
    neighbours is the wall's, but SUPPORT of them agree with each one, so none is doubted. One
    point at 3 m alone on the wall is."""
    uv = _grid()
    depth = 30.0 * np.exp(0.01 * np.random.default_rng(6).standard_normal(len(uv)))
    sigma = 0.01 * depth
    # a 2x2 blob of the grid: each of its points has the other three among its nearest
    obj = np.flatnonzero(np.isin(uv[:, 0], [100.0, 110.0]) & np.isin(uv[:, 1], [50.0, 60.0]))
    lone = np.flatnonzero((uv[:, 0] == 150.0) & (uv[:, 1] == 150.0))
    depth[obj], depth[lone] = 3.0, 3.0
    sigma[obj], sigma[lone] = 0.03, 0.03
    assert len(obj) == 4 and SUPPORT <= 3
    gap = neighbour_gap(uv, depth)
    assert np.all(gap[obj] < 0.05) and gap[lone] > 2.0  # log(30 / 3) = 2.3
    p = inlier_prob(np.zeros(len(depth), int), uv, depth, sigma)
    assert np.all(p[obj] > 0.5) and p[lone] < 0.5
    # without the support term (every neighbour must agree) the median alone doubts the object
    alone = inlier_prob(np.zeros(len(depth), int), uv, depth, sigma, support=NEIGHBOURS)
    assert np.all(alone[obj] < 0.5)


def test_the_scale_of_the_rig_cancels():
    """A rig at another scale (every depth and sigma x 7.3) gets the same inlier_prob: both
    terms of the evidence are dimensionless."""
    uv, depth, sigma, _ = _plane()
    image = np.zeros(len(depth), int)
    np.testing.assert_allclose(
        inlier_prob(image, uv, 7.3 * depth, 7.3 * sigma),
        inlier_prob(image, uv, depth, sigma),
        rtol=1e-9,
    )


def test_planted_gross_errors_are_doubted():
    """Points moved 30-60% off a smooth surface get inlier_prob below 0.5; nearly all of the
    others stay above it."""
    uv, depth, sigma, _ = _plane(seed=1)
    rng = np.random.default_rng(2)
    bad = rng.choice(len(depth), 8, replace=False)
    depth[bad] *= rng.choice([0.5, 0.6, 1.4, 1.6], len(bad))
    sigma[bad] *= 3.0  # a wrong match at a fragile geometry
    p = inlier_prob(np.zeros(len(depth), int), uv, depth, sigma)
    assert np.all(p[bad] < 0.5)
    good = np.setdiff1d(np.arange(len(depth)), bad)
    assert np.mean(p[good] > 0.5) >= 0.97
    assert p.min() > 0 and p.max() <= 1


def test_each_image_is_its_own_neighbourhood():
    """Two images of one scene at very different depths: a point is compared with its own
    image's points only, so neither image looks like a gross error to the other."""
    uv, depth, sigma, _ = _plane(seed=3)
    image = np.r_[np.zeros(len(depth), int), np.ones(len(depth), int)]
    p = inlier_prob(image, np.r_[uv, uv], np.r_[depth, 10 * depth], np.r_[sigma, 10 * sigma])
    assert np.mean(p > 0.5) >= 0.97


def test_no_spread_to_measure_gives_no_doubt():
    uv, depth, sigma, _ = _plane()
    few = slice(0, MIN_POINTS - 1)
    np.testing.assert_array_equal(
        inlier_prob(np.zeros(MIN_POINTS - 1), uv[few], depth[few], sigma[few]), 1.0
    )
    flat = np.full(len(depth), 10.0)  # every gap 0 and every sigma alike: no spread
    np.testing.assert_array_equal(
        inlier_prob(np.zeros(len(flat)), uv, flat, np.full(len(flat), 0.1)), 1.0
    )


def test_the_scene_median_sits_cut_robust_sigmas_below_a_half():
    """inlier_prob is monotone in the evidence, so the scene's median point (t = 0) gets
    1 / (1 + exp(-CUT)): the probability is centred on the scene's own evidence."""
    uv, depth, sigma, _ = _plane(seed=4)
    p = inlier_prob(np.zeros(len(depth), int), uv, depth, sigma)
    assert 0.0 < CUT and np.median(p) == pytest.approx(1 / (1 + np.exp(-CUT)), rel=1e-3)
