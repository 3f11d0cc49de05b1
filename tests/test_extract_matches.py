"""extract-matches: accuracy against GT, overlap regions, cache layout and golden counts, CLI."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from cli import main
from golden_util import check_golden
from sfm_pseudo.cache import MATCHES_FORMAT, read_pair_matches
from sfm_pseudo.config import EXTRACT_PRESETS as PRESETS
from sfm_pseudo.extract_matches import extract_matches, scene_regions
from sfm_pseudo.gt import true_correspondences
from sfm_pseudo.manifest import load_manifest


@pytest.fixture(scope="module")
def pair_matches(pair_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("matches")
    status, path, stats = extract_matches(pair_scene, out)
    assert status == "done"
    return path, stats


def _errors_to_truth(m, f):
    errs = []
    for fr in m.frames:
        for k, (src, dst) in enumerate(m.pairs()):
            r = read_pair_matches(f, fr.id, k)
            a, b = m.cameras[src], m.cameras[dst]
            _, uv_true, vis = true_correspondences(
                a.K,
                b.K,
                r["T"],
                np.load(fr.depth[src]),
                np.load(fr.depth[dst]),
                uv_i=r["uv_src"].astype(float),
            )
            e = np.linalg.norm(uv_true - r["uv_dst"], axis=1)
            errs.append(np.where(vis, e, np.inf))
    return np.concatenate(errs)


def test_kept_matches_lie_on_true_correspondences(pair_scene, pair_matches):
    m = load_manifest(pair_scene)
    with h5py.File(pair_matches[0]) as f:
        err = _errors_to_truth(m, f)
    assert len(err) > 100
    assert (err < 1.0).mean() > 0.95


def test_cache_layout_and_golden_counts(pair_scene, pair_matches):
    path, stats = pair_matches
    m = load_manifest(pair_scene)
    layout = []
    with h5py.File(path) as f:
        assert f.attrs["format"] == MATCHES_FORMAT and f.attrs["manifest_sha256"] == m.sha256
        assert json.loads(f.attrs["config"]) == PRESETS["overlap"].to_dict()
        f.visititems(
            lambda name, obj: layout.append(
                f"{name}:{obj.dtype}:{obj.shape[1:]}" if isinstance(obj, h5py.Dataset) else name
            )
        )
        g = f[f"{m.frames[0].id}/pairs/0"]
        assert g["matches"].dtype == np.int32 and g["epipolar"].shape[1] == 2
        assert f[f"{m.frames[0].id}/CAM_FRONT_LEFT/keypoints"].dtype == np.float32
        per_pair = [
            [int(len(f[f"{fr.id}/pairs/0/matches"])), int(f[f"{fr.id}/pairs/0/inlier"][()].sum())]
            for fr in m.frames
        ]
    inlier_ratio = stats["inliers"] / stats["matches"]
    check_golden(
        "pair_matches",
        {
            "layout": sorted(layout),
            "matches_inliers_per_frame": per_pair,
            "inlier_ratio": round(inlier_ratio, 4),
        },
        {"matches_inliers_per_frame": 15, "inlier_ratio": 0.03},
    )


def test_overlap_regions_contain_the_true_overlap(surround_scene):
    m = load_manifest(surround_scene)
    regions = scene_regions(m, PRESETS["overlap"].region)
    fr = m.frames[0]
    for (src, dst), (mask_src, mask_dst) in regions.items():
        a, b = m.cameras[src], m.cameras[dst]
        uv_i, uv_j, vis = true_correspondences(
            a.K,
            b.K,
            m.cam_from_cam(fr, src=src, dst=dst),
            np.load(fr.depth[src]),
            np.load(fr.depth[dst]),
        )
        vis &= np.load(fr.depth[src])[uv_i[:, 1].astype(int), uv_i[:, 0].astype(int)] > 2.0
        p, q = (
            uv_i[vis].round().astype(int),
            np.clip(uv_j[vis].round().astype(int), 0, [b.width - 1, b.height - 1]),
        )
        assert mask_src[p[:, 1], p[:, 0]].mean() > 0.99, src
        assert mask_dst[q[:, 1], q[:, 0]].mean() > 0.99, dst
        # and they are regions, not everything
        assert mask_src.mean() < 0.6 and mask_dst.mean() < 0.6


def test_rerun_skips_and_config_change_redoes(pair_scene, tmp_path):
    s1, p, _ = extract_matches(pair_scene, tmp_path)
    mtime = p.stat().st_mtime_ns
    s2, _, _ = extract_matches(pair_scene, tmp_path)
    s3, _, _ = extract_matches(pair_scene, tmp_path, PRESETS["paper"])
    assert (s1, s2, s3) == ("done", "skipped", "done")
    assert p.stat().st_mtime_ns != mtime
    assert not list(tmp_path.rglob("*.tmp"))


def test_corrupt_image_fails_only_its_scene(pair_scene, tmp_path):
    good = pair_scene
    bad_dir = tmp_path / "bad"
    shutil.copytree(pair_scene.parent, bad_dir)
    doc = json.loads((bad_dir / "manifest.json").read_text())
    doc["scene"] = "corrupt"
    (bad_dir / "manifest.json").write_text(json.dumps(doc))
    img = bad_dir / doc["frames"][1]["images"]["CAM_FRONT_LEFT"]
    img.write_bytes(img.read_bytes()[:2000])  # truncated PNG: header intact, pixels gone
    out = tmp_path / "out"
    res = CliRunner().invoke(
        main,
        [
            "extract-matches",
            str(good),
            str(bad_dir / "manifest.json"),
            "--out",
            str(out),
            "-j",
            "2",
        ],
    )
    assert res.exit_code == 1, res.output
    report = json.loads((out / "extract_matches_report.json").read_text())
    status = {r["manifest"]: r["status"] for r in report["scenes"]}
    assert status[str(good)] == "done" and status[str(bad_dir / "manifest.json")] == "failed"
    assert (out / load_manifest(good).scene / "matches.h5").is_file()
    assert not (out / "corrupt" / "matches.h5").exists()
    failed = [r for r in report["scenes"] if r["status"] == "failed"][0]
    assert "truncated PNG" in failed["error"]
