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


def test_guided_band_below_gamma_is_refused():
    with pytest.raises(ValueError, match="guided_band"):
        MatchConfig(gamma=4.0, guided_band=2.0)
