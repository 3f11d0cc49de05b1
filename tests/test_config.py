"""The option dataclasses a user sets from files: every field documented (name, meaning, unit)
in its class's Args section, in field order; the presets importable from the libraries."""

from __future__ import annotations

import dataclasses
import re

import pytest

import depth_train.config as train_config
import sfm_pseudo.config as pipeline_config
from sfm_pseudo import geometry

CONFIGS = [
    obj
    for module in (pipeline_config, train_config)
    for obj in vars(module).values()
    if isinstance(obj, type) and dataclasses.is_dataclass(obj) and obj.__module__ == module.__name__
]


def _documented(cls) -> list[str]:
    """The names the Args section of a docstring documents, in order."""
    doc = cls.__doc__ or ""
    assert "\n    Args:\n" in doc, f"{cls.__name__} has no Args section"
    section = doc.split("\n    Args:\n", 1)[1]
    return re.findall(r"^        (\w+): \S", section, re.M)


def test_the_configs_are_found():
    names = {c.__name__ for c in CONFIGS}
    assert {"SiftConfig", "ExtractConfig", "TriangulateConfig", "CalibrateConfig"} <= names
    assert {"TrainConfig", "ModelConfig"} <= names


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_every_field_is_documented_in_order(cls):
    assert _documented(cls) == [f.name for f in dataclasses.fields(cls)]


def test_triangulation_methods_are_the_geometry_triangulators():
    assert set(pipeline_config.TRIANGULATION_METHODS) == set(geometry.TRIANGULATORS)


def test_presets_are_importable_and_the_defaults_are_presets():
    assert pipeline_config.EXTRACT_PRESETS["overlap"] == pipeline_config.ExtractConfig()
    assert pipeline_config.TRIANGULATE_PRESETS["default"] == pipeline_config.TriangulateConfig()
    assert train_config.PRESETS["recipe"] == train_config.TrainConfig()
    # the paper's recipe: SurroundDepth's thirds, one-way ratio test, the given calibration
    paper = pipeline_config.EXTRACT_PRESETS["paper"]
    assert paper.region.rule == "paper" and not paper.match.mutual and not paper.temporal
    tri = pipeline_config.TRIANGULATE_PRESETS["paper"]
    assert not tri.calibrate and not tri.tracks and tri.gamma == 1.0


@pytest.mark.parametrize(
    "verb, item", [("triangulate", "calibration.reference_camera=NOPE"),
                   ("calibrate", "reference_camera=NOPE")],
)  # fmt: skip
def test_a_camera_name_in_a_config_is_checked_before_any_scene_runs(
    pair_scene, tmp_path, verb, item
):
    """reference_camera=NOPE was checked 11 calls down, inside the scene process, after
    matches.h5 was read: each scene failed with exit 1 (issue 51)."""
    from test_hostile import _refused

    field = item.split("=")[0]
    err = _refused(tmp_path, verb, pair_scene, "--out", tmp_path / "out", "--set", item,
                   needle=f"{field}: 'NOPE'")  # fmt: skip
    assert "manifest.json" in err
