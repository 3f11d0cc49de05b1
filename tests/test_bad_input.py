"""Bad input through the CLI: a one-line error naming file and field, the right exit code, and
nothing computed before is lost or corrupted."""

from __future__ import annotations

import errno
import json
import os
import shutil

import cv2
import h5py
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_manifest import BAD

from cli import main
from conftest import write_variant
from sfm_pseudo.errors import ManifestError
from sfm_pseudo.manifest import load_manifest


def _run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.mark.parametrize("name,edit,field,reason", BAD, ids=[b[0] for b in BAD])
def test_every_manifest_fault_through_the_cli(pair_scene, tmp_path, name, edit, field, reason):
    bad = write_variant(pair_scene, tmp_path, edit)
    out = tmp_path / "out"
    res = _run("extract-matches", bad, "--out", out)
    assert res.exit_code == 2
    lines = res.output.strip().splitlines()
    assert (
        len(lines) == 1 and f"{field}: " in lines[0] and reason in lines[0] and str(bad) in lines[0]
    )
    assert not out.exists()  # nothing written


def _copy_scene(pair_scene, tmp_path, name):
    dst = tmp_path / name
    shutil.copytree(pair_scene.parent, dst)
    doc = json.loads((dst / "manifest.json").read_text())
    doc["scene"] = name
    (dst / "manifest.json").write_text(json.dumps(doc))
    return dst / "manifest.json", doc


def test_zero_byte_image_is_refused_up_front(pair_scene, tmp_path):
    manifest, doc = _copy_scene(pair_scene, tmp_path, "empty")
    (manifest.parent / doc["frames"][0]["images"]["CAM_BACK_LEFT"]).write_bytes(b"")
    res = _run("extract-matches", manifest, "--out", tmp_path / "out")
    assert res.exit_code == 2 and "frames[0].images.CAM_BACK_LEFT: empty image file" in res.output


def test_truncated_jpeg_fails_its_scene_only(pair_scene, tmp_path):
    manifest, doc = _copy_scene(pair_scene, tmp_path, "jpeg")
    rel = doc["frames"][1]["images"]["CAM_FRONT_LEFT"]
    img = cv2.imread(str(manifest.parent / rel))
    jpg = cv2.imencode(".jpg", img)[1].tobytes()
    (manifest.parent / "cut.jpg").write_bytes(jpg[: len(jpg) // 2])  # header intact, the rest gone
    doc["frames"][1]["images"]["CAM_FRONT_LEFT"] = "cut.jpg"
    manifest.write_text(json.dumps(doc))
    load_manifest(manifest)  # the header is fine: only decoding can tell
    out = tmp_path / "out"
    res = _run("extract-matches", pair_scene, manifest, "--out", out, "-j", "1")
    assert res.exit_code == 1
    report = json.loads((out / "extract_matches_report.json").read_text())
    failed = [r for r in report["scenes"] if r["status"] == "failed"]
    assert len(failed) == 1 and "truncated JPEG" in failed[0]["error"]
    assert (out / load_manifest(pair_scene).scene / "matches.h5").is_file()


def test_strict_paths_through_the_cli(pair_scene, tmp_path):
    outside = tmp_path / "elsewhere.png"
    shutil.copy(pair_scene.parent / "rgb" / "CAM_FRONT_LEFT" / "000000.png", outside)

    bad = write_variant(
        pair_scene,
        tmp_path,
        lambda d: d["frames"][0]["images"].update(
            CAM_FRONT_LEFT=os.path.relpath(outside, pair_scene.parent)
        ),
    )
    res = _run("extract-matches", bad, "--out", tmp_path / "out", "--strict-paths")
    assert res.exit_code == 2 and "leaves image_root" in res.output


def test_cache_of_another_format_is_redone_or_refused(pair_scene, tmp_path):
    out = tmp_path / "out"
    scene = load_manifest(pair_scene).scene
    cache = out / scene / "matches.h5"
    cache.parent.mkdir(parents=True)
    with h5py.File(cache, "w") as f:  # an older format with the same name
        f.attrs["format"] = "sfm-pseudo/matches@0"
    res = _run("triangulate", pair_scene, "--out", out)
    assert res.exit_code == 1
    report = json.loads((out / "triangulate_report.json").read_text())
    assert (
        "expected 'sfm-pseudo/matches@1', found 'sfm-pseudo/matches@0'"
        in report["scenes"][0]["error"]
    )
    assert _run("extract-matches", pair_scene, "--out", out).exit_code == 0  # not current: redone
    with h5py.File(cache) as f:
        assert f.attrs["format"] == "sfm-pseudo/matches@1"
    # A matches cache of another version of the manifest is refused, not silently mixed.
    changed = write_variant(pair_scene, tmp_path, lambda d: d.update(dataset="synthetic-edited"))
    doc = json.loads(changed.read_text())
    doc["scene"] = scene
    changed.write_text(json.dumps(doc))
    assert _run("triangulate", changed, "--out", out).exit_code == 1
    report = json.loads((out / "triangulate_report.json").read_text())
    assert "another version of the manifest" in report["scenes"][0]["error"]


def test_full_disk_fails_the_scene_and_keeps_earlier_caches(pair_scene, tmp_path, monkeypatch):
    second, _ = _copy_scene(pair_scene, tmp_path, "second")
    out = tmp_path / "out"
    rig_only = ("--no-motion",)  # the write is checked, not what is matched: half the time
    assert _run("extract-matches", pair_scene, "--out", out, "-j", "1", *rig_only).exit_code == 0
    first_cache = out / load_manifest(pair_scene).scene / "matches.h5"
    before = first_cache.read_bytes()
    import sfm_pseudo.atomic as atomic

    real_fsync = atomic.os.fsync

    def full_disk(fd):  # the disk fills up while a cache is written (reports still fit)
        if "matches.h5" in os.readlink(f"/proc/self/fd/{fd}"):
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    monkeypatch.setattr(atomic.os, "fsync", full_disk)
    # so that the patched fsync is the one that runs
    monkeypatch.setenv("SFM_PSEUDO_IN_PROCESS", "1")
    res = _run(
        "extract-matches", pair_scene, second, "--out", out, "-j", "1", "--overwrite", *rig_only
    )
    monkeypatch.setattr(atomic.os, "fsync", real_fsync)
    assert res.exit_code == 1
    report = json.loads((out / "extract_matches_report.json").read_text())
    assert all(r["status"] == "failed" and "No space left" in r["error"] for r in report["scenes"])
    assert first_cache.read_bytes() == before  # the old cache is untouched
    assert not (out / "second" / "matches.h5").exists() and not list(out.rglob("*.tmp"))


_JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-5, 5)
    | st.floats(allow_nan=True)
    | st.text(max_size=5),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=4)
    ),
    max_leaves=8,
)


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    path=st.lists(
        st.sampled_from(
            [
                "cameras",
                "CAM_FRONT_LEFT",
                "K",
                "frames",
                0,
                1,
                "images",
                "ring",
                "T_rig_from_cam",
                "T_world_from_rig",
                "lidar",
                "depth",
                "id",
                "width",
                "mask",
                "format",
                "image_root",
            ]
        ),
        min_size=1,
        max_size=4,
    ),
    value=_JSON,
)
def test_fuzzed_manifests_load_or_raise_manifest_error(pair_scene, tmp_path_factory, path, value):
    doc = json.loads(pair_scene.read_text())
    doc["image_root"] = str(pair_scene.parent)
    obj = doc
    for key in path[:-1]:
        try:
            obj = obj[key]
        except (KeyError, IndexError, TypeError):
            break
    else:
        try:
            obj[path[-1]] = value
        except (IndexError, TypeError):
            pass
    out = tmp_path_factory.mktemp("fuzz") / "m.json"
    out.write_text(json.dumps(doc))
    try:
        load_manifest(out)
    except ManifestError as exc:
        assert "\n" not in str(exc)


NON_FINITE = [
    ("triangulate", "--gamma", "nan"),
    ("triangulate", "--set", "min_angle=NaN"),
    ("triangulate", "--set", "max_reproj=Infinity"),
    ("triangulate", "--depth-range", "nan 10"),
    ("triangulate", "--set", "gate_sigmas=NaN"),
    ("extract-matches", "--set", "sift.contrast_threshold=NaN"),
    ("extract-matches", "--set", "sift.contrast_threshold=-0.01"),
    ("extract-matches", "--set", "sift.edge_threshold=-1"),
    ("extract-matches", "--set", "sift.sigma=0"),
    ("extract-matches", "--set", "sift.sigma=NaN"),
    ("extract-matches", "--timeout", "nan"),
    ("calibrate", "--set", "prior_deg=NaN"),
    ("triangulate", "--set", "calibration.prior_deg=-1"),
]


@pytest.mark.parametrize(
    "verb,option,value", NON_FINITE, ids=[f"{v} {o} {x}" for v, o, x in NON_FINITE]
)
def test_non_finite_and_negative_options_are_refused(pair_scene, tmp_path, verb, option, value):
    out = tmp_path / "out"
    res = _run(verb, pair_scene, "--out", out, option, *value.split())
    assert res.exit_code == 2, res.output
    assert option in res.output or "must be" in res.output or "finite" in res.output
    assert "Traceback" not in res.output and not out.exists()


def test_reports_are_strict_json(tmp_path):
    from sfm_pseudo.atomic import write_json

    path = write_json(
        tmp_path / "r.json",
        {"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": -float("inf")}},
    )
    assert json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"bare {c}")) == {
        "a": None,
        "b": [1.0, None],
        "c": {"d": None},
    }


@pytest.mark.parametrize("links", [True, False], ids=["hard link", "copy"])
def test_atomic_copy_replaces_the_target_whole(tmp_path, monkeypatch, links):
    from sfm_pseudo import atomic

    def no_links(*_):
        raise OSError(1, "no hard links on this filesystem")

    if not links:  # the copy takes over
        monkeypatch.setattr(atomic.os, "link", no_links)
    src, dst = tmp_path / "epoch_002.pt", tmp_path / "last.pt"
    src.write_bytes(b"new weights")
    dst.write_bytes(b"old weights, longer than the new")
    assert atomic.atomic_copy(src, dst) == dst and dst.read_bytes() == b"new weights"
    # one write, not two, where links exist
    assert (src.stat().st_ino == dst.stat().st_ino) is links
    newer = tmp_path / "epoch_003.pt"
    newer.write_bytes(b"newer weights")
    # the next epoch: last.pt moves on, the older epoch keeps its bytes
    atomic.atomic_copy(newer, dst)
    assert dst.read_bytes() == b"newer weights" and src.read_bytes() == b"new weights"
    # no temp
    assert sorted(p.name for p in tmp_path.iterdir()) == ["epoch_002.pt", "epoch_003.pt", "last.pt"]
    with pytest.raises(FileNotFoundError):
        atomic.atomic_copy(tmp_path / "missing.pt", dst)
    assert dst.read_bytes() == b"newer weights"  # a failed copy leaves the old target


@pytest.mark.parametrize("damage", ["config", "keypoints", "pairs"])
def test_a_structurally_broken_matches_cache_is_named(pair_scene, tmp_path, damage):
    from sfm_pseudo.cache import matches_path
    from sfm_pseudo.extract_matches import extract_matches

    extract_matches(pair_scene, tmp_path)
    m = load_manifest(pair_scene)
    path = matches_path(tmp_path, m.scene)
    with h5py.File(path, "a") as f:
        if damage == "config":
            f.attrs["config"] = json.dumps({"match": {}})
        elif damage == "keypoints":
            del f[f"{m.frames[0].id}/{m.ring[0]}/keypoints"]
            # fewer than the matches index
            f[f"{m.frames[0].id}/{m.ring[0]}/keypoints"] = [[1.0, 2.0]]
        else:
            del f[f"{m.frames[0].id}/pairs/0/matches"]
    for verb in ("calibrate", "triangulate"):
        res = _run(verb, pair_scene, "--out", tmp_path)
        assert res.exit_code in (1, 2), res.output
        report = tmp_path / f"{verb}_report.json"
        text = res.output + (report.read_text() if report.exists() else "")
        assert "matches.h5" in text and "Traceback" not in res.output
        assert "KeyError: 'sift'" not in text


def test_duplicate_keys_and_folders_as_images_are_named(pair_scene, tmp_path):
    raw = pair_scene.read_text()
    doc = json.loads(raw)
    cam = next(iter(doc["cameras"]))
    dup = raw.replace('"cameras": {', '"cameras": {"%s": {}, ' % cam, 1)
    path = tmp_path / "dup.json"
    path.write_text(dup)
    with pytest.raises(ManifestError, match=f"key '{cam}' appears twice"):
        load_manifest(path)

    def folder_image(d):
        d["frames"][0]["images"][cam] = "."

    with pytest.raises(ManifestError, match="a folder, not an image"):
        load_manifest(write_variant(pair_scene, tmp_path, folder_image))


def test_evaluation_needs_ground_truth_and_a_depth_map_of_the_image_size(pair_scene, tmp_path):
    import numpy as np

    from sfm_pseudo.errors import InputError
    from sfm_pseudo.gt import gt_depth_image

    def no_gt(d):
        for fr in d["frames"]:
            fr.pop("depth", None)
            fr.pop("lidar", None)

    bare = write_variant(pair_scene, tmp_path, no_gt, "bare.json")
    for verb in ("evaluate-pseudo",):
        res = _run(verb, bare, "--out", tmp_path / "out")
        assert (
            res.exit_code == 2
            and "no ground truth" in res.output
            and not (tmp_path / "out").exists()
        )
    res = _run("evaluate", "--checkpoint", pair_scene, "--manifests", bare)
    assert res.exit_code == 2 and "no ground truth" in res.output
    m = load_manifest(pair_scene)
    small = tmp_path / "small.npy"
    np.save(small, np.zeros((10, 10), np.float32))
    frame = m.frames[0]
    frame.depth[m.ring[0]] = small
    with pytest.raises(InputError, match="depth map is"):
        gt_depth_image(frame, m.cameras[m.ring[0]])


@pytest.mark.parametrize("args", [["--seed", "-1"], ["--size", "100000x100"], ["--size", "0x10"]])
def test_make_synthetic_refuses_absurd_values(tmp_path, args):
    res = _run("make-synthetic", tmp_path / "s", *args)
    assert res.exit_code == 2 and "Traceback" not in res.output and not (tmp_path / "s").exists()


def test_bad_checkpoints_and_train_configs_are_named(surround_scene, tmp_path):
    import torch

    truncated = tmp_path / "truncated.pt"
    torch.save({"model": {}, "config": {}, "epoch": 1, "pad": list(range(10000))}, truncated)
    truncated.write_bytes(truncated.read_bytes()[:200])
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": [1, 2, 3]}, foreign)
    garbage = tmp_path / "garbage.pt"
    garbage.write_text("not a checkpoint")
    for ckpt, why in (
        (truncated, "not a readable checkpoint"),
        (foreign, "missing: not a checkpoint"),
        (garbage, "not a readable checkpoint"),
        (tmp_path / "absent.pt", "checkpoint not found"),
    ):
        res = _run(
            "train",
            "--stage",
            "finetune",
            "--manifests",
            surround_scene,
            "--run",
            tmp_path / "ft",
            "--init",
            ckpt,
            "--epochs",
            "1",
            "--size",
            "96x64",
        )
        assert res.exit_code == 2 and why in res.output and str(ckpt) in res.output, res.output
        assert "Traceback" not in res.output
        if ckpt.exists():
            res = _run("evaluate", "--checkpoint", ckpt, "--manifests", surround_scene)
            assert res.exit_code == 2 and why in res.output and "Traceback" not in res.output
    config = tmp_path / "config.json"
    for doc, field in (
        ({"epochs": "many"}, "epochs: expected int"),
        ({"model": {"height": "x"}}, "model.height"),
        ({"speed": 3}, "speed: not a field of TrainConfig"),
    ):
        config.write_text(json.dumps(doc))
        res = _run(
            "train",
            "--stage",
            "finetune",
            "--manifests",
            surround_scene,
            "--run",
            tmp_path / "c",
            "--config",
            config,
        )
        assert res.exit_code == 2 and field in res.output and str(config) in res.output, res.output
