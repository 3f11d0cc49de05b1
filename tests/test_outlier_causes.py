"""The classes of gross errors (issue 50): a right match on wrong geometry, a wrong match along
the epipolar line, a point with no other view, a ground-truth window at a depth edge."""

from __future__ import annotations

import numpy as np

from sfm_pseudo.outlier_causes import (
    ALONE,
    EDGE,
    GEOMETRY,
    WRONG,
    cause_table,
    classify,
    edge_chance,
    gt_reprojection,
    lift,
    project,
    window_near,
)

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])


def _pose(x: float) -> np.ndarray:
    W = np.eye(4)
    W[0, 3] = x
    return W


def test_lift_and_project_are_inverse():
    rng = np.random.default_rng(0)
    uv = rng.uniform([0, 0], [640, 480], (50, 2))
    z = rng.uniform(1, 80, 50)
    W = _pose(0.3)
    Q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    W[:3, :3] = Q * np.sign(np.linalg.det(Q))  # a rotation, det +1
    X = lift(uv, z, K, W)
    back = project(X, np.repeat(K[None], 50, 0), np.repeat(W[None], 50, 0))
    np.testing.assert_allclose(back, uv, atol=1e-8)


def test_a_right_match_on_wrong_geometry_and_a_look_alike_on_the_line():
    """Camera A at the origin, B 1 m to its right. The true point is 20 m away along A's ray
    through the image centre. Point 0: B saw the true point, and the depth came out at 30 m
    (wrong geometry); point 1: B saw a look-alike 35 m along the same ray (on the epipolar line);
    point 2: a track with no other view; point 3: within 10% of the truth."""
    poses = np.stack([_pose(0.0), _pose(1.0)])
    Ks = np.repeat(K[None], 2, 0)
    uv_a = np.array([[320.0, 240.0]] * 4)
    X_true = lift(uv_a[:1], np.array([20.0]), K, poses[0])
    X_far = lift(uv_a[:1], np.array([35.0]), K, poses[0])
    in_b = project(np.vstack([X_true, X_far]), Ks, poses[[1, 1]])
    obs_track = np.array([0, 0, 1, 1, 2, 3, 3])
    obs_image = np.array([0, 1, 0, 1, 0, 0, 1])
    obs_uv = np.vstack([uv_a[0], in_b[0], uv_a[1], in_b[1], uv_a[2], uv_a[3], in_b[0]])
    depth = np.array([30.0, 35.0, 30.0, 20.5])
    gt = np.full(4, 20.0)
    X_gt = lift(uv_a, gt, K, poses[0])
    r = gt_reprojection(
        np.arange(4), np.zeros(4, int), X_gt, obs_track, obs_image, obs_uv, Ks, poses
    )
    assert r[0] < 1e-6 and r[1] > 5 and np.isnan(r[2]) and r[3] < 1e-6
    cls = classify(depth, gt, np.zeros(4, bool), r, tolerance_px=1.0)
    assert cls.tolist() == [GEOMETRY, WRONG, ALONE, None]
    # a window that holds a return at the pseudo depth: the lookup, not the point, is in doubt
    cls = classify(depth, gt, np.array([False, True, False, False]), r, tolerance_px=1.0)
    assert cls[1] == EDGE


def test_gt_reprojection_pairs_each_point_with_its_track_s_other_views():
    """Against a loop over points and observations, on random tracks of 1-4 views."""
    rng = np.random.default_rng(3)
    n_img, n_tracks = 5, 40
    poses = np.stack([_pose(0.5 * i) for i in range(n_img)])
    Ks = np.repeat(K[None], n_img, 0)
    obs_track, obs_image = [], []
    for t in range(n_tracks):
        imgs = rng.choice(n_img, rng.integers(1, 5), replace=False)
        obs_track += [t] * len(imgs)
        obs_image += list(imgs)
    obs_track, obs_image = np.array(obs_track + [-1]), np.array(obs_image + [0])
    obs_uv = rng.uniform([0, 0], [640, 480], (len(obs_track), 2))
    points = rng.choice(np.flatnonzero(obs_track >= 0), 30, replace=False)
    X = rng.uniform([-5, -2, 5], [5, 2, 40], (30, 3))
    got = gt_reprojection(
        obs_track[points], obs_image[points], X, obs_track, obs_image, obs_uv, Ks, poses
    )
    for k, p in enumerate(points):
        others = np.flatnonzero((obs_track == obs_track[p]) & (obs_image != obs_image[p]))
        if not len(others):
            assert np.isnan(got[k])
            continue
        uv = project(
            np.repeat(X[k][None], len(others), 0), Ks[obs_image[others]], poses[obs_image[others]]
        )
        assert got[k] == np.linalg.norm(uv - obs_uv[others], axis=1).max()


def test_window_near_sees_a_return_at_the_pseudo_depth():
    img = np.zeros((10, 10), np.float32)
    img[5, 5], img[5, 7] = 10.0, 30.0  # a foreground and a background return
    uv = np.array([[5.0, 5.0], [5.0, 5.0], [1.0, 1.0]])
    near = window_near(img, uv, np.array([29.0, 20.0, 10.0]), radius=2)
    assert near.tolist() == [True, False, False]


def test_the_edge_class_s_chance_level_moves_the_depth_away_from_the_truth():
    """An outlier on a foreground return (the pixel's ground truth the background behind it)
    finds the return; moved as far again from the truth (x0.75, nearer) it finds none, and a
    depth between two returns finds one only when moving it lands on the other."""
    img = np.zeros((20, 20), np.float32)
    img[10, 10], img[10, 14] = 10.0, 30.0
    uv = np.array([[10.0, 10.0], [10.0, 10.0]])
    depth, gt = np.array([10.0, 22.5]), np.array([30.0, 30.0])
    assert window_near(img, uv, depth, radius=4).tolist() == [True, False]
    # 10 -> 7.5 finds nothing; 22.5 -> 16.9 neither
    assert edge_chance(img, uv, depth, gt, radius=4).tolist() == [False, False]
    # farther than the truth: divided, 7.5 -> 10 lands on the foreground return
    assert edge_chance(img, uv, np.array([7.5, 7.5]), np.array([5.0, 5.0]), radius=4).tolist() == [
        True,
        True,
    ]


def test_cause_table_counts_what_is_left_without_the_edge_class():
    """Thirty scored points: 27 within 10%, one edge outlier, two wrong matches (reprojecting
    20 px off; the right ones within 1 px), one unscored: 2 of 30 are left off without the
    edge class, and one of the three outliers would meet a return by chance."""
    n = 27
    depth = np.array([10.0] * n + [5.0, 5.0, 5.0, 8.0])
    gt = np.array([10.0] * (n + 3) + [np.nan])
    near = np.array([False] * n + [True, False, False, False])
    reproj = np.array([0.5] * n + [20.0, 20.0, 20.0, np.nan])
    chance = np.array([False] * n + [False, True, False, False])
    t = cause_table(depth, gt, near, reproj, chance=chance, edge_radius=7)
    assert t["classes"][EDGE]["outliers"] == 1 and t["classes"][WRONG]["outliers"] == 2
    assert t["share_of_scored_without_edge"] == 2 / 30
    assert t["edge_chance_share"] == 1 / 3 and t["edge_radius_px"] == 7
