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
from test_hostile import _refused

from conftest import REPO, small_model, write_variant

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
    torch.save(
        {
            "model": state,
            "config": TrainConfig(stage="pretrain", model=SMALL).to_dict(),
            "epoch": 1,
        },
        path,
    )
    return path


def test_a_checkpoint_with_nan_weights_is_refused(surround_scene, tmp_path):
    """finetune --init with NaN weights segfaulted (rc 139) in backward and left the lock."""
    ckpt = _checkpoint(tmp_path / "nan.pt", nan=True)
    _refused(
        tmp_path,
        "train",
        "--stage",
        "finetune",
        "--manifests",
        surround_scene,
        "--run",
        tmp_path / "run",
        "--init",
        ckpt,
        "--epochs",
        "1",
        needle="NaN or infinite weights",
    )
    _refused(
        tmp_path,
        "evaluate",
        "--checkpoint",
        ckpt,
        "--manifests",
        surround_scene,
        needle="NaN or infinite",
    )


@pytest.mark.parametrize(
    "fields,needle",
    [
        ({"batch_size": 0}, "batch_size"),
        ({"lr": -1}, "lr"),
        ({"epochs": -3}, "epochs"),
        ({"model": {"encoder_depth": 50}}, "encoder_depth"),
        ({"model": {"cvt_grid": [0, 0]}}, "cvt_grid"),
        ({"model": {"scales": []}}, "scales"),
        ({"model": {"min_depth": 0}}, "min_depth"),
        ({"save_every": 0}, "save_every"),
        ({"lr_step": 0}, "lr_step"),
        ({"num_workers": -2}, "num_workers"),
    ],
)
def test_config_files_meet_the_options_ranges(surround_scene, tmp_path, fields, needle):
    """--config values skipped the CLI's range checks: tracebacks, several after writing
    run/config.json, and `epochs -3` trained "0 epochs" to exit 0."""
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"epochs": 1, **fields}))  # one epoch, should a regression train
    _refused(
        tmp_path,
        "train",
        "--stage",
        "finetune",
        "--manifests",
        surround_scene,
        "--run",
        tmp_path / "run",
        "--config",
        cfg,
        needle=needle,
    )


def test_the_smallest_sizes_are_refused_as_options(surround_scene, tmp_path):
    _refused(
        tmp_path,
        "train",
        "--stage",
        "finetune",
        "--manifests",
        surround_scene,
        "--run",
        tmp_path / "run",
        "--size",
        "32x32",
        needle="--size",
    )
    from click.testing import CliRunner

    from cli import main

    res = CliRunner().invoke(main, ["demo", "--out", str(tmp_path / "demo"), "--size", "1x1"])
    assert res.exit_code == 2 and "--size" in res.output and not (tmp_path / "demo").exists()


def test_an_image_path_that_is_a_symlink_loop(scene, tmp_path):
    loop = scene.parent / "loop.png"
    loop.symlink_to(loop)
    _edit(
        scene,
        lambda d: d["frames"][0]["images"].update(
            {next(iter(d["frames"][0]["images"])): "loop.png"}
        ),
    )
    _refused(
        tmp_path, "extract-matches", scene, "--out", tmp_path / "out", needle="frames[0].images"
    )


def test_a_full_disk_during_a_checkpoint_write_says_so(tmp_path, monkeypatch):
    """torch said `RuntimeError: [enforce fail at inline_container.cc:672] unexpected pos`."""
    import builtins

    from depth_train import checkpoints as train

    real_open = builtins.open
    monkeypatch.setattr(
        train, "open", lambda path, mode="r": real_open("/dev/full", mode), raising=False
    )
    with pytest.raises(OSError) as info:
        train.save_state({"w": torch.zeros(100_000)}, tmp_path / "ckpt.pt")
    assert info.value.strerror == "No space left on device" and info.value.filename == str(
        tmp_path / "ckpt.pt"
    )
    assert list(tmp_path.iterdir()) == []


# --- interrupted runs ---------------------------------------------------------------------------


def _start(manifest: Path, out: Path, log: Path) -> subprocess.Popen:
    """The command in a session of its own, its output in `log`: a pipe would keep the test
    waiting for the forkserver too, which may still be importing torch when the run is over."""
    exe = REPO / ".venv" / "bin" / "sfm-pseudo"
    with open(log, "w") as f:
        return subprocess.Popen(
            [
                str(exe) if exe.exists() else "sfm-pseudo",
                "extract-matches",
                str(manifest),
                "--out",
                str(out),
                "-j",
                "1",
            ],
            stdout=f,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )


def _while_running(proc: subprocess.Popen, out: Path, log: Path, *, in_scene: bool) -> None:
    """Until the run holds its lock (its forkserver is then starting), or (in_scene) until the
    forkserver has forked the scene's own process."""
    import psutil

    deadline = time.monotonic() + 60
    while not (out / ".sfm-pseudo.lock").exists() or (
        in_scene and not _scene_processes(psutil, proc.pid)
    ):
        assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
        time.sleep(0.05)
    time.sleep(0.3)


def _scene_processes(psutil, pid: int) -> list:
    try:
        return [
            p
            for p in psutil.Process(pid).children(recursive=True)
            if "forkserver" in " ".join(p.parent().cmdline())
        ]
    except psutil.Error:  # a process ended while we looked
        return []


@pytest.mark.parametrize(
    "how",
    ["SIGINT to the group (Ctrl-C) in the forkserver's start", "SIGINT in the scene", "SIGTERM"],
)
def test_an_interrupted_run_ends_in_one_line_and_releases_its_lock(surround_scene, tmp_path, how):
    """Ctrl-C printed a KeyboardInterrupt traceback from the scene's process (and from the
    forkserver while it imports the stages); SIGTERM left the lock."""
    pytest.importorskip("psutil")
    out, log = tmp_path / "out", tmp_path / "log"
    proc = _start(surround_scene, out, log)
    _while_running(proc, out, log, in_scene=how == "SIGINT in the scene")
    if how.startswith("SIGINT"):
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)
    # what the scene's process may still print, it prints within 0.5 s of the run's end
    time.sleep(1.0)
    output = log.read_text()
    assert "Traceback" not in output, output
    assert proc.returncode == 130 and output.count("error: interrupted") == 1, output
    assert not (out / ".sfm-pseudo.lock").exists()


def _scene_result(manifest):
    return "done", manifest, {}


def test_a_scene_whose_run_is_gone_ends_without_a_traceback(tmp_path):
    """kill -9 of the run printed a BrokenPipeError traceback from its scene's process, which
    found no one to send its result to (kill -9 of a whole run: test_scale_out)."""
    import multiprocessing as mp

    from sfm_pseudo.parallel import _child

    # not fork: a forked copy of this threaded worker may deadlock in OpenCV
    ctx = mp.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    recv.close()  # the worker that waited for the result is gone
    err = tmp_path / "stderr"
    with open(err, "w") as f:
        saved = os.dup(2)
        os.dup2(f.fileno(), 2)
        try:
            proc = ctx.Process(target=_child, args=(_scene_result, tmp_path / "m.json", 1, send))
            proc.start()
            proc.join(60)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
    assert proc.exitcode == 70 and "Traceback" not in err.read_text(), err.read_text()


# --- late or unclear errors: refused up front -----------------------------------------------------


@pytest.mark.parametrize(
    "edit,needle",
    [
        (
            lambda d: (
                d["cameras"].update(temporal=d["cameras"].pop(d["ring"][0]))
                or d["ring"].__setitem__(0, "temporal")
                or [
                    f["images"].update(temporal=f["images"].pop(next(iter(f["images"]))))
                    for f in d["frames"]
                ]
            ),
            "reserved",
        ),
        (lambda d: d["frames"][0].update(id="x/pairs"), "frames[0].id"),
        (lambda d: d["frames"][0].update(id=""), "frames[0].id"),
        (lambda d: d["frames"][0].update(id="."), "frames[0].id"),
        (lambda d: d["cameras"][d["ring"][0]]["K"][0].__setitem__(0, 1e-300), "field of view"),
        (lambda d: d["cameras"][d["ring"][0]]["K"][0].__setitem__(0, 1e300), "field of view"),
        (lambda d: d.update(scene="extract_matches_report.json"), "report"),
    ],
    ids=[
        "camera named temporal",
        "frame id x/pairs",
        "empty frame id",
        "frame id .",
        "focal 1e-300",
        "focal 1e300",
        "scene named as a report",
    ],
)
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
    masked = write_variant(
        scene, tmp_path, lambda d: d["cameras"][cam].update(mask="small_mask.png"), "m.json"
    )
    _refused(
        tmp_path, "extract-matches", masked, "--out", tmp_path / "out", needle=f"cameras.{cam}.mask"
    )
    np.save(scene.parent / "flat.npy", np.zeros((100, 2), np.float32))
    lidar = write_variant(
        scene,
        tmp_path,
        lambda d: d["frames"][0].update(lidar={"path": "flat.npy", "format": "npy"}),
        "l.json",
    )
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
    _refused(
        tmp_path,
        "evaluate",
        "--checkpoint",
        ckpt,
        "--manifests",
        surround_scene,
        "--out",
        tmp_path / "file" / "eval.json",
        needle="--out",
    )
    _refused(
        tmp_path,
        "train",
        "--stage",
        "finetune",
        "--manifests",
        surround_scene,
        "--run",
        tmp_path / "file" / "run",
        "--epochs",
        "1",
        "--size",
        "96x64",
        needle="--run",
    )


def test_options_that_would_be_ignored_or_overflow(scene, tmp_path):
    _refused(
        tmp_path,
        "extract-matches",
        scene,
        "--out",
        tmp_path / "out",
        "--scheduler",
        "tcp://127.0.0.1:1",
        needle="--scheduler",
    )
    _refused(
        tmp_path,
        "triangulate",
        scene,
        "--out",
        tmp_path / "out",
        "--set",
        "pixel_sigma=1e300",
        needle="pixel_sigma",
    )


def test_a_pair_without_baseline_is_a_warning_not_a_runtime_warning(scene, tmp_path, monkeypatch):
    """Two cameras at one pose: RuntimeWarnings leaked from matching.py and the run finished
    "done" with nothing in it; `frames: []` too."""
    import warnings

    from sfm_pseudo.config import EXTRACT_PRESETS as PRESETS
    from sfm_pseudo.extract_matches import extract_matches
    from sfm_pseudo.run import RunOptions, run_stage

    doc = json.loads(scene.read_text())
    a, b = doc["ring"]
    _edit(scene, lambda d: d["cameras"][b].update(T_rig_from_cam=d["cameras"][a]["T_rig_from_cam"]))
    monkeypatch.setenv("SFM_PSEUDO_IN_PROCESS", "1")  # the scenes inline: no forkserver to start
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        extract_matches(scene, tmp_path / "direct")
    outcome = run_stage(
        "extract-matches", [scene], tmp_path / "out", PRESETS["overlap"], RunOptions(jobs=1)
    )
    assert (
        "no baseline" in " ".join(outcome.warnings[doc["scene"]])
        and "1 warning" in outcome.summary()
    )
    report = json.loads(outcome.report.read_text())
    assert "no baseline" in report["warnings"][doc["scene"]][0]
    empty = write_variant(scene, tmp_path, lambda d: d.update(frames=[]), "empty.json")
    outcome = run_stage(
        "extract-matches", [empty], tmp_path / "out2", PRESETS["overlap"], RunOptions(jobs=1)
    )
    assert any("no frames" in w for w in outcome.warnings[doc["scene"]])


def test_opencv_logs_errors_only():
    """OpenCV's `[ WARN ] ... grfmt_png` lines reached the terminal past every report: its logger
    is at ERROR once sfm_pseudo reads images. (libpng's own "libpng warning:" lines on a damaged
    ancillary chunk bypass that logger; such an image still decodes.)"""
    import cv2

    import sfm_pseudo.images  # noqa: F401

    assert cv2.utils.logging.getLogLevel() == cv2.utils.logging.LOG_LEVEL_ERROR
