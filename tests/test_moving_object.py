"""An object that moves (issue 50): a car passing the rig in the next lane, rendered
(make_synthetic(passing_speed=...)). At one instant it is a rigid surface, so the rig pairs may
triangulate it; over time it breaks the static world that motion stereo assumes, and a track that
joins its views over frames must not survive. Rendered depth is the truth."""

from __future__ import annotations

import numpy as np
import pytest

from sfm_pseudo.cache import pseudo_depth_path
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.street import make_world, with_passing_car, world_at
from sfm_pseudo.synthetic import make_synthetic
from sfm_pseudo.triangulate import triangulate


def test_world_at_moves_the_passing_car_and_nothing_else():
    street = with_passing_car(make_world(5))
    later = world_at(street, 2.0, 1.5)
    moved = np.any(later.lo != street.lo, axis=1)
    assert moved.tolist() == street.lane.tolist() and moved.sum() == 1
    np.testing.assert_allclose((later.lo - street.lo)[moved], [[3.0, 0.0, 0.0]])
    # its texture rides with it: a point fixed on the car keeps its texture coordinates
    np.testing.assert_allclose((later.tex_offset - street.tex_offset)[moved], [[-3.0, 0.0]])
    assert world_at(make_world(5), 2.0, 1.5).lo.tolist() == make_world(5).lo.tolist()


@pytest.fixture(scope="module")
def passing(tmp_path_factory):
    """The street of seed 5 over 3 frames at 320x192, without and with a car overtaking the rig
    at twice its speed; each triangulated with the defaults."""
    root = tmp_path_factory.mktemp("passing")
    out = {}
    for speed in (0.0, 2.0):
        manifest = make_synthetic(
            root / f"scene{speed:g}", frames=3, seed=5, size=(320, 192), passing_speed=speed
        )
        extract_matches(manifest, root / f"out{speed:g}")
        triangulate(manifest, root / f"out{speed:g}")
        out[speed] = (manifest, root / f"out{speed:g}")
    return out


def _points(manifest, out, still=None):
    """(abs rel of every written point, whether it lies on what differs from `still`'s depth)."""
    import h5py

    m = load_manifest(manifest, check_images=False)
    other = None if still is None else load_manifest(still, check_images=False)
    rel, moved = [], []
    with h5py.File(pseudo_depth_path(out, m.scene), "r") as f:
        for k, frame in enumerate(m.frames):
            for name in m.ring:
                uv, z = f[f"{frame.id}/{name}/uv"][()], f[f"{frame.id}/{name}/depth"][()]
                gt = np.load(frame.depth[name])
                u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
                rel.append(np.abs(z - gt[v, u]) / gt[v, u])
                if other is not None:
                    base = np.load(other.frames[k].depth[name])
                    moved.append((np.abs(gt - base) > 0.05 * base)[v, u])
    return np.concatenate(rel), (np.concatenate(moved) if moved else None)


def test_a_passing_car_adds_no_gross_errors(passing):
    still_rel, _ = _points(*passing[0.0])
    rel, on_car = _points(*passing[2.0], still=passing[0.0][0])
    assert on_car.sum() >= 5  # the rig pairs see the car at each instant
    assert (rel[on_car] > 0.1).sum() <= 1  # and its points are right
    # nothing joined its views over time into a wrong depth
    assert (rel > 0.1).mean() <= (still_rel > 0.1).mean() + 0.002


def test_the_passing_cars_right_points_are_not_doubted(passing):
    """First, do no harm: the car is a few points in front of a far background, but they agree
    with each other, so inlier_prob (sfm_pseudo.inlier) does not doubt them."""
    import h5py

    manifest, out = passing[2.0]
    _, on_car = _points(manifest, out, still=passing[0.0][0])
    m = load_manifest(manifest, check_images=False)
    with h5py.File(pseudo_depth_path(out, m.scene), "r") as f:
        prob = np.concatenate(
            [f[f"{frame.id}/{name}/inlier_prob"][()] for frame in m.frames for name in m.ring]
        )
    assert on_car.sum() >= 5
    assert np.mean(prob[on_car] > 0.5) >= 0.8
