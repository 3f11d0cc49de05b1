"""calibration.track_problem and the time model's views: shapes, reference values on exact
observations, and properties."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sfm_pseudo.calibration.timing import camera_motion, timed_views, trigger_poses
from sfm_pseudo.calibration.track_problem import TrackProblem, information, renumber
from sfm_pseudo.testing import rig_scene
from sfm_pseudo.tracks import connected_tracks


@pytest.fixture(scope="module")
def exact():
    """A rig over 3 frames, observed without noise or wrong matches, and its tracks."""
    g, m, truth = rig_scene(None, frames=3, seed=5, noise_px=0.0, outliers=0.0, n_points=800)
    track = connected_tracks(g, np.ones(len(g.edges), bool))
    return g, track


def test_exact_observations_reproject_exactly(exact):
    g, track = exact
    p = TrackProblem(g, track)
    r = p.weigh(p.R0, p.c).residuals(p.R0, p.c)
    assert r.shape == (2 * len(p.track),)
    assert np.abs(r).max() < 1e-4  # px; far points solve to about 1e-5


def test_a_turned_camera_moves_its_residuals_only_where_it_looks(exact):
    g, track = exact
    p = TrackProblem(g, track)
    p.weigh(p.R0, p.c)
    rotvec = np.zeros((len(g.ring), 3))
    rotvec[2, 1] = np.radians(0.2)
    r = p.residuals(*p.rotated(rotvec)).reshape(-1, 2)
    assert np.abs(r).max() > 0.5  # 0.2 degrees is about a pixel at this focal length
    # the tracks that camera 2 does not see stay exact
    seen = np.zeros(int(p.track.max()) + 1, bool)
    seen[p.track[p.cam == 2]] = True
    assert np.abs(r[~seen[p.track]]).max() < 1e-4


def test_no_time_offset_is_the_given_poses(exact):
    g, track = exact
    p = TrackProblem(g, track)
    motion = camera_motion(g)
    Rw, c = timed_views(p, motion, np.zeros(len(g.ring)), 0.0, None)
    np.testing.assert_allclose(Rw, p.R0, atol=1e-12)
    np.testing.assert_allclose(c, p.c, atol=1e-12)
    # a trigger offset moves a view as trigger_poses moves its image
    dt = np.linspace(-0.1, 0.1, len(g.ring))
    Rw, c = timed_views(p, motion, dt, 0.0, np.full(len(g.ring), 384.0))
    W = trigger_poses(g, motion, dt)[p.img]
    np.testing.assert_allclose(c, W[:, :3, 3], atol=1e-9)
    np.testing.assert_allclose(Rw, W[:, :3, :3], atol=1e-9)


def test_information_scales_with_the_noise_it_measures(exact):
    """The information is J^T W J over the residuals' measured spread squared: twice the pixel
    noise, a quarter of the information (the Jacobian is the same), so the 1-sigma of every
    direction doubles."""
    g, track = exact
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 1.0, g.uv.shape)
    infos = []
    for sigma in (0.3, 0.6):
        p = TrackProblem(dataclasses.replace(g, uv=g.uv + sigma * noise), track)
        p.weigh(p.R0, p.c)
        fun = lambda x, p=p: p.residuals(*p.rotated(x.reshape(-1, 3)))  # noqa: E731
        infos.append(information(fun, np.zeros(3 * len(g.ring)), 3.0))
    assert infos[0].shape == (18, 18)
    ratio = np.trace(infos[0]) / np.trace(infos[1])
    assert ratio == pytest.approx(4.0, rel=0.1)


def test_renumber_keeps_the_chosen_tracks_in_order():
    track = np.array([3, -1, 0, 3, 1, 0])
    np.testing.assert_array_equal(renumber(track, np.array([3, 0]), 4), [0, -1, 1, 0, -1, 1])
