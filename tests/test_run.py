"""The run module and the one source of options: what the CLI, the benchmarks and a Python
caller share."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import click
import h5py
import pytest
from click.testing import CliRunner

import cli
from conftest import REPO, small_tmpfs
from depth_train import commands
from depth_train.config import TrainConfig
from sfm_pseudo import __version__
from sfm_pseudo.cache import MATCHES_FORMAT, matches_path, open_cache
from sfm_pseudo.config import CalibrateConfig, ExtractConfig, TriangulateConfig
from sfm_pseudo.errors import CacheError
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.options import ConfigOption, get_field
from sfm_pseudo.run import RunOptions, run_stage

# The everyday options of each verb; every other field is reached with --set FIELD=VALUE
# (test_every_field_is_reachable_with_set), train's through --config and --set as well.
OPTIONS = {
    (ExtractConfig, "cfg"): {
        "sift.backend",
        "sift.max_features",
        "sift.scale",
        "match.gamma",
        "match.guided_band",
        "temporal",
        "motion",
        "cross_time",
        "device",
    },
    (TriangulateConfig, "cfg"): {
        "calibrate",
        "tracks",
        "gamma",
        "min_depth",
        "max_depth",
        "rig_calibration",
    },
    (CalibrateConfig, "calibration"): set(),
}
NOT_OPTIONS = {
    TrainConfig: {
        "stage",
        "lr_gamma",
        "temporal_weight",
        "log_every",
        "model.num_views",
        "model.cvt_levels",
        "model.cvt_head_dim",
        "model.cvt_grid",
        "model.min_depth",
        "model.max_depth",
        "model.focal_scale",
        "model.init_depth",
        "model.joint_pose",
        "model.scales",
        "lr_step",
        "warmup_steps",
        "model.cvt",
        "model.cvt_depth",
        "pseudo_weight",
        "finetune_pseudo_weight",
        "finetune_pseudo_shape",
        "sigma_weighting",
        "inlier_weighting",
        "spatial_weight",
        "spatial_norm",
        "jitter",
        "gt_poses",
        "track_weight",
        "init_depth_from_pseudo",
        "velocity_weight",
        "sync_bn",
    },
}


def _fields(cfg, prefix=""):
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            yield from _fields(value, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}"


def _bound(command: click.Command, root: str) -> set[str]:
    out = set()
    for p in command.params:
        if isinstance(p, ConfigOption) and p.root == root:
            out |= set(p.field) if isinstance(p.field, tuple) else {p.field}
    return out


@pytest.mark.parametrize(
    "command,root,cfg",
    [
        (cli.extract_matches_cmd, "cfg", ExtractConfig()),
        (cli.triangulate_cmd, "cfg", TriangulateConfig()),
        (cli.triangulate_cmd, "calibration", CalibrateConfig()),
        (cli.calibrate_cmd, "calibration", CalibrateConfig()),
    ],
)
def test_the_pipeline_verbs_have_their_everyday_options(command, root, cfg):
    assert _bound(command, root) == OPTIONS[(type(cfg), root)]


def test_every_train_field_is_an_option_or_listed():
    """A new TrainConfig field must get an option (its default then shows in --help) or be
    listed here on purpose."""
    fields, bound = set(_fields(TrainConfig())), _bound(cli.train_cmd, "cfg")
    assert bound <= fields, f"options bound to no field: {bound - fields}"
    assert fields - bound == NOT_OPTIONS[TrainConfig], "fields without an option"


@pytest.mark.parametrize(
    "command,bases,prefix",
    [
        (cli.extract_matches_cmd, {"cfg": ExtractConfig()}, ""),
        (cli.triangulate_cmd, {"cfg": TriangulateConfig(), "calibration": CalibrateConfig()}, ""),
        (cli.calibrate_cmd, {"calibration": CalibrateConfig()}, ""),
    ],
)
def test_every_field_is_reachable_with_set(command, bases, prefix, tmp_path):
    """--set FIELD=VALUE for every field of the verb's configs, with a value other than the
    current one where the type allows: the config changes in that field only."""
    for root, base in bases.items():
        prefix = "calibration." if root == "calibration" and "cfg" in bases else ""
        for path in _fields(base):
            value = get_field(base, path)
            if isinstance(value, bool):
                new = not value
            elif isinstance(value, (int, float)) and path not in ("seed",):
                new = value  # ranges differ per field; the type path is what is tested
            else:
                new = value
            text = json.dumps(list(new) if isinstance(new, tuple) else new)
            ctx = command.make_context(
                "x", ["m.json", "--out", str(tmp_path), "--set", f"{prefix}{path}={text}"]
            )
            try:
                got = cli.configure(ctx, bases)[root]
            # a flipped flag may be refused by the config's own rules
            except click.UsageError as exc:
                assert isinstance(value, bool), (path, exc)
                continue
            assert get_field(got, path) == new, path


@pytest.mark.parametrize(
    "command,presets",
    [
        (cli.extract_matches_cmd, cli.EXTRACT),
        (cli.triangulate_cmd, cli.TRIANGULATE),
        (commands.train_cmd, commands.TRAIN),
    ],
)
def test_help_shows_the_dataclass_defaults_of_every_preset(command, presets):
    ctx = click.Context(command)
    for p in command.params:
        if (
            not (isinstance(p, ConfigOption) and p.root == "cfg")
            or p.is_flag
            and not p.secondary_opts
        ):
            continue
        help_text = p.get_help_record(ctx)[1]
        for name, cfg in presets.items():
            values = [
                get_field(cfg, f) for f in (p.field if isinstance(p.field, tuple) else (p.field,))
            ]
            for v in values:
                text = (
                    "on"
                    if v is True
                    else "off"
                    if v is False
                    else f"{v:g}"
                    if isinstance(v, float)
                    else str(v)
                )
                assert text in help_text or v is None, (p.name, name, text, help_text)


def test_options_and_sets_override_the_chosen_preset_only(pair_scene, tmp_path):
    ctx = cli.extract_matches_cmd.make_context(
        "extract-matches",
        [
            str(pair_scene),
            "--out",
            str(tmp_path),
            "--preset",
            "paper",
            "--gamma",
            "2",
            "--set",
            "match.ratio=0.6",
            "--set",
            "use_world_poses=false",
            "--set",
            "region.near=3",
        ],
    )
    cfg = cli.configure(ctx, {"cfg": cli.EXTRACT["paper"]})["cfg"]
    paper = cli.EXTRACT["paper"]
    assert cfg == dataclasses.replace(
        paper,
        use_world_poses=False,
        match=dataclasses.replace(paper.match, ratio=0.6, gamma=2.0),
        region=dataclasses.replace(paper.region, near=3.0),
    )


def test_triangulate_sets_reach_both_configs(pair_scene, tmp_path):
    ctx = cli.triangulate_cmd.make_context(
        "triangulate",
        [
            str(pair_scene),
            "--out",
            str(tmp_path),
            "--set",
            "min_angle=0.5",
            "--set",
            "calibration.holdout=0.3",
            "--set",
            "max_depth=50",
        ],
    )
    cfgs = cli.configure(ctx, {"cfg": cli.TRIANGULATE["default"], "calibration": CalibrateConfig()})
    assert cfgs["cfg"] == dataclasses.replace(
        cli.TRIANGULATE["default"], min_angle=0.5, max_depth=50.0
    )
    assert cfgs["calibration"] == CalibrateConfig(holdout=0.3)


def test_run_stage_is_what_the_cli_runs(pair_scene, tmp_path):
    opts = RunOptions(jobs=1, progress=False)
    outcome = run_stage("extract-matches", [pair_scene], tmp_path / "lib", ExtractConfig(), opts)
    assert [r.status for r in outcome.results] == ["done"] and not outcome.failed
    report = json.loads(outcome.report.read_text())
    assert report["config"] == ExtractConfig().to_dict() and report["counts"]["done"] == 1
    assert (
        CliRunner()
        .invoke(
            cli.main,
            ["extract-matches", str(pair_scene), "--out", str(tmp_path / "cli"), "-j", "1"],
        )
        .exit_code
        == 0
    )
    scene = load_manifest(pair_scene).scene
    with (
        h5py.File(tmp_path / "lib" / scene / "matches.h5") as a,
        h5py.File(tmp_path / "cli" / scene / "matches.h5") as b,
    ):
        assert a.attrs["config"] == b.attrs["config"]
        assert (
            a[f"{load_manifest(pair_scene).frames[0].id}/pairs/0/matches"][()]
            == b[f"{load_manifest(pair_scene).frames[0].id}/pairs/0/matches"][()]
        ).all()
    again = run_stage("extract-matches", [pair_scene], tmp_path / "lib", ExtractConfig(), opts)
    assert [r.status for r in again.results] == ["skipped"]


def test_caches_of_another_release_or_algorithm_are_redone_and_refused(pair_scene, tmp_path):
    opts = RunOptions(jobs=1, progress=False)
    run_stage("extract-matches", [pair_scene], tmp_path, ExtractConfig(), opts)
    path = matches_path(tmp_path, load_manifest(pair_scene).scene)
    with h5py.File(path, "r+") as f:
        f.attrs["version"] = "0.0.0-ancient"
    # a later stage refuses it
    with pytest.raises(CacheError, match="written by sfm-pseudo 0.0.0-ancient"):
        open_cache(path, MATCHES_FORMAT)
    assert [
        r.status
        for r in run_stage("extract-matches", [pair_scene], tmp_path, ExtractConfig(), opts).results
    ] == ["done"]  # not "skipped"
    with h5py.File(path, "r+") as f:
        assert f.attrs["version"] == __version__
        config = json.loads(f.attrs["config"])
        assert config["algorithm"] >= 1
        f.attrs["config"] = json.dumps({**config, "algorithm": 0})  # made by an older algorithm
    assert [
        r.status
        for r in run_stage("extract-matches", [pair_scene], tmp_path, ExtractConfig(), opts).results
    ] == ["done"]


def test_a_full_disk_in_a_real_scene_process(pair_scene, tmp_path):
    """A real (tmpfs) file system that fills up while the scene's own process writes the cache:
    the scene fails saying so, no temporary file stays, and the old cache is kept."""
    with small_tmpfs(tmp_path / "small", "size=48k") as small:
        out = small / "out"
        scene = load_manifest(pair_scene).scene
        (out / scene).mkdir(parents=True)
        # an old cache of ours (a stranger's is not replaced)
        with h5py.File(out / scene / "matches.h5", "w") as f:
            f.attrs["format"] = "sfm-pseudo/matches@1"
        old = (out / scene / "matches.h5").read_bytes()
        proc = subprocess.run(
            [
                sys.executable,
                str(REPO / "cli.py"),
                "extract-matches",
                str(pair_scene),
                "--out",
                str(out),
                "--overwrite",
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert proc.returncode == 1
        assert "No space left on device" in proc.stderr and "SIGSEGV" not in proc.stderr
        assert len(proc.stderr.splitlines()) < 5, proc.stderr  # no wall of h5py tracebacks
        assert (out / scene / "matches.h5").read_bytes() == old
        assert not list(out.rglob("*.tmp"))


def test_a_timed_out_scene_leaves_no_temporary_file(pair_scene, tmp_path):
    outcome = run_stage(
        "extract-matches", [pair_scene], tmp_path, ExtractConfig(), RunOptions(timeout=0.3)
    )
    [result] = outcome.results
    assert result.status == "failed" and "TimeoutError" in result.error
    assert not list(tmp_path.rglob("*.tmp")) and not list(tmp_path.rglob("*.h5"))


def test_a_read_only_output_folder_is_refused_before_any_work(pair_scene, tmp_path):
    """As root every permission check passes; a read-only file system does not."""
    with small_tmpfs(tmp_path / "ro", "ro,size=64k") as ro:
        res = CliRunner().invoke(cli.main, ["extract-matches", str(pair_scene), "--out", str(ro)])
        assert (
            res.exit_code == 2 and "--out" in res.output and "Read-only file system" in res.output
        ), res.output


def test_docs_name_every_field_that_set_reaches():
    text = (REPO / "docs" / "pipeline.md").read_text()
    section = text.split("## Options and `--set`", 1)[1].split("\n## ", 1)[0]
    for cfg in (ExtractConfig(), TriangulateConfig(), CalibrateConfig()):
        for path in _fields(cfg):
            assert path.rsplit(".", 1)[-1] in section, path
