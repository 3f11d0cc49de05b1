"""Manifest loader: typed objects for good input; file + JSON path + reason for bad input."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from conftest import write_variant
from sfm_pseudo.errors import ManifestError
from sfm_pseudo.manifest import load_manifest


def test_loads_typed_objects(pair_scene):
    m = load_manifest(pair_scene)
    assert m.ring == ("CAM_FRONT_LEFT", "CAM_BACK_LEFT")
    assert m.pairs() == [("CAM_FRONT_LEFT", "CAM_BACK_LEFT")]
    cam = m.cameras["CAM_FRONT_LEFT"]
    assert cam.K.shape == (3, 3) and cam.K.dtype == np.float64
    assert cam.rig_from_cam.shape == (4, 4)
    assert cam.mask is not None and cam.mask.is_file()
    assert len(m.frames) == 2 and all(p.is_file() for p in m.frames[0].images.values())
    assert len(m.sha256) == 64


def test_surround_pairs_close_the_ring(surround_scene):
    m = load_manifest(surround_scene)
    pairs = m.pairs()
    assert len(pairs) == 6 and pairs[-1] == (m.ring[-1], m.ring[0])


def test_open_ring_has_no_closing_pair(surround_scene, tmp_path):
    path = write_variant(surround_scene, tmp_path, lambda d: d.update(ring_closed=False))
    assert len(load_manifest(path).pairs()) == 5


def test_cam_from_cam_prefers_world_poses(pair_scene, tmp_path):
    m = load_manifest(pair_scene)
    fr = m.frames[1]
    static = m.cam_from_cam(fr, src="CAM_FRONT_LEFT", dst="CAM_BACK_LEFT", use_world_poses=False)
    # Same rig pose for both cameras: world poses give the static calibration back.
    np.testing.assert_allclose(
        m.cam_from_cam(fr, src="CAM_FRONT_LEFT", dst="CAM_BACK_LEFT"), static, atol=1e-12
    )

    def shift(doc):  # a per-camera pose taken 40 ms later, 0.4 m further along
        f = doc["frames"][1]
        wr = np.array(f["T_world_from_rig"])
        cam = np.array(doc["cameras"]["CAM_BACK_LEFT"]["T_rig_from_cam"])
        later = wr @ cam
        later[0, 3] += 0.4
        f["T_world_from_cam"] = {"CAM_BACK_LEFT": later.tolist()}

    m2 = load_manifest(write_variant(pair_scene, tmp_path, shift))
    moved = m2.cam_from_cam(m2.frames[1], src="CAM_FRONT_LEFT", dst="CAM_BACK_LEFT")
    wr = m2.frames[1].world_from_rig
    expected_shift = -(
        np.linalg.inv(wr @ m2.cameras["CAM_BACK_LEFT"].rig_from_cam)[:3, :3] @ [0.4, 0, 0]
    )
    np.testing.assert_allclose(moved[:3, 3] - static[:3, 3], expected_shift, atol=1e-9)


def _set(path, value):
    def edit(doc):
        obj = doc
        for key in path[:-1]:
            obj = obj[key]
        if value is _DELETE:
            del obj[path[-1]]
        else:
            obj[path[-1]] = value(obj[path[-1]]) if callable(value) else value

    return edit


_DELETE = object()
_NAN = float("nan")


def _rot_scaled(T):
    T = np.array(T)
    T[:3, :3] *= 1.01
    return T.tolist()


def _reflected(T):
    T = np.array(T)
    T[:3, 0] *= -1
    return T.tolist()


BAD = [
    (
        "missing field",
        _set(["cameras", "CAM_FRONT_LEFT", "K"], _DELETE),
        "cameras.CAM_FRONT_LEFT.K",
        "missing field",
    ),
    (
        "K lower",
        _set(["cameras", "CAM_FRONT_LEFT", "K"], [[500, 0, 320], [3, 500, 190], [0, 0, 1]]),
        "cameras.CAM_FRONT_LEFT.K",
        "not upper triangular",
    ),
    (
        "focal",
        _set(["cameras", "CAM_FRONT_LEFT", "K"], [[-500, 0, 320], [0, 500, 190], [0, 0, 1]]),
        "cameras.CAM_FRONT_LEFT.K",
        "focal lengths must be positive",
    ),
    (
        "not orthonormal",
        _set(["cameras", "CAM_BACK_LEFT", "T_rig_from_cam"], _rot_scaled),
        "cameras.CAM_BACK_LEFT.T_rig_from_cam",
        "not orthonormal",
    ),
    (
        "reflection",
        _set(["cameras", "CAM_BACK_LEFT", "T_rig_from_cam"], _reflected),
        "cameras.CAM_BACK_LEFT.T_rig_from_cam",
        "determinant -1",
    ),
    (
        "nan",
        _set(["frames", 1, "T_world_from_rig"], lambda T: [[_NAN] + r[1:] for r in T]),
        "frames[1].T_world_from_rig",
        "NaN",
    ),
    (
        "nan timestamp",
        _set(["frames", 0, "timestamp"], _NAN),
        "frames[0].timestamp",
        "not a finite number",
    ),
    (
        "unknown ring camera",
        _set(["ring"], ["CAM_FRONT_LEFT", "CAM_NOPE"]),
        "ring[1]",
        "unknown camera 'CAM_NOPE'",
    ),
    ("short ring", _set(["ring"], ["CAM_FRONT_LEFT"]), "ring", "at least 2 cameras"),
    ("duplicate frame", _set(["frames", 1, "id"], "000000"), "frames[1].id", "duplicate frame id"),
    (
        "missing image",
        _set(["frames", 1, "images", "CAM_FRONT_LEFT"], "rgb/CAM_FRONT_LEFT/nope.png"),
        "frames[1].images.CAM_FRONT_LEFT",
        "file not found",
    ),
    (
        "wrong size",
        _set(["cameras", "CAM_FRONT_LEFT", "width"], 641),
        "frames[0].images.CAM_FRONT_LEFT",
        "image is 640x384, camera CAM_FRONT_LEFT declares 641x384",
    ),
    (
        "format",
        _set(["format"], "sfm-pseudo/manifest@0"),
        "format",
        "expected 'sfm-pseudo/manifest@1'",
    ),
    ("type", _set(["frames"], {}), "frames", "expected a list"),
    (
        "distortion model",
        _set(["cameras", "CAM_FRONT_LEFT", "distortion"], {"model": "KB", "coeffs": [0.1]}),
        "cameras.CAM_FRONT_LEFT.distortion.model",
        "unknown model 'KB'",
    ),
    (
        "distortion coefficients",
        _set(["cameras", "CAM_FRONT_LEFT", "distortion"], {"model": "OPENCV", "coeffs": [0.1]}),
        "cameras.CAM_FRONT_LEFT.distortion.coeffs",
        "OPENCV takes 4 coefficients (k1, k2, p1, p2), got 1",
    ),
    (
        "distortion folds",
        _set(
            ["cameras", "CAM_FRONT_LEFT", "distortion"],
            {"model": "OPENCV", "coeffs": [-2.0, 0.0, 0.0, 0.0]},
        ),
        "cameras.CAM_FRONT_LEFT.distortion.coeffs",
        "not monotonic over the image",
    ),
    (
        "lidar format",
        _set(["frames", 0, "lidar"], {"path": "x.bin", "format": "las"}),
        "frames[0].lidar.format",
        "unknown LiDAR format",
    ),
]


@pytest.mark.parametrize("name,edit,field,reason", BAD, ids=[b[0] for b in BAD])
def test_refuses_bad_manifest(pair_scene, tmp_path, name, edit, field, reason):
    path = write_variant(pair_scene, tmp_path, edit)
    with pytest.raises(ManifestError) as info:
        load_manifest(path)
    err = info.value
    assert err.field == field and reason in err.reason
    assert str(err).startswith(str(path)) and "\n" not in str(err)


def test_invalid_json(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{"format": "sfm-pseudo/manifest@1", ')
    with pytest.raises(ManifestError, match="invalid JSON"):
        load_manifest(path)


def test_strict_paths_refuse_escape(pair_scene, tmp_path):
    outside = tmp_path / "outside.png"
    shutil.copy(pair_scene.parent / "rgb" / "CAM_FRONT_LEFT" / "000000.png", outside)
    rel = os.path.relpath(outside, pair_scene.parent)
    assert rel.startswith("..")
    path = write_variant(pair_scene, tmp_path, _set(["frames", 0, "images", "CAM_FRONT_LEFT"], rel))
    assert load_manifest(path).frames[0].images["CAM_FRONT_LEFT"] == outside.resolve()
    with pytest.raises(ManifestError, match="leaves image_root") as info:
        load_manifest(path, strict_paths=True)
    assert info.value.field == "frames[0].images.CAM_FRONT_LEFT"


def test_schema_accepts_generated_and_rejects_bad(pair_scene):
    jsonschema = pytest.importorskip("jsonschema")
    from conftest import REPO

    schema = json.loads((REPO / "data_manifests" / "manifest.schema.json").read_text())
    doc = json.loads(pair_scene.read_text())
    jsonschema.validate(doc, schema)
    for bad in ({**doc, "format": "other"}, {k: v for k, v in doc.items() if k != "ring"}):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, schema)


@pytest.mark.parametrize(
    "name",
    ["../../x", "/abs/scene", "", "a/b", "./name", ".hidden", "-rf", "a\\b", "x" * 201, "name\n"],
)
def test_a_scene_name_must_be_one_plain_folder_name(pair_scene, tmp_path, name):
    """The scene names OUT/<scene>/: anything else would write outside --out or into another
    scene's folder."""
    path = write_variant(pair_scene, tmp_path, _set(["scene"], name))
    with pytest.raises(ManifestError) as info:
        load_manifest(path)
    assert info.value.field == "scene" and "plain folder name" in info.value.reason


def test_cli_refuses_an_escaping_scene_name_and_writes_nothing(pair_scene, tmp_path):
    from click.testing import CliRunner

    from cli import main

    path = write_variant(pair_scene, tmp_path, _set(["scene"], "../escaped"))
    out = tmp_path / "out" / "inner"
    res = CliRunner().invoke(main, ["extract-matches", str(path), "--out", str(out)])
    assert res.exit_code == 2 and "scene" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "out" / "escaped").exists() and not list(
        (tmp_path / "out").rglob("*.h5")
    )


@pytest.mark.parametrize(
    "name",
    [
        "scene-0061",
        "000150",
        "scene_02",
        "host-a101-lidar0-1241893239199111666",
        "synthetic_6cam_seed0",
        "v1.0+fix",
    ],
)
def test_real_scene_names_are_accepted(pair_scene, tmp_path, name):
    assert load_manifest(write_variant(pair_scene, tmp_path, _set(["scene"], name))).scene == name


def test_a_lens_model_is_loaded_with_its_coefficients(pair_scene, tmp_path):
    lens = {"model": "OPENCV_FISHEYE", "coeffs": [0.05, 0.01, 0.0, 0.0]}
    path = write_variant(
        pair_scene, tmp_path, _set(["cameras", "CAM_BACK_LEFT", "distortion"], lens)
    )
    cam = load_manifest(path).cameras["CAM_BACK_LEFT"]
    assert cam.lens.model == "OPENCV_FISHEYE" and list(cam.lens.coeffs) == lens["coeffs"]
    assert load_manifest(pair_scene).cameras["CAM_BACK_LEFT"].lens.is_pinhole


def test_the_schema_names_the_lens_models_the_loader_takes():
    from conftest import REPO
    from sfm_pseudo.manifest import DISTORTION_MODELS

    schema = json.loads((REPO / "data_manifests" / "manifest.schema.json").read_text())
    lens = schema["$defs"]["camera"]["properties"]["distortion"]["oneOf"][1]
    assert set(lens["properties"]["model"]["enum"]) == set(DISTORTION_MODELS)


def test_camera_names_of_the_cache_groups_are_reserved():
    """A camera named as a frame-level group of matches.h5 (temporal<g> for each gap of
    temporal_window) would share its path: refused, and only those."""
    from sfm_pseudo.manifest_doc import name_problem

    for name in ("pairs", "temporal", "cross", "temporal2", "temporal12"):
        assert "reserved" in name_problem(name, "camera name"), name
    for name in ("temporal0", "temporal02", "temporal2x", "CAM_temporal2", "cross2"):
        assert name_problem(name, "camera name") is None, name
    assert name_problem("temporal2", "frame id") is None  # frames are not beside those groups
