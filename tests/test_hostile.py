"""Every verb, given hostile input: exit 2, exactly one error line, no traceback, and nothing
written (the folder tree is the same before and after).

docs/pipeline.md ("What the tool deletes, replaces and checks") promises this for bad
arguments and bad input; each case here is one of the findings of the hostile-user review
(issue 14) that used to give a traceback, exit 0 or 1, or partial output.
"""

from __future__ import annotations

import json
import shutil
import socket
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from cli import main
from conftest import realdata_root, write_variant


def _tree(root: Path) -> dict:
    return {
        str(p.relative_to(root)): p.stat().st_size if p.is_file() else -1
        for p in sorted(root.rglob("*"))
    }


def _refused(tmp_path: Path, *args, needle: str = "") -> str:
    """Run the CLI; assert exit 2, one error line, no traceback, nothing written under tmp_path."""
    before = _tree(tmp_path)
    res = CliRunner().invoke(main, [str(a) for a in args])
    errors = [ln for ln in res.output.splitlines() if ln.lower().startswith("error:")]
    assert res.exit_code == 2, res.output
    assert isinstance(res.exception, SystemExit), f"traceback: {res.exception!r}"
    assert "Traceback" not in res.output and len(errors) == 1, res.output
    assert needle in errors[0], errors[0]
    assert _tree(tmp_path) == before, "something was written"
    return errors[0]


@pytest.fixture
def scene(pair_scene, tmp_path):
    """A writable copy of the two-camera scene inside tmp_path."""
    dst = tmp_path / "scene"
    shutil.copytree(pair_scene.parent, dst)
    return dst / "manifest.json"


@pytest.fixture
def long_scene(surround_scene, tmp_path):
    """The surround scene (3 frames: one training sample), referenced from tmp_path."""
    return write_variant(surround_scene, tmp_path, lambda d: None, "surround.json")


# --- per-scene stages ------------------------------------------------------------------------


@pytest.mark.parametrize("verb", ["extract-matches", "calibrate", "triangulate", "evaluate-pseudo"])
def test_out_under_a_regular_file(scene, tmp_path, verb):
    (tmp_path / "file").write_text("x")
    _refused(tmp_path, verb, scene, "--out", tmp_path / "file" / "out", needle="--out")


@pytest.mark.parametrize("verb", ["extract-matches", "calibrate", "triangulate", "evaluate-pseudo"])
def test_manifest_nested_deeply(tmp_path, verb):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    _refused(tmp_path, verb, deep, "--out", tmp_path / "out", needle="nested too deeply")


@pytest.mark.parametrize(
    "verb,args,needle",
    [
        ("extract-matches", ["--gamma", "nan"], "--gamma"),
        ("extract-matches", ["--guided-band", "0.5"], "--guided-band"),
        ("extract-matches", ["--set", "region.near=80", "--set", "region.far=2"], "near < far"),
        ("extract-matches", ["--set", "sift.contrast_threshold=-1"], "contrast_threshold"),
        ("extract-matches", ["--set", "match.ratio=fast"], "match.ratio: expected float"),
        (
            "extract-matches",
            ["--set", "match.ration=0.6"],
            "match.ration: not a field of MatchConfig",
        ),
        ("extract-matches", ["--set", "ratio"], "FIELD=VALUE"),
        ("triangulate", ["--depth-range", "5", "1"], "--depth-range"),
        ("triangulate", ["--set", "max_reproj=Infinity"], "max_reproj"),
        ("triangulate", ["--set", "calibration.holdout=1.5"], "holdout"),
        ("calibrate", ["--set", "holdout=1.5"], "holdout"),
        ("calibrate", ["--timeout", "nan"], "--timeout"),
        ("evaluate-pseudo", ["--max-depth", "-3"], "--max-depth"),
    ],
)
def test_bad_option_values(scene, tmp_path, verb, args, needle):
    _refused(tmp_path, verb, scene, "--out", tmp_path / "out", *args, needle=needle)


def test_unreachable_dask_scheduler_fails_fast(scene, tmp_path):
    pytest.importorskip("dask.distributed")
    error = _refused(
        tmp_path,
        "extract-matches",
        scene,
        "--out",
        tmp_path / "out",
        "--backend",
        "dask",
        "--scheduler",
        "tcp://127.0.0.1:9",
        needle="--scheduler",
    )
    assert "refused" in error  # at once: nothing listens on the discard port


def test_a_listener_that_is_no_dask_scheduler_times_out(tmp_path):
    """A port that accepts and never answers: a clear error after the timeout (dask's own Client
    would hang); a real scheduler passes the same check."""
    pytest.importorskip("dask.distributed")
    from dask.distributed import LocalCluster

    from sfm_pseudo.errors import InputError
    from sfm_pseudo.parallel import check_backend

    with LocalCluster(
        n_workers=0, processes=False, protocol="tcp://", scheduler_port=0, dashboard_address=None
    ) as cluster:
        check_backend("dask", cluster.scheduler_address, timeout=5.0)
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        address = "tcp://127.0.0.1:%d" % silent.getsockname()[1]
        with pytest.raises(InputError, match="no dask scheduler answers"):
            check_backend("dask", address, timeout=1.0)


def test_chunks_of_a_stage_that_does_not_split(scene, tmp_path):
    from sfm_pseudo.config import TriangulateConfig
    from sfm_pseudo.errors import InputError
    from sfm_pseudo.run import run_stage

    with pytest.raises(InputError, match="chunk_frames"):
        run_stage("triangulate", [scene], tmp_path / "out", TriangulateConfig(), chunk_frames=2)
    assert not (tmp_path / "out").exists()


def test_evaluate_pseudo_without_ground_truth(scene, tmp_path):
    doc = json.loads(scene.read_text())
    for fr in doc["frames"]:
        fr.pop("depth", None)
        fr.pop("lidar", None)
    scene.write_text(json.dumps(doc))
    _refused(tmp_path, "evaluate-pseudo", scene, "--out", tmp_path / "out", needle="ground truth")


def test_export_colmap_without_pseudo_depths(scene, tmp_path):
    (tmp_path / "out").mkdir()
    _refused(tmp_path, "export-colmap", scene, "--out", tmp_path / "out", needle="pseudo_depth.h5")


# --- make-synthetic and demo -----------------------------------------------------------------


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--seed", "-1"], "--seed"),
        (["--size", "0x10"], "--size"),
        (["--size", "99999x64"], "--size"),
        (["--miscalib", "nan"], "--miscalib"),
        (["--frames", "0"], "--frames"),
    ],
)
def test_make_synthetic_bad_values(tmp_path, args, needle):
    _refused(tmp_path, "make-synthetic", tmp_path / "s", *args, needle=needle)


@pytest.mark.parametrize("verb", ["make-synthetic", "demo"])
def test_output_folder_under_a_regular_file(tmp_path, verb):
    (tmp_path / "file").write_text("x")
    target = tmp_path / "file" / "s"
    args = [verb, target] if verb == "make-synthetic" else [verb, "--out", target]
    _refused(tmp_path, *args, needle="cannot write there")


# --- convert ---------------------------------------------------------------------------------


def _ddad_copy(tmp_path: Path) -> Path:
    src = realdata_root() / "ddad_dgp_testscene"
    if not src.is_dir():
        pytest.skip(f"real DDAD sample not found at {src}")
    dst = tmp_path / "ddad"
    dst.mkdir()
    for item in src.iterdir():  # the JSON files copied (to be damaged), the data linked
        if item.suffix == ".json":
            shutil.copy(item, dst / item.name)
        elif item.is_dir():
            shutil.copytree(
                item,
                dst / item.name,
                ignore=lambda d, names: [
                    n for n in names if not (Path(d, n).is_dir() or n.endswith(".json"))
                ],
            )
    return dst


def _damage_scene(dst: Path, edit) -> None:
    scene_file = next(dst.glob("scene_01/scene_*.json"))
    doc = json.loads(scene_file.read_text())
    edit(doc)
    scene_file.write_text(json.dumps(doc))


def _first_image(doc):
    return next(d for d in doc["data"] if "image" in d["datum"])


@pytest.mark.parametrize(
    "name,edit,needle",
    [
        ("datum missing", lambda d: _first_image(d).pop("datum"), ".datum: missing"),
        ("pose missing", lambda d: _first_image(d)["datum"]["image"].pop("pose"), ".pose: missing"),
        (
            "nan quaternion",
            lambda d: _first_image(d)["datum"]["image"]["pose"]["rotation"].update(qw=float("nan")),
            "finite",
        ),
        (
            "zero quaternion",
            lambda d: _first_image(d)["datum"]["image"]["pose"]["rotation"].update(
                qw=0.0, qx=0.0, qy=0.0, qz=0.0
            ),
            "quaternion is zero",
        ),
        (
            "string width",
            lambda d: _first_image(d)["datum"]["image"].update(width="1936"),
            "positive integer",
        ),
        ("data not a list", lambda d: d.update(data=7), "unexpected content"),
    ],
)
def test_ddad_json_faults(tmp_path, name, edit, needle):
    src = _ddad_copy(tmp_path)
    _damage_scene(src, edit)
    _refused(tmp_path, "convert", "ddad", src, tmp_path / "manifests", needle=needle)


def test_ddad_calibration_without_intrinsics(tmp_path):
    src = _ddad_copy(tmp_path)
    calib = next(src.glob("scene_01/calibration/*.json"))
    doc = json.loads(calib.read_text())
    doc.pop("intrinsics")
    calib.write_text(json.dumps(doc))
    _refused(tmp_path, "convert", "ddad", src, tmp_path / "manifests", needle="intrinsics: missing")


def _lyft_copy(tmp_path: Path) -> tuple[Path, str]:
    src = realdata_root() / "lyft_tables_mmdet3d"
    if not src.is_dir():
        pytest.skip(f"real Lyft tables not found at {src}")
    dst = tmp_path / "lyft"
    shutil.copytree(src, dst)
    version = next(p.parent.name for p in dst.rglob("scene.json"))
    return dst, version


@pytest.mark.parametrize(
    "table,content,needle",
    [
        ("sensor", {"token": "x"}, "expected a list of records"),
        ("sample", [{"no_token": 1}], "[0].token: missing"),
    ],
)
def test_nuscenes_tables_that_are_not_lists_of_records(tmp_path, table, content, needle):
    src, version = _lyft_copy(tmp_path)
    (next(src.rglob(f"{version}/{table}.json"))).write_text(json.dumps(content))
    root = next(src.rglob(f"{version}/scene.json")).parent.parent
    _refused(
        tmp_path,
        "convert",
        "nuscenes",
        root,
        tmp_path / "manifests",
        "--version",
        version,
        needle=needle,
    )


def test_root_var_must_be_a_variable_name(tmp_path):
    src = _ddad_copy(tmp_path)
    _refused(
        tmp_path,
        "convert",
        "ddad",
        src,
        tmp_path / "manifests",
        "--root-var",
        "1BAD",
        needle="root-var",
    )


# --- train and evaluate ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--device", "foo"], "--device"),
        (["--size", "100x50"], "--size"),
        (["--epochs", "0"], "--epochs"),
        (["--lr", "nan"], "--lr"),
    ],
)
def test_train_bad_options(long_scene, tmp_path, args, needle):
    _refused(
        tmp_path,
        "train",
        "--stage",
        "finetune",
        "--manifests",
        long_scene,
        "--run",
        tmp_path / "run",
        *args,
        needle=needle,
    )


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_train_on_a_device_this_machine_lacks(long_scene, tmp_path):
    _refused(
        tmp_path,
        "train",
        "--stage",
        "finetune",
        "--manifests",
        long_scene,
        "--run",
        tmp_path / "run",
        "--device",
        "cuda",
        needle="CUDA is not available",
    )


@pytest.mark.parametrize(
    "content,needle",
    [
        ('{"epochs": "many"}', "epochs: expected int"),
        ('{"model": {"height": 100}}', "multiple of 32"),
        ("[1, 2]", "expected a JSON object"),
        ("{", "not a train config"),
    ],
)
def test_train_config_files(long_scene, tmp_path, content, needle):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(content)
    _refused(
        tmp_path,
        "train",
        "--stage",
        "finetune",
        "--manifests",
        long_scene,
        "--run",
        tmp_path / "run",
        "--config",
        cfg,
        needle=needle,
    )


def test_train_without_samples_or_pseudo_depths(scene, long_scene, tmp_path):
    _refused(
        tmp_path,
        "train",
        "--stage",
        "finetune",
        "--manifests",
        scene,
        "--run",
        tmp_path / "run",
        needle="no training samples",
    )
    _refused(
        tmp_path,
        "train",
        "--stage",
        "pretrain",
        "--manifests",
        long_scene,
        "--run",
        tmp_path / "run",
        needle="--pseudo",
    )


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 not a zip", b"\x80\x04K\x01."])
def test_bad_checkpoints(long_scene, tmp_path, content):
    ckpt = tmp_path / "bad.pt"
    ckpt.write_bytes(content)
    _refused(
        tmp_path, "evaluate", "--checkpoint", ckpt, "--manifests", long_scene, needle=str(ckpt)
    )
    _refused(
        tmp_path,
        "train",
        "--stage",
        "finetune",
        "--manifests",
        long_scene,
        "--run",
        tmp_path / "run",
        "--init",
        ckpt,
        needle=str(ckpt),
    )
