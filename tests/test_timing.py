"""The time model applied (issue 52): a rendered rig whose only error is when its cameras fire.
Calibrate keeps the true rotations, applies the trigger offsets the held-out tracks confirm,
and triangulate places each image where its camera was: the depth error on the points both
keep falls well below the stated poses' (rendered depth is the truth)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from sfm_pseudo.cache import calibration_path, pseudo_depth_path
from sfm_pseudo.calibration.file import load_timing
from sfm_pseudo.config import TriangulateConfig
from sfm_pseudo.errors import CacheError
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.synthetic import Miscalibration, make_synthetic
from sfm_pseudo.triangulate import triangulate


def _errors(manifest: Path, out: Path) -> dict[tuple, float]:
    """(frame, camera, u, v) -> abs rel of every written point against the rendered depth."""
    m = load_manifest(manifest, check_images=False)
    found = {}
    with h5py.File(pseudo_depth_path(out, m.scene), "r") as f:
        for frame in m.frames:
            for name in m.ring:
                uv, z = f[f"{frame.id}/{name}/uv"][()], f[f"{frame.id}/{name}/depth"][()]
                gt = np.load(frame.depth[name])[
                    np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)
                ]
                for key, zi, gi in zip(map(tuple, uv.tolist()), z.tolist(), gt.tolist()):
                    if gi > 0:
                        found[(frame.id, name, *key)] = abs(zi - gi) / gi
    return found


@pytest.fixture(scope="module")
def timed(tmp_path_factory):
    """Cameras firing within +-20 ms at 10 m/s, true rotations, 3 frames at 320x192; the
    default triangulation and one with the stated poses (--no-calibrate)."""
    root = tmp_path_factory.mktemp("timed")
    mc = Miscalibration(trigger_ms=20.0, seed=1)
    manifest = make_synthetic(root / "scene", frames=3, seed=5, miscalib=mc, size=(320, 192))
    ours, given = root / "ours", root / "given"
    extract_matches(manifest, ours)
    shutil.copytree(ours, given, ignore=shutil.ignore_patterns("*.json", "pseudo_depth.h5"))
    triangulate(manifest, ours)
    triangulate(manifest, given, dataclasses.replace(TriangulateConfig(), calibrate=False))
    return manifest, ours, given


def test_a_timing_error_is_corrected_by_time_not_by_turns(timed):
    manifest, ours, given = timed
    m = load_manifest(manifest, check_images=False)
    doc = json.loads(calibration_path(ours, m.scene).read_text())
    assert doc["explained"]["verdict"] == "trigger offsets"
    assert not doc["applied"]  # no rotation changes
    assert doc["timing"]["applied"] and doc["summary"]["timing_applied"]
    truth = json.loads((manifest.parent / "truth.json").read_text())["miscalibration"]
    true_ms = np.array([1000 * truth["cameras"][n]["trigger_s"] for n in m.ring])
    fit_ms = np.array(doc["timing"]["dt_ms"])
    # a common offset of every camera moves nothing the scene sees: compare about the mean
    np.testing.assert_allclose(fit_ms - fit_ms.mean(), true_ms - true_ms.mean(), atol=2.0)
    with h5py.File(pseudo_depth_path(ours, m.scene), "r") as f:
        config = json.loads(f.attrs["config"])
    np.testing.assert_allclose(config["timing"], doc["timing"]["dt_frames"], atol=1e-9)
    np.testing.assert_allclose(config["calibration"], np.repeat(np.eye(3)[None], 6, 0))


def test_the_applied_offsets_halve_the_depth_error(timed):
    manifest, ours, given = timed
    a, b = _errors(manifest, ours), _errors(manifest, given)
    common = sorted(set(a) & set(b))
    assert len(common) > 0.9 * len(b)
    assert np.median([a[k] for k in common]) < 0.7 * np.median([b[k] for k in common])


def test_load_timing_refuses_an_offset_beyond_half_a_frame(timed, tmp_path):
    manifest, ours, _ = timed
    m = load_manifest(manifest, check_images=False)
    doc = json.loads(calibration_path(ours, m.scene).read_text())
    bad = tmp_path / "calibration.json"
    doc["timing"]["dt_frames"][2] = 0.8
    bad.write_text(json.dumps(doc))
    with pytest.raises(CacheError, match="timing.dt_frames"):
        load_timing(bad, m)
    doc["timing"] = {"applied": False}
    bad.write_text(json.dumps(doc))
    assert load_timing(bad, m) is None
    del doc["timing"]  # a file of an earlier release applied no timing
    bad.write_text(json.dumps(doc))
    assert load_timing(bad, m) is None


def test_evaluate_pseudo_says_the_offsets_were_applied(timed):
    from sfm_pseudo.config import EvalConfig
    from sfm_pseudo.evaluate_pseudo import evaluate_pseudo

    manifest, ours, given = timed
    scratch = ours.parent / "eval"  # evaluate-pseudo writes beside the caches: a copy
    shutil.copytree(ours, scratch)
    status, path, _ = evaluate_pseudo(manifest, scratch, EvalConfig(pictures=False))
    report = json.loads(path.read_text())
    assert report["calibration"]["timing_applied"] is True
    assert not report["calibration"]["applied"]
