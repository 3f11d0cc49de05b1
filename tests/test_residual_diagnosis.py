"""The residual model of evaluate-pseudo's calibration diagnosis, on stereo rigs built from
geometry with a known error: a rotation gives a constant offset, a moved centre one in 1/depth."""

from __future__ import annotations

import numpy as np

from sfm_pseudo.calibration.diagnosis import residual_model, signed_residuals
from sfm_pseudo.testing import rig_scene, stereo
from sfm_pseudo.tracks import SPATIAL


def _model(errors_deg=None, shift_m=None):
    g, m, truth = rig_scene(
        errors_deg,
        frames=1,
        specs=stereo(0.5),
        seed=3,
        noise_px=0.2,
        outliers=0.05,
        shift_m=shift_m,
    )
    e = g.edges[g.kind == SPATIAL]
    X = truth["X"][truth["point_of_node"][e[:, 1]]]
    W = g.world_from_cam[g.image[e[:, 1]]]
    z = np.einsum("ej,ej->e", W[:, :3, 2], X - W[:, :3, 3])
    cam = m.cameras["RIGHT"]
    row = (g.uv[e[:, 1], 1] - cam.K[1, 2]) / cam.height
    return residual_model(signed_residuals(g, e, g.world_from_cam), row, 1.0 / z), cam.K[0, 0]


def test_a_pitch_shows_as_a_constant_offset():
    err = np.zeros((2, 3))
    err[1, 0] = 0.3  # degrees about the right camera's x axis
    fit, f = _model(errors_deg=err)
    np.testing.assert_allclose(abs(fit["offset_px"]), f * np.radians(0.3), rtol=0.1)
    # Little in 1/depth: a fifteenth of what a centre moved by 5 cm gives (below), what is there
    # is the pitch's (1 + y^2) growth towards the image's bottom, where the near ground is.
    assert abs(fit["per_inverse_depth_px_m"]) < f * 0.05 / 15
    assert fit["residual_spread_px"] < 0.5


def test_a_moved_centre_shows_in_inverse_depth():
    shift = np.zeros((2, 3))
    shift[1, 2] = 0.05  # the right camera is stated 5 cm higher than it is
    fit, f = _model(shift_m=shift)
    np.testing.assert_allclose(abs(fit["per_inverse_depth_px_m"]), f * 0.05, rtol=0.1)
    assert fit["residual_spread_px"] < 0.5


def test_a_clean_rig_has_no_structure():
    fit, f = _model()
    assert (
        abs(fit["offset_px"]) < 0.1
        and abs(fit["per_row_px"]) < 0.3
        and abs(fit["per_inverse_depth_px_m"]) < 1.0
    )


def test_too_few_matches_give_no_model():
    fit = residual_model(np.zeros(5), np.zeros(5), np.ones(5))
    assert fit["offset_px"] is None and fit["matches"] < 10
