"""Where the gross errors are (issue 50, step 1): the outlier table by depth, kind, views and
sigma quartile, against hand-made points and through evaluate-pseudo on a rendered scene."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sfm_pseudo.outliers import outlier_table, summary_line, views_per_point


def test_the_table_counts_what_was_planted():
    # 100 points at 5 m and 100 at 50 m; 10 near and 40 far ones off by 30%; sigma large
    # exactly on the far wrong ones
    gt = np.r_[np.full(100, 5.0), np.full(100, 50.0), np.nan]
    depth = gt.copy()
    depth[:10] *= 1.3
    depth[100:140] *= 1.3
    depth[-1] = 7.0  # unscored
    sigma = np.r_[np.linspace(0.01, 0.02, 200), 0.01] * depth  # distinct: quartiles of 50
    sigma[100:140] = 0.2 * depth[100:140]
    kind = np.array(["rig pair"] * 100 + ["motion stereo"] * 100 + ["rig pair"], dtype=object)
    views = np.r_[np.full(100, 2), np.full(100, 6), 2]
    t = outlier_table(depth, gt, sigma, kind, views)
    assert t["overall"] == {"points": 200, "outliers": 50, "share": 0.25}
    assert t["by_depth"]["0-10 m"]["share"] == 0.1 and t["by_depth"]["40-80 m"]["share"] == 0.4
    assert t["by_depth"]["80+ m"]["points"] == 0 and t["by_depth"]["80+ m"]["share"] is None
    assert t["by_kind"]["motion stereo"]["outliers"] == 40
    assert t["by_views"]["2-2"]["share"] == 0.1 and t["by_views"]["6+"]["share"] == 0.4
    # the highest sigma quartile: the 40 far outliers and the 10 highest of the ramp; the
    # lowest: the first 50 of the ramp, which hold the 10 near outliers
    assert t["by_sigma_quartile"][3]["share"] == pytest.approx(40 / 50)
    assert t["by_sigma_quartile"][0]["share"] == pytest.approx(10 / 50)
    assert t["ranking"] == pytest.approx(4.0)
    assert "25.0% of 200 scored" in summary_line(t)


def test_views_count_every_written_observation_of_a_track():
    all_tracks = np.array([0, 0, 0, 1, 1, 2, -1])
    np.testing.assert_array_equal(
        views_per_point(np.array([0, 1, 2, -1]), all_tracks), [3, 2, 1, 0]
    )


def test_evaluate_pseudo_reports_and_draws_the_outliers(surround_scene, surround_pseudo, tmp_path):
    import shutil

    from sfm_pseudo.config import EvalConfig
    from sfm_pseudo.evaluate_pseudo import evaluate_pseudo

    out = tmp_path / "out"
    shutil.copytree(surround_pseudo, out)
    _, path, metrics = evaluate_pseudo(surround_scene, out, EvalConfig())
    report = json.loads(path.read_text())
    table = report["outliers"]
    assert table["overall"]["points"] == metrics["scored"]
    assert table["overall"]["share"] == pytest.approx(metrics["frac_abs_rel_gt_0_1"])
    assert sum(r["points"] for r in table["by_depth"].values()) == metrics["scored"]
    assert sum(r["outliers"] for r in table["by_kind"].values()) == table["overall"]["outliers"]
    assert sum(r["points"] for r in table["by_views"].values()) <= metrics["scored"]
    # every outlier has one cause (outlier_causes), the tolerance measured on the inliers
    causes = table["by_cause"]
    assert causes["tolerance_px"] > 0
    assert sum(c["outliers"] for c in causes["classes"].values()) == table["overall"]["outliers"]
    pytest.importorskip("matplotlib")
    png = path.parent / "outliers.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and str(png) in report["pictures"]


def test_views_of_points_without_tracks_are_zero():
    """Each pair triangulated on its own (the paper preset): no point has a track."""
    none = np.full(5, -1)
    np.testing.assert_array_equal(views_per_point(none, none), np.zeros(5))
    np.testing.assert_array_equal(
        views_per_point(np.array([0, -1, 2]), np.array([0, 0, 2, -1])), [2, 0, 1]
    )
