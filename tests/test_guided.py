"""Guided search (sfm_pseudo.guided): the candidates under the epipolar band and the depth
segment, against brute force with the geometry applied independently (projected 3-D points);
blocking and batching never change the answer; the whole-line check of match_descriptors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.distance import cdist

from sfm_pseudo import geometry as geo
from sfm_pseudo.config import MatchConfig
from sfm_pseudo.guided import Guide, guided_two_nearest, segments
from sfm_pseudo.matching import match_descriptors, match_queries

K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
BASELINES = {  # cam_b_from_cam_a: rotation vector, translation (m)
    "side pair": ([0.05, 0.6, 0.02], [-1.0, 0.1, 0.3]),  # epipoles outside the images
    "forward motion": ([0.01, 0.02, 0.0], [0.05, 0.02, -1.0]),  # epipoles inside
    "parallel": ([0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]),  # epipoles at infinity
    "far ahead": ([0.0, 0.01, 0.0], [0.1, 0.0, -3.0]),  # near points behind b: half-lines
}


def _unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _pose(motion):
    w, t = BASELINES[motion]
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(w, np.float64))[0]
    T[:3, 3] = t
    return T


def _problem(seed=3, n_a=700, n_b=900, motion="side pair"):
    """Random keypoints and descriptors in two views of a real relative pose."""
    rng = np.random.default_rng(seed)
    uv_a = rng.uniform([0, 0], [640, 480], size=(n_a, 2))
    uv_b = rng.uniform([0, 0], [640, 480], size=(n_b, 2))
    desc_a = _unit(rng.normal(size=(n_a, 128))).astype(np.float32)
    desc_b = _unit(rng.normal(size=(n_b, 128))).astype(np.float32)
    return uv_a, desc_a, uv_b, desc_b, _pose(motion)


def _in_band(F, uv_a, uv_b, band):
    d_b, d_a = geo.epipolar_distances(F, uv_a[:, None, :], uv_b[None, :, :])
    return (d_a <= band) & (d_b <= band)


def _on_segment(T, uv_a, uv_b, band, near):
    """(A, B) bool: b's keypoint within `band` of the image of a's ray at depths [near, inf),
    along the line, from the ray's 3-D points projected into b (sampled densely; depths where
    the point is behind b are left out)."""
    rays = (np.linalg.inv(K) @ geo.homogeneous(uv_a).T).T  # z = 1: the depth
    z_behind = -T[2, 3] / (rays @ T[2, :3])  # depth at which the point crosses b's plane
    out = np.zeros((len(uv_a), len(uv_b)), bool)
    for i, ray in enumerate(rays):
        lo = near if not (z_behind[i] > near) else z_behind[i] * (1 + 1e-9)
        depths = np.geomspace(lo, 1e9, 4000)
        X = depths[:, None] * ray[None] @ T[:3, :3].T + T[:3, 3]
        keep = X[:, 2] > 0
        p = X[keep, :2] / X[keep, 2:] * K[0, 0] + K[:2, 2]
        if len(p) < 2:
            continue
        d = p[-1] - p[0]
        d = d / np.linalg.norm(d)
        s_pts = (p - p[0]) @ d
        s = (uv_b - p[0]) @ d
        out[i] = (s >= s_pts.min() - band) & (s <= s_pts.max() + band)
    return out


def _reference(desc_a, desc_b, ok):
    D = cdist(desc_a.astype(np.float64), desc_b.astype(np.float64))
    D[~ok] = np.inf
    return D


def _check(D, idx, dist):
    want = np.sort(D, 1)[:, :2]
    np.testing.assert_allclose(dist, want, atol=1e-3)
    has = np.isfinite(want[:, 0])
    rows = np.flatnonzero(has)
    # the index names a neighbour at that distance (near-ties may come in either order)
    np.testing.assert_allclose(D[rows, idx[has]], want[has, 0], atol=1e-3)
    assert np.all(idx[~has] == -1)


@pytest.mark.parametrize("motion", ["side pair", "forward motion", "parallel"])
@pytest.mark.parametrize("block", [1, 64, 100_000])
def test_whole_line_search_equals_masked_brute_force(motion, block):
    uv_a, desc_a, uv_b, desc_b, T = _problem(motion=motion)
    band = {"side pair": 12.0, "forward motion": 1.0, "parallel": 0.5}[motion]
    F = geo.fundamental_matrix(K, K, T)
    D = _reference(desc_a, desc_b, _in_band(F, uv_a, uv_b, band))
    (i_ab, d_ab), (i_ba, d_ba) = guided_two_nearest(
        desc_a, uv_a, desc_b, uv_b, Guide(F, band), block=block
    )
    _check(D, i_ab, d_ab)
    _check(D.T, i_ba, d_ba)
    counts = np.isfinite(D).sum(1)
    assert counts.min() < 2 < counts.max()  # the problem has both crowded and lonely keypoints


@pytest.mark.parametrize("motion", sorted(BASELINES))
def test_segment_search_equals_brute_force_on_the_projected_segment(motion):
    uv_a, desc_a, uv_b, desc_b, T = _problem(motion=motion, n_a=300, n_b=1500)
    band, near = 8.0, 1.5
    guide = Guide.from_pose(K, K, T, band=band, near=near)
    ok = _in_band(guide.F, uv_a, uv_b, band) & _on_segment(T, uv_a, uv_b, band, near)
    D = _reference(desc_a, desc_b, ok)
    (i_ab, d_ab), (i_ba, d_ba) = guided_two_nearest(desc_a, uv_a, desc_b, uv_b, guide)
    _check(D, i_ab, d_ab)
    _check(D.T, i_ba, d_ba)
    # the segment is a real restriction: the band holds more candidates
    assert ok.sum() < 0.8 * _in_band(guide.F, uv_a, uv_b, band).sum()


@pytest.mark.parametrize("motion", ["side pair", "forward motion"])
def test_blocks_and_batches_do_not_change_the_answer(motion):
    """The batched path (what a GPU runs: padded blocks in one product) and every block size
    give the CPU's per-block answer."""
    uv_a, desc_a, uv_b, desc_b, T = _problem(motion=motion, n_a=1500, n_b=1500)
    guide = Guide.from_pose(K, K, T, band=10.0, near=1.5)
    ref = guided_two_nearest(desc_a, uv_a, desc_b, uv_b, guide, block=128, budget=1)
    for block, budget in ((16, 1), (128, 1 << 25), (37, 1 << 14)):
        got = guided_two_nearest(desc_a, uv_a, desc_b, uv_b, guide, block=block, budget=budget)
        for (i0, d0), (i1, d1) in zip(ref, got):
            np.testing.assert_array_equal(i0, i1)
            np.testing.assert_allclose(d0, d1, atol=1e-6)


@pytest.mark.skipif(
    not __import__("torch").cuda.is_available(), reason="no CUDA device: the CPU runs the batches"
)
def test_cuda_gives_the_cpu_matches():
    uv_a, desc_a, uv_b, desc_b, T = _problem(motion="forward motion", n_a=3000, n_b=3000)
    desc_b[:2000] = _unit(desc_a[:2000] + 0.05).astype(np.float32)
    guide = Guide.from_pose(K, K, T, band=10.0, near=1.5)
    cpu = match_descriptors(desc_a, desc_b, MatchConfig(), uv_a, uv_b, guide=guide)
    gpu = match_descriptors(desc_a, desc_b, MatchConfig(), uv_a, uv_b, guide=guide, device="cuda")
    np.testing.assert_array_equal(cpu[0], gpu[0])
    np.testing.assert_allclose(cpu[1], gpu[1], atol=1e-5)


def test_reversed_guide_is_the_pose_inverted():
    T = _pose("side pair")
    g = Guide.from_pose(K, 1.1 * K, T, band=4.0, near=2.0).reversed()
    want = Guide.from_pose(1.1 * K, K, geo.invert_pose(T), band=4.0, near=2.0)
    np.testing.assert_allclose(g.H, want.H, atol=1e-12)
    np.testing.assert_allclose(g.e, want.e, atol=1e-9)
    cos = np.sum(g.F * want.F) / np.linalg.norm(g.F) / np.linalg.norm(want.F)
    assert abs(abs(cos) - 1) < 1e-12


def test_no_baseline_and_empty_inputs():
    uv, desc = np.zeros((3, 2)), _unit(np.ones((3, 128))).astype(np.float32)
    (idx, dist), (ridx, rdist) = guided_two_nearest(
        desc, uv, desc, uv, Guide(np.zeros((3, 3)), 4.0)
    )
    assert np.all(idx == -1) and np.all(np.isinf(dist)) and np.all(ridx == -1)
    (idx, dist), rev = guided_two_nearest(
        desc[:0], uv[:0], desc, uv, Guide(np.eye(3), 4.0), reverse=False
    )
    assert idx.shape == (0,) and dist.shape == (0, 2) and rev is None
    seg = segments(Guide(np.zeros((3, 3)), 4.0), uv, uv)
    assert seg.shape == (3, 6) and np.all(seg[:, :3] == 0) and np.all(seg[:, 3] == 1)


def _repeated_texture(twin_depth: float | None):
    """200 keypoints of a on a plane 10 m away, each matched by a noisy copy in b at its true
    place, among 2,000 random keypoints in each image (every keypoint has rivals to weigh its
    ratio against); with twin_depth, a second copy on the epipolar line, where a point at that
    depth would appear (a repeated texture along the line)."""
    rng = np.random.default_rng(11)
    T = _pose("parallel")
    uv = rng.uniform([300, 40], [620, 440], size=(200, 2))
    rays = (np.linalg.inv(K) @ geo.homogeneous(uv).T).T

    def seen(depth):
        X = depth * rays @ T[:3, :3].T + T[:3, 3]
        return X[:, :2] / X[:, 2:] * K[0, 0] + K[:2, 2]

    def noisy(d):
        return _unit(d + rng.normal(scale=0.05, size=d.shape))

    desc = _unit(rng.normal(size=(200, 128)))
    uv_a = np.concatenate([uv, rng.uniform([0, 0], [640, 480], size=(2000, 2))])
    desc_a = np.concatenate([desc, _unit(rng.normal(size=(2000, 128)))])
    uv_b = [seen(10.0), rng.uniform([0, 0], [640, 480], size=(2000, 2))]
    desc_b = [noisy(desc), _unit(rng.normal(size=(2000, 128)))]
    if twin_depth is not None:
        uv_b.append(seen(twin_depth))
        desc_b.append(noisy(desc))
    f32 = np.float32
    return uv_a, desc_a.astype(f32), np.concatenate(uv_b), np.concatenate(desc_b).astype(f32), T


@pytest.mark.parametrize("twin_depth", [1.6, None])
def test_a_look_alike_off_the_segment_makes_a_match_ambiguous(twin_depth):
    """A twin at 1.6 m lies outside the segment [2 m, inf) that the search compares, but on the
    line: the whole-line check refuses the match, as unguided-by-depth matching would."""
    uv_a, desc_a, uv_b, desc_b, T = _repeated_texture(twin_depth)
    guide = Guide.from_pose(K, K, T, band=4.0, near=2.0)
    matches, ratio = match_descriptors(desc_a, desc_b, MatchConfig(), uv_a, uv_b, guide=guide)
    line, _ = match_descriptors(desc_a, desc_b, MatchConfig(), uv_a, uv_b, guide=guide.whole_line())
    planted = matches[matches[:, 0] < 200]
    if twin_depth is None:
        assert np.all(planted[:, 0] == planted[:, 1]) and len(planted) >= 190
    else:
        assert len(planted) <= 5 and np.sum(line[:, 0] < 200) <= 5
    assert np.all(ratio < 0.75)


def _seen(rng, n_a: int, n_b: int, motion: str, *, noise: float):
    """_problem with each a keypoint seen in b at a depth of 2-30 m (1 px noise), its
    descriptor a noisy copy."""
    uv_a, desc_a, uv_b, desc_b, T = _problem(
        seed=int(rng.integers(1000)), n_a=n_a, n_b=n_b, motion=motion
    )
    rays = (np.linalg.inv(K) @ geo.homogeneous(uv_a).T).T * rng.uniform(2, 30, (n_a, 1))
    X = rays @ T[:3, :3].T + T[:3, 3]
    uv_b[:n_a] = X[:, :2] / X[:, 2:] * K[0, 0] + K[:2, 2] + rng.normal(scale=1.0, size=(n_a, 2))
    desc_b[:n_a] = _unit(desc_a + rng.normal(scale=noise, size=desc_a.shape)).astype(np.float32)
    return uv_a, desc_a, uv_b, desc_b, T


@pytest.mark.parametrize("motion", ["side pair", "forward motion"])
def test_segment_matches_with_the_line_check_equal_brute_force(motion):
    """match_descriptors with a depth segment = the mutual ratio matches of the whole band
    (brute force) whose match lies on the segment; and the band's look-alikes do refuse some
    of what the segment alone would keep."""
    rng = np.random.default_rng(4)
    uv_a, desc_a, uv_b, desc_b, T = _seen(rng, 400, 1200, motion, noise=0.08)
    # look-alikes of a quarter of them on their lines beyond infinity (off the segment): the
    # true place mirrored about the image of the point at infinity
    inf = (np.linalg.inv(K) @ geo.homogeneous(uv_a[:100]).T).T @ T[:3, :3].T
    inf = inf[:, :2] / inf[:, 2:] * K[0, 0] + K[:2, 2]
    uv_b[400:500] = 2 * inf - uv_b[:100]
    desc_b[400:500] = _unit(desc_a[:100] + rng.normal(scale=0.08, size=(100, 128)))
    band, near = 10.0, 1.5
    guide = Guide.from_pose(K, K, T, band=band, near=near)
    line = _in_band(guide.F, uv_a, uv_b, band)
    on_seg = _on_segment(T, uv_a, uv_b, band, near)
    whole = _reference(desc_a, desc_b, line)

    def ratio_ok(D):
        two = np.sort(D, 1)[:, :2]
        return np.isfinite(two[:, 1]) & (two[:, 0] < 0.75 * two[:, 1])

    def mutual(D):
        nn, back = np.argmin(D, 1), np.argmin(D, 0)
        keep = ratio_ok(D) & (back[nn] == np.arange(len(nn))) & ratio_ok(D.T)[nn]
        return {(i, nn[i]) for i in np.flatnonzero(keep)}

    want = {(i, j) for i, j in mutual(whole) if on_seg[i, j]}
    got, _ = match_descriptors(desc_a, desc_b, MatchConfig(), uv_a, uv_b, guide=guide)
    assert {tuple(p) for p in got} == want and len(want) > 20
    assert len(mutual(_reference(desc_a, desc_b, line & on_seg)) - want) > 5


@pytest.mark.parametrize("motion", sorted(BASELINES))
def test_both_paths_to_the_segment_matches_agree(motion):
    """Segment first then the survivors' lines, or the whole band then the segment: the same
    matches and ratios."""
    from sfm_pseudo.matching import match_on_segment

    uv_a, desc_a, uv_b, desc_b, T = _seen(np.random.default_rng(8), 800, 1500, motion, noise=0.1)
    guide = Guide.from_pose(K, K, T, band=10.0, near=1.5)
    seg = match_on_segment(desc_a, desc_b, MatchConfig(), uv_a, uv_b, guide, path="segment")
    line = match_on_segment(desc_a, desc_b, MatchConfig(), uv_a, uv_b, guide, path="line")
    np.testing.assert_array_equal(seg[0], line[0])
    np.testing.assert_allclose(seg[1], line[1], atol=1e-5)
    assert len(seg[0]) > 100


def test_guided_matching_keeps_every_unguided_match_inside_the_band():
    """Removing off-line candidates can only lower the ratio and keep the mutual nearest pair;
    the one exception is a keypoint left with a single candidate (no ratio: rejected)."""
    rng = np.random.default_rng(5)
    uv_a, desc_a, uv_b, desc_b, T = _problem(seed=5, n_a=600, n_b=600)
    F = geo.fundamental_matrix(K, K, T)
    # Put a noisy copy of each a descriptor at a b keypoint near a's epipolar line.
    lines = geo.homogeneous(uv_a) @ F.T
    n = np.hypot(lines[:, 0], lines[:, 1])
    foot = uv_a[:400] + rng.normal(scale=30, size=(400, 2))
    s = (np.sum(lines[:400, :2] * foot, 1) + lines[:400, 2]) / n[:400]
    uv_b[:400] = foot - (s / n[:400])[:, None] * lines[:400, :2] + rng.normal(size=(400, 2))
    desc_b[:400] = _unit(desc_a[:400] + rng.normal(scale=0.04, size=(400, 128)))
    band = 8.0
    free, _ = match_descriptors(desc_a, desc_b, MatchConfig())
    guided, ratio = match_descriptors(
        desc_a, desc_b, MatchConfig(), uv_a, uv_b, guide=Guide(F, band)
    )
    d_b, d_a = geo.epipolar_distances(F, uv_a[free[:, 0]], uv_b[free[:, 1]])
    crowded = _in_band(F, uv_a, uv_b, band)
    two = (crowded.sum(1)[free[:, 0]] >= 2) & (crowded.sum(0)[free[:, 1]] >= 2)
    inside = {tuple(p) for p in free[(d_a <= band) & (d_b <= band) & two]}
    got = {tuple(p) for p in guided}
    assert len(inside) > 300 and inside <= got
    d_b, d_a = geo.epipolar_distances(F, uv_a[guided[:, 0]], uv_b[guided[:, 1]])
    assert np.all((d_a <= band + 1e-6) & (d_b <= band + 1e-6)) and np.all(ratio < 0.75)


def test_query_matching_on_a_segment_equals_full_matching_on_the_subset():
    """match_queries with a depth segment gives match_descriptors' answer for its queries (the
    whole band's matches on the segment), as the temporal pairs without motion stereo use it."""
    uv_a, desc_a, uv_b, desc_b, T = _seen(
        np.random.default_rng(6), 800, 1500, "side pair", noise=0.1
    )
    # the first 100 seen at 0.8 m instead: nearer than the segment
    X = (np.linalg.inv(K) @ geo.homogeneous(uv_a[:100]).T).T * 0.8 @ T[:3, :3].T + T[:3, 3]
    uv_b[:100] = X[:, :2] / X[:, 2:] * K[0, 0] + K[:2, 2]
    guide = Guide.from_pose(K, K, T, band=10.0, near=1.5)
    full, _ = match_descriptors(desc_a, desc_b, MatchConfig(), uv_a, uv_b, guide=guide)
    queries = np.arange(0, len(desc_a), 2)
    sub, _ = match_queries(
        desc_a, desc_b, queries, MatchConfig(), uv_a=uv_a, uv_b=uv_b, guide=guide
    )
    np.testing.assert_array_equal(sub, full[np.isin(full[:, 0], queries)])
    line, _ = match_queries(
        desc_a, desc_b, queries, MatchConfig(), uv_a=uv_a, uv_b=uv_b, guide=guide.whole_line()
    )
    assert len(sub) > 50 and len(line) > len(sub)  # the segment does remove some


def test_query_matching_equals_full_matching_on_the_subset():
    uv_a, desc_a, uv_b, desc_b, T = _problem(seed=9)
    desc_b[:500] = _unit(
        desc_a[:500] + 0.3 * _unit(np.random.default_rng(1).normal(size=(500, 128)))
    )
    uv_b[:500] = uv_a[:500]  # on its epipolar line only by chance: some survive the band
    guide = Guide(geo.fundamental_matrix(K, K, T), 40.0)
    full, _ = match_descriptors(desc_a, desc_b, MatchConfig(), uv_a, uv_b, guide=guide)
    queries = np.arange(0, len(desc_a), 2)
    sub, _ = match_queries(
        desc_a, desc_b, queries, MatchConfig(), uv_a=uv_a, uv_b=uv_b, guide=guide
    )
    np.testing.assert_array_equal(sub, full[np.isin(full[:, 0], queries)])
    assert len(sub) > 10
