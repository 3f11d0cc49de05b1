"""Matching primitives: ratio + mutual test, brute force vs FLANN, duplicate collapse, features."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from sfm_pseudo.config import MatchConfig, SiftConfig
from sfm_pseudo.features import detect
from sfm_pseudo.images import read_image
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.matching import match_descriptors, two_nearest


def _unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_ratio_and_mutual_recover_a_permutation():
    rng = np.random.default_rng(0)
    a = _unit(rng.normal(size=(500, 128)))
    perm = rng.permutation(500)
    b = _unit(a[perm] + rng.normal(scale=0.02, size=(500, 128)))
    matches, ratio = match_descriptors(a, b, MatchConfig())
    assert len(matches) > 490
    assert np.all(perm[matches[:, 1]] == matches[:, 0])
    assert np.all(ratio < 0.75)


def test_ratio_test_rejects_ambiguous():
    rng = np.random.default_rng(1)
    a = _unit(rng.normal(size=(1, 128)))
    b = np.concatenate([a, a])  # two equally good candidates: ratio 1
    matches, _ = match_descriptors(a, _unit(b + 1e-4 * rng.normal(size=b.shape)), MatchConfig())
    assert len(matches) == 0


def test_flann_agrees_with_brute_force():
    """On matchable data (true partners plus distractors) the approximate search finds the
    same nearest neighbours (random 128-d noise would be the kd-trees' worst case, not ours)."""
    rng = np.random.default_rng(2)
    a = _unit(rng.normal(size=(300, 128)))
    b = _unit(
        np.concatenate([a + rng.normal(scale=0.05, size=a.shape), rng.normal(size=(300, 128))])
    )
    i1, d1 = two_nearest(a, b, method="brute")
    i2, d2 = two_nearest(a, b, method="flann")
    same = i1[:, 0] == i2[:, 0]
    assert same.mean() > 0.95
    np.testing.assert_allclose(d1[same, 0], d2[same, 0], rtol=1e-4)


def test_duplicate_locations_collapse_to_one_match():
    rng = np.random.default_rng(3)
    a = _unit(rng.normal(size=(50, 128)))
    b = _unit(a + rng.normal(scale=0.01, size=a.shape))
    uv_a = rng.uniform(0, 100, (50, 2))
    uv_b = rng.uniform(0, 100, (50, 2))
    uv_a[1] = uv_a[0]  # keypoint 1 repeats keypoint 0 with another orientation (descriptor)
    uv_b[1] = uv_b[0]
    matches, _ = match_descriptors(a, b, MatchConfig(), uv_a, uv_b)
    assert len(matches) == 49 and not (np.any(matches[:, 0] == 0) and np.any(matches[:, 0] == 1))


def test_config_validation():
    with pytest.raises(ValueError, match="matcher"):
        MatchConfig(matcher="annoy")
    with pytest.raises(ValueError, match="backend"):
        SiftConfig(backend="orb")


def test_colmap_and_opencv_keypoints_share_the_pixel_convention(pair_scene):
    """pycolmap reports (0.5, 0.5) for the top-left pixel centre; ours must not be offset."""
    m = load_manifest(pair_scene)
    gray = read_image(m.frames[0].images["CAM_FRONT_LEFT"], grayscale=True)
    cv = detect(gray, None, SiftConfig(max_features=3000))
    cm = detect(gray, None, SiftConfig(backend="colmap", max_features=3000))
    d = np.linalg.norm(cv.uv[None, :200] - cm.uv[:, None], axis=2)  # (colmap, opencv subset)
    nearest = d.argmin(0)
    close = d[nearest, np.arange(d.shape[1])] < 1.0
    offset = cm.uv[nearest[close]] - cv.uv[:200][close]
    assert close.sum() > 50
    assert np.all(np.abs(np.median(offset, axis=0)) < 0.15)


def test_colmap_sift_keeps_glog_quiet_and_restores_its_level(capfd):
    """pycolmap's SIFT logs an INFO line per extractor it makes (to fd 2, past Python's
    streams); detect silences it for that call only."""
    import pycolmap

    img = (np.random.default_rng(0).random((96, 128)) * 255).astype(np.uint8)
    before = pycolmap.logging.minloglevel
    capfd.readouterr()
    assert len(detect(img, None, SiftConfig(backend="colmap"))) > 0
    assert "Creating SIFT" not in capfd.readouterr().err
    assert pycolmap.logging.minloglevel == before


def test_downscaled_keypoints_are_in_original_pixels(pair_scene):
    """Detecting at scale 0.5 equals detecting on the half-size image, with each keypoint
    mapped back by u = (u_half + 0.5) * 2 - 0.5 (pixel-centre convention)."""
    import cv2

    m = load_manifest(pair_scene)
    gray = read_image(m.frames[0].images["CAM_FRONT_LEFT"], grayscale=True)
    half_img = cv2.resize(
        gray, (gray.shape[1] // 2, gray.shape[0] // 2), interpolation=cv2.INTER_AREA
    )
    ref = detect(half_img, None, SiftConfig(max_features=0))
    got = detect(gray, None, SiftConfig(max_features=0, scale=0.5))
    assert len(got) == len(ref) > 100
    np.testing.assert_allclose(got.uv, (ref.uv + 0.5) * 2 - 0.5, atol=1e-4)
    np.testing.assert_allclose(got.scale, ref.scale * 2, rtol=1e-5)


def test_mask_restricts_keypoints(pair_scene):
    m = load_manifest(pair_scene)
    gray = read_image(m.frames[0].images["CAM_FRONT_LEFT"], grayscale=True)
    mask = np.zeros(gray.shape, bool)
    mask[:, :200] = True
    f = detect(gray, mask, SiftConfig())
    assert len(f) > 100 and f.uv[:, 0].max() < 200


@pytest.mark.parametrize("na,nb,block", [(300, 500, 4096), (1000, 700, 128), (5, 3, 2)])
def test_one_pass_brute_force_is_exact_both_ways(na, nb, block):
    from sfm_pseudo.matching import _exact_both_ways

    rng = np.random.default_rng(na)
    a, b = (
        _unit(rng.normal(size=(na, 128))).astype(np.float32),
        _unit(rng.normal(size=(nb, 128))).astype(np.float32),
    )
    (i_ab, d_ab), (i_ba, d_ba) = _exact_both_ways(a, b, block=block)
    D = cdist(a.astype(np.float64), b.astype(np.float64))  # the float64 reference distances
    np.testing.assert_array_equal(i_ab, np.argsort(D, 1)[:, :2])
    np.testing.assert_array_equal(i_ba, np.argsort(D.T, 1)[:, :2])
    np.testing.assert_allclose(d_ab, np.sort(D, 1)[:, :2], atol=1e-3)
    np.testing.assert_allclose(d_ba, np.sort(D.T, 1)[:, :2], atol=1e-3)


def test_query_subset_matching_equals_full_matching_on_the_subset():
    from sfm_pseudo.matching import match_queries

    rng = np.random.default_rng(7)
    a = _unit(rng.normal(size=(400, 128))).astype(np.float32)
    b = _unit(
        np.concatenate(
            [a[:300] + rng.normal(scale=0.05, size=(300, 128)), rng.normal(size=(200, 128))]
        )
    ).astype(np.float32)
    full, _ = match_descriptors(a, b, MatchConfig())
    queries = np.arange(0, 400, 3)
    sub, _ = match_queries(a, b, queries, MatchConfig())
    expected = full[np.isin(full[:, 0], queries)]
    np.testing.assert_array_equal(sub, expected)
    assert len(sub) > 80


BASELINES = {
    "side pair": ([0.05, 0.6, 0.02], [-1.0, 0.1, 0.3]),  # epipoles outside the images
    "forward motion": ([0.01, 0.02, 0.0], [0.05, 0.02, -1.0]),  # epipoles inside
    "parallel": ([0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]),
}  # epipoles at infinity


def _guided_problem(seed=3, n_a=700, n_b=900, motion="side pair"):
    """Random keypoints and descriptors in two calibrated views (F from a real relative pose)."""
    from sfm_pseudo import geometry as geo

    rng = np.random.default_rng(seed)
    K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    T = np.eye(4)
    w, t = BASELINES[motion]
    T[:3, :3] = cv2_rodrigues(w)
    T[:3, 3] = t
    F = geo.fundamental_matrix(K, K, T)
    uv_a = rng.uniform([0, 0], [640, 480], size=(n_a, 2))
    uv_b = rng.uniform([0, 0], [640, 480], size=(n_b, 2))
    desc_a = _unit(rng.normal(size=(n_a, 128))).astype(np.float32)
    desc_b = _unit(rng.normal(size=(n_b, 128))).astype(np.float32)
    return uv_a, desc_a, uv_b, desc_b, F


def cv2_rodrigues(w):
    import cv2

    return cv2.Rodrigues(np.asarray(w, np.float64))[0]


def _reference_two_nearest(uv_a, desc_a, uv_b, desc_b, F, band):
    """Full distance matrix with the pairs outside the band (in either image) set to inf."""
    from sfm_pseudo import geometry as geo

    d_b, d_a = geo.epipolar_distances(F, uv_a[:, None, :], uv_b[None, :, :])
    D = cdist(desc_a.astype(np.float64), desc_b.astype(np.float64))
    D[(d_a > band) | (d_b > band)] = np.inf
    return D


@pytest.mark.parametrize("motion", sorted(BASELINES))
@pytest.mark.parametrize("block", [1, 64, 100_000])
def test_guided_two_nearest_equals_masked_brute_force(motion, block):
    from sfm_pseudo.matching import guided_two_nearest

    uv_a, desc_a, uv_b, desc_b, F = _guided_problem(motion=motion)
    band = {"side pair": 12.0, "forward motion": 1.0, "parallel": 0.5}[motion]
    D = _reference_two_nearest(uv_a, desc_a, uv_b, desc_b, F, band)
    (i_ab, d_ab), (i_ba, d_ba) = guided_two_nearest(
        desc_a, uv_a, desc_b, uv_b, F, band, block=block
    )
    for D_, idx, dist in ((D, i_ab, d_ab), (D.T, i_ba, d_ba)):
        want = np.sort(D_, 1)[:, :2]
        np.testing.assert_allclose(dist, want, atol=1e-3)
        has = np.isfinite(want)
        rows = np.nonzero(has)[0]
        # The indices name neighbours at those distances (near-ties may come in either order).
        np.testing.assert_allclose(D_[rows, idx[has]], want[has], atol=1e-3)
        assert np.all(idx[~has] == -1)
    counts = np.isfinite(D).sum(1)
    assert counts.min() < 2 < counts.max()  # the problem has both crowded and lonely keypoints


def test_guided_matching_keeps_every_unguided_match_inside_the_band():
    """Removing off-line candidates can only lower the ratio and keep the mutual nearest pair;
    the one exception is a keypoint left with a single candidate (no ratio: rejected)."""
    from sfm_pseudo import geometry as geo

    rng = np.random.default_rng(5)
    uv_a, desc_a, uv_b, desc_b, F = _guided_problem(seed=5, n_a=600, n_b=600)
    # Put a noisy copy of each a descriptor at a b keypoint near a's epipolar line.
    lines = geo.homogeneous(uv_a) @ F.T
    foot = uv_b.copy()
    n = np.hypot(lines[:, 0], lines[:, 1])
    foot[:400] = uv_a[:400] + rng.normal(scale=30, size=(400, 2))
    s = (np.sum(lines[:400, :2] * foot[:400], 1) + lines[:400, 2]) / n[:400]
    uv_b[:400] = (
        foot[:400] - (s / n[:400])[:, None] * lines[:400, :2] + rng.normal(scale=1.0, size=(400, 2))
    )
    desc_b[:400] = _unit(desc_a[:400] + rng.normal(scale=0.04, size=(400, 128)))
    band = 8.0
    free, _ = match_descriptors(desc_a, desc_b, MatchConfig())
    guided, ratio = match_descriptors(desc_a, desc_b, MatchConfig(), uv_a, uv_b, F=F, band=band)
    d_b, d_a = geo.epipolar_distances(F, uv_a[free[:, 0]], uv_b[free[:, 1]])
    crowded = np.isfinite(_reference_two_nearest(uv_a, desc_a, uv_b, desc_b, F, band))
    two = (crowded.sum(1)[free[:, 0]] >= 2) & (crowded.sum(0)[free[:, 1]] >= 2)
    inside = {tuple(p) for p in free[(d_a <= band) & (d_b <= band) & two]}
    got = {tuple(p) for p in guided}
    assert len(inside) > 300 and inside <= got
    d_b, d_a = geo.epipolar_distances(F, uv_a[guided[:, 0]], uv_b[guided[:, 1]])
    assert np.all((d_a <= band + 1e-6) & (d_b <= band + 1e-6)) and np.all(ratio < 0.75)


def test_guided_query_matching_equals_guided_full_matching_on_the_subset():
    from sfm_pseudo.matching import match_queries

    uv_a, desc_a, uv_b, desc_b, F = _guided_problem(seed=9)
    desc_b[:500] = _unit(
        desc_a[:500] + 0.3 * _unit(np.random.default_rng(1).normal(size=(500, 128)))
    )
    uv_b[:500] = uv_a[:500]  # on its epipolar line only by chance: some survive the band
    guide = {"F": F, "band": 40.0}
    full, _ = match_descriptors(desc_a, desc_b, MatchConfig(), uv_a, uv_b, **guide)
    queries = np.arange(0, len(desc_a), 2)
    sub, _ = match_queries(desc_a, desc_b, queries, MatchConfig(), uv_a=uv_a, uv_b=uv_b, **guide)
    np.testing.assert_array_equal(sub, full[np.isin(full[:, 0], queries)])
    assert len(sub) > 10


def test_guided_band_below_gamma_is_refused():
    with pytest.raises(ValueError, match="guided_band"):
        MatchConfig(gamma=4.0, guided_band=2.0)
