"""A planted repeated texture (issue 50): the left facades of the rendered street wear one
pattern that repeats every metre along it, look-alikes along the epipolar lines of the side
cameras and of the car's motion. The gross errors it adds are wrong matches, and the cause
table says so (sfm_pseudo/outlier_causes.py); rendered depth is the truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sfm_pseudo.config import EvalConfig
from sfm_pseudo.evaluate_pseudo import evaluate_pseudo
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.street import make_world, with_repeated_facades
from sfm_pseudo.synthetic import make_synthetic
from sfm_pseudo.triangulate import triangulate


def test_the_facades_repeat_and_nothing_else_changes():
    street = make_world(5)
    planted = with_repeated_facades(street, 1.0)
    facades = planted.period > 0
    assert 5 <= facades.sum() < len(street.lo) // 2
    assert np.all(street.lo[facades, 1] > 0)  # the left side of the street only
    np.testing.assert_array_equal(planted.lo, street.lo)
    assert street.period is None


@pytest.fixture(scope="module")
def outliers(tmp_path_factory):
    """pseudo_eval.json's outliers of the street of seed 5 (3 frames, 320x192), without and
    with the planted texture, each triangulated with the defaults."""
    root = tmp_path_factory.mktemp("repeated")
    found = {}
    for period in (0.0, 1.0):
        manifest = make_synthetic(
            root / f"scene{period:g}", frames=3, seed=5, size=(320, 192), repeated_m=period
        )
        out = root / f"out{period:g}"
        extract_matches(manifest, out)
        triangulate(manifest, out)
        _, path, _ = evaluate_pseudo(manifest, out, EvalConfig(pictures=False))
        found[period] = json.loads(path.read_text())["outliers"]
    return found


def test_the_errors_a_repeated_texture_adds_are_wrong_matches(outliers):
    plain, planted = outliers[0.0], outliers[1.0]
    added = planted["overall"]["outliers"] - plain["overall"]["outliers"]
    assert added >= 10  # the planted look-alikes do fool the matching
    wrong = [o["by_cause"]["classes"]["wrong match"]["outliers"] for o in (plain, planted)]
    assert wrong[1] - wrong[0] >= 0.9 * added


def test_inlier_prob_doubts_the_wrong_matches(outliers):
    """The planted look-alikes' gross errors sit in the highest quartile of 1 - inlier_prob
    (sfm_pseudo.inlier): evaluate-pseudo's by_doubt_quartile, against rendered depth."""
    planted = outliers[1.0]
    quartiles = planted["by_doubt_quartile"]
    assert [q["quartile"] for q in quartiles] == [1, 2, 3, 4]
    assert quartiles[3]["outliers"] >= 0.9 * planted["overall"]["outliers"]
    assert quartiles[0]["share"] <= 0.25 * quartiles[3]["share"]
