"""The command line as a user meets it: help, make-synthetic, one-line errors with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from click.testing import CliRunner

from cli import main
from conftest import REPO, write_variant
from sfm_pseudo.manifest import load_manifest

VERBS = [
    "demo",
    "make-synthetic",
    "convert",
    "extract-matches",
    "triangulate",
    "evaluate-pseudo",
    "train",
    "evaluate",
    "predict",
]


def test_help_lists_every_design_verb():
    out = CliRunner().invoke(main, ["--help"]).output
    for verb in VERBS:
        assert verb in out


def test_make_synthetic_writes_a_loadable_scene(tmp_path):
    res = CliRunner().invoke(
        main,
        [
            "make-synthetic",
            str(tmp_path / "s"),
            "--cameras",
            "3",
            "--frames",
            "1",
            "--size",
            "96x64",
            "--seed",
            "4",
        ],
    )
    assert res.exit_code == 0, res.output
    m = load_manifest(tmp_path / "s" / "manifest.json")
    assert len(m.cameras) == 3 and len(m.frames) == 1 and m.cameras[m.ring[0]].width == 96
    assert len(m.pairs()) == 3


def test_bad_size_option_is_exit_2(tmp_path):
    res = CliRunner().invoke(main, ["make-synthetic", str(tmp_path / "s"), "--size", "640by384"])
    assert res.exit_code == 2 and "WIDTHxHEIGHT" in res.output


def test_broken_manifest_one_line_exit_2(pair_scene, tmp_path):
    """Through a real process: one line on stderr naming file and field, exit 2, no traceback."""
    bad = write_variant(
        pair_scene,
        tmp_path,
        lambda d: d["cameras"]["CAM_FRONT_LEFT"].update(
            K=[[500, 0, 320], [1, 500, 190], [0, 0, 1]]
        ),
    )
    proc = subprocess.run(
        [
            sys.executable,
            str(REPO / "cli.py"),
            "extract-matches",
            str(bad),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert (
        len(lines) == 1
        and str(bad) in lines[0]
        and "cameras.CAM_FRONT_LEFT.K: not upper triangular" in lines[0]
    )


def test_demo_runs_every_stage(tmp_path):
    # At a quarter of the default pixels (the default scene is tests' surround_scene, its
    # pipeline covered there): every stage still runs as a newcomer's `sfm-pseudo demo` does.
    res = CliRunner().invoke(main, ["demo", "--out", str(tmp_path / "demo"), "--size", "320x192"])
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "demo" / "demo_report.json").read_text())
    assert set(report["stages"]) == {"extract-matches", "triangulate", "evaluate-pseudo"}
    assert (
        report["summary"]["median_abs_rel"] < 0.01 and report["summary"]["points_per_image"] > 100
    )
    assert res.output.count("CAM_") >= 6 and "demo:" in res.output


HEAVY = ("numpy", "cv2", "h5py", "scipy", "torch", "pycolmap")


def test_the_command_line_imports_no_heavy_module_it_does_not_use():
    """--help and option parsing pay for no array, image, cache, solver or network library (issue
    32: --help took 0.87 s, 0.45 s of it scipy.optimize): the options and presets come from
    sfm_pseudo.config and depth_train.config, and each verb imports its stage when it runs."""
    code = f"import sys, cli; print(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    loaded = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True
    )
    assert loaded.stdout.strip() == ""


@pytest.mark.parametrize(
    "value, message",
    [
        ("KB:0.1", "unknown model 'KB'"),
        ("OPENCV:-0.3,0.1", "OPENCV takes 4 finite coefficients (k1, k2, p1, p2)"),
        ("OPENCV_FISHEYE:0.1,x,0,0", "coefficients are numbers separated by commas"),
        ("OPENCV:nan,0,0,0", "takes 4 finite coefficients"),
    ],
)
def test_make_synthetic_refuses_a_bad_lens_before_rendering(value, message, tmp_path):
    res = CliRunner().invoke(main, ["make-synthetic", str(tmp_path / "s"), "--distortion", value])
    assert res.exit_code == 2 and message in res.output
    assert not (tmp_path / "s").exists()
