"""The second hostile round (issue 31), its last three classes: no traceback on any of these
inputs, interrupted runs end in one line, and bad input is refused up front (exit 2, nothing
written) rather than late (exit 1, or raw exception text).

Each test is one finding of the review; each failed on the code before the fix.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import REPO, small_model, write_variant
from test_hostile import _refused

SMALL = small_model()


@pytest.fixture
def scene(pair_scene, tmp_path):
    """A writable copy of the two-camera scene inside tmp_path."""
    dst = tmp_path / "scene"
    shutil.copytree(pair_scene.parent, dst)
    return dst / "manifest.json"


def _edit(manifest: Path, edit) -> Path:
    doc = json.loads(manifest.read_text())
    edit(doc)
    manifest.write_text(json.dumps(doc))
    return manifest


# --- crashes and tracebacks ---------------------------------------------------------------------


def _checkpoint(path: Path, *, nan: bool) -> Path:
    from depth_train.config import TrainConfig
    from depth_train.networks import SurroundDepthModel

    model = SurroundDepthModel(SMALL)
    state = model.state_dict()
    if nan:
        next(v for v in state.values() if v.is_floating_point()).fill_(float("nan"))
    torch.save({"model": state, "config": TrainConfig(stage="pretrain", model=SMALL).to_dict(), "epoch": 1}, path)
    return path


def test_a_checkpoint_with_nan_weights_is_refused(surround_scene, tmp_path):
    """finetune --init with NaN weights segfaulted (rc 139) in backward and left the lock."""
    ckpt = _checkpoint(tmp_path / "nan.pt", nan=True)
    _refused(tmp_path, "train", "--stage", "finetune", "--manifests", surround_scene, "--run", tmp_path / "run",
             "--init", ckpt, "--epochs", "1", needle="NaN or infinite weights")
    _refused(tmp_path, "evaluate", "--checkpoint", ckpt, "--manifests", surround_scene, needle="NaN or infinite")


@pytest.mark.parametrize("fields,needle", [
    ({"batch_size": 0}, "batch_size"), ({"lr": -1}, "lr"), ({"epochs": -3}, "epochs"),
    ({"model": {"encoder_depth": 50}}, "encoder_depth"), ({"model": {"cvt_grid": [0, 0]}}, "cvt_grid"),
    ({"model": {"scales": []}}, "scales"), ({"model": {"min_depth": 0}}, "min_depth"),
    ({"save_every": 0}, "save_every"), ({"lr_step": 0}, "lr_step"), ({"num_workers": -2}, "num_workers"),
])
def test_config_files_meet_the_options_ranges(surround_scene, tmp_path, fields, needle):
    """--config values skipped the CLI's range checks: tracebacks, several after writing
    run/config.json, and `epochs -3` trained "0 epochs" to exit 0."""
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"epochs": 1, **fields}))  # one epoch, should a regression train
    _refused(tmp_path, "train", "--stage", "finetune", "--manifests", surround_scene, "--run", tmp_path / "run",
             "--config", cfg, needle=needle)


def test_the_smallest_sizes_are_refused_as_options(surround_scene, tmp_path):
    _refused(tmp_path, "train", "--stage", "finetune", "--manifests", surround_scene, "--run", tmp_path / "run",
             "--size", "32x32", needle="--size")
    from click.testing import CliRunner

    from cli import main

    res = CliRunner().invoke(main, ["demo", "--out", str(tmp_path / "demo"), "--size", "1x1"])
    assert res.exit_code == 2 and "--size" in res.output and not (tmp_path / "demo").exists()


def test_an_image_path_that_is_a_symlink_loop(scene, tmp_path):
    loop = scene.parent / "loop.png"
    loop.symlink_to(loop)
    _edit(scene, lambda d: d["frames"][0]["images"].update({next(iter(d["frames"][0]["images"])): "loop.png"}))
    _refused(tmp_path, "extract-matches", scene, "--out", tmp_path / "out", needle="frames[0].images")


def test_keep_checkpoints_leaves_a_users_checkpoint_and_a_rerun_removes_its_temporaries(surround_scene, tmp_path):
    """--keep-checkpoints 1 beside a user's checkpoints/epoch_0_best.pt gave a traceback; a
    temporary left by kill -9 during a checkpoint write stayed for good."""
    import dataclasses

    from depth_train.train import Trainer, TrainConfig

    cfg = TrainConfig(stage="finetune", epochs=1, model=SMALL, keep_checkpoints=1)
    run = tmp_path / "run"
    Trainer(cfg, [surround_scene], pseudo_dir=None, run=run).train(progress=False)
    ckpts = run / "checkpoints"
    (ckpts / "epoch_0_best.pt").write_text("mine")
    killed = ckpts / ".epoch_002.pt.sfm-pseudo-k1lled00.tmp"
    killed.write_text("168 MB of a half-written checkpoint")
    Trainer(dataclasses.replace(cfg, epochs=2), [surround_scene], pseudo_dir=None, run=run).train(progress=False)
    assert sorted(p.name for p in ckpts.iterdir()) == ["epoch_002.json", "epoch_002.pt", "epoch_0_best.pt", "last.pt"]
    assert (ckpts / "epoch_0_best.pt").read_text() == "mine"


def test_a_full_disk_during_a_checkpoint_write_says_so(tmp_path, monkeypatch):
    """torch said `RuntimeError: [enforce fail at inline_container.cc:672] unexpected pos`."""
    import builtins

    from depth_train import train

    real_open = builtins.open
    monkeypatch.setattr(train, "open", lambda path, mode="r": real_open("/dev/full", mode), raising=False)
    with pytest.raises(OSError) as info:
        train.save_state({"w": torch.zeros(100_000)}, tmp_path / "ckpt.pt")
    assert info.value.strerror == "No space left on device" and info.value.filename == str(tmp_path / "ckpt.pt")
    assert list(tmp_path.iterdir()) == []


# --- interrupted runs ---------------------------------------------------------------------------


def _start(manifest: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen([str(REPO / ".venv" / "bin" / "sfm-pseudo") if (REPO / ".venv").is_dir() else "sfm-pseudo",
                             "extract-matches", str(manifest), "--out", str(out), "-j", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _while_running(proc: subprocess.Popen, out: Path) -> None:
    deadline = time.monotonic() + 60
    while not (out / ".sfm-pseudo.lock").exists():  # the run has validated its input and taken the lock
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    time.sleep(1.0)  # into the scene's own process


@pytest.mark.parametrize("how", ["SIGINT to the group (Ctrl-C)", "SIGTERM", "SIGKILL"])
def test_an_interrupted_run_ends_in_one_line_and_releases_its_lock(surround_scene, tmp_path, how):
    """Ctrl-C printed a KeyboardInterrupt traceback from the scene's process; kill -9, SIGTERM or
    SIGINT to the run printed a BrokenPipeError traceback, and SIGTERM left the lock. The
    scene's process holds the same stderr: communicate() returns once it has ended too."""
    out = tmp_path / "out"
    proc = _start(surround_scene, out)
    _while_running(proc, out)
    if how.startswith("SIGINT"):
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(signal.SIGTERM if how == "SIGTERM" else signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=60)
    assert "Traceback" not in stderr, stderr
    if how == "SIGKILL":
        assert proc.returncode == -signal.SIGKILL and stderr == ""
        return
    assert proc.returncode == 130 and stderr.count("error: interrupted") == 1, (stdout, stderr)
    assert not (out / ".sfm-pseudo.lock").exists()


# --- late or unclear errors: refused up front -----------------------------------------------------


@pytest.mark.parametrize("edit,needle", [
    (lambda d: d["cameras"].update(temporal=d["cameras"].pop(d["ring"][0])) or d["ring"].__setitem__(0, "temporal")
     or [f["images"].update(temporal=f["images"].pop(next(iter(f["images"])))) for f in d["frames"]], "reserved"),
    (lambda d: d["frames"][0].update(id="x/pairs"), "frames[0].id"),
    (lambda d: d["frames"][0].update(id=""), "frames[0].id"),
    (lambda d: d["frames"][0].update(id="."), "frames[0].id"),
    (lambda d: d["cameras"][d["ring"][0]]["K"][0].__setitem__(0, 1e-300), "field of view"),
    (lambda d: d["cameras"][d["ring"][0]]["K"][0].__setitem__(0, 1e300), "field of view"),
    (lambda d: d.update(scene="extract_matches_report.json"), "report"),
], ids=["camera named temporal", "frame id x/pairs", "empty frame id", "frame id .", "focal 1e-300",
        "focal 1e300", "scene named as a report"])
def test_names_and_intrinsics_that_break_the_caches(scene, tmp_path, edit, needle):
    """They passed validation, then failed with raw h5py text or "SVD did not converge" (exit 1),
    or finished "done" with nothing in them."""
    _edit(scene, edit)
    _refused(tmp_path, "extract-matches", scene, "--out", tmp_path / "out", needle=needle)


def test_files_that_do_not_fit_their_camera_are_refused_up_front(scene, tmp_path):
    """A mask of the wrong size failed late (exit 1, files written); LiDAR .npy of shape (N, 2)
    and GT of string dtype too."""
    import cv2

    doc = json.loads(scene.read_text())
    cam = doc["ring"][0]
    cv2.imwrite(str(scene.parent / "small_mask.png"), np.full((10, 10), 255, np.uint8))
    masked = write_variant(scene, tmp_path, lambda d: d["cameras"][cam].update(mask="small_mask.png"), "m.json")
    _refused(tmp_path, "extract-matches", masked, "--out", tmp_path / "out", needle=f"cameras.{cam}.mask")
    np.save(scene.parent / "flat.npy", np.zeros((100, 2), np.float32))
    lidar = write_variant(scene, tmp_path, lambda d: d["frames"][0].update(
        lidar={"path": "flat.npy", "format": "npy"}), "l.json")
    _refused(tmp_path, "evaluate-pseudo", lidar, "--out", tmp_path / "out", needle="(N, 3+)")


def test_a_file_in_the_way_of_a_scene_folder(scene, tmp_path):
    from sfm_pseudo.manifest import load_manifest

    out = tmp_path / "out"
    out.mkdir()
    (out / load_manifest(scene).scene).write_text("x")
    _refused(tmp_path, "extract-matches", scene, "--out", out, needle="in the way")


def test_outputs_that_cannot_be_written_are_refused_before_the_work(surround_scene, tmp_path):
    """evaluate --out in an unwritable place failed after the whole evaluation, naming the
    temporary file; train --run exited 1 where the pipeline exits 2."""
    ckpt = _checkpoint(tmp_path / "ok.pt", nan=False)
    (tmp_path / "file").write_text("x")
    _refused(tmp_path, "evaluate", "--checkpoint", ckpt, "--manifests", surround_scene, "--out",
             tmp_path / "file" / "eval.json", needle="--out")
    _refused(tmp_path, "train", "--stage", "finetune", "--manifests", surround_scene, "--run",
             tmp_path / "file" / "run", "--epochs", "1", "--size", "96x64", needle="--run")


def test_options_that_would_be_ignored_or_overflow(scene, tmp_path):
    _refused(tmp_path, "extract-matches", scene, "--out", tmp_path / "out", "--scheduler", "tcp://127.0.0.1:1",
             needle="--scheduler")
    _refused(tmp_path, "triangulate", scene, "--out", tmp_path / "out", "--pixel-sigma", "1e300",
             needle="--pixel-sigma")


def test_a_pair_without_baseline_is_a_warning_not_a_runtime_warning(scene, tmp_path):
    """Two cameras at one pose: RuntimeWarnings leaked from matching.py and the run finished
    "done" with nothing in it; `frames: []` too."""
    import warnings

    from sfm_pseudo.extract_matches import extract_matches
    from sfm_pseudo.run import RunOptions, run_stage
    from sfm_pseudo.extract_matches import PRESETS

    doc = json.loads(scene.read_text())
    a, b = doc["ring"]
    _edit(scene, lambda d: d["cameras"][b].update(T_rig_from_cam=d["cameras"][a]["T_rig_from_cam"]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        extract_matches(scene, tmp_path / "direct")
    outcome = run_stage("extract-matches", [scene], tmp_path / "out", PRESETS["overlap"], RunOptions(jobs=1))
    assert "no baseline" in " ".join(outcome.warnings[doc["scene"]]) and "1 warning" in outcome.summary()
    report = json.loads(outcome.report.read_text())
    assert "no baseline" in report["warnings"][doc["scene"]][0]
    empty = write_variant(scene, tmp_path, lambda d: d.update(frames=[]), "empty.json")
    outcome = run_stage("extract-matches", [empty], tmp_path / "out2", PRESETS["overlap"], RunOptions(jobs=1))
    assert any("no frames" in w for w in outcome.warnings[doc["scene"]])


def test_opencv_logs_errors_only():
    """OpenCV's `[ WARN ] ... grfmt_png` lines reached the terminal past every report: its logger
    is at ERROR once sfm_pseudo reads images. (libpng's own "libpng warning:" lines on a damaged
    ancillary chunk bypass that logger; such an image still decodes.)"""
    import cv2

    import sfm_pseudo.images  # noqa: F401

    assert cv2.utils.logging.getLogLevel() == cv2.utils.logging.LOG_LEVEL_ERROR
