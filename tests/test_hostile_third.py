"""The third hostile round (issue 48): no pickle runs code, every verb under one ownership rule,
lenses, masks and values checked at the door.

A test per class of finding, not per instance; each failed on the code at the start of the
issue.
"""

from __future__ import annotations

import gzip
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from sfm_pseudo.errors import InputError


class _Payload:
    """Unpickling this writes `target`: what a crafted file would do with os.system."""

    def __init__(self, target: Path):
        self.target = target

    def __reduce__(self):
        return (exec, (f"open({str(self.target)!r}, 'w').write('ran')",))


# --- no pickle runs code ------------------------------------------------------------------


def test_a_crafted_checkpoint_does_not_run_its_code(tmp_path):
    """predict, evaluate and train --init load checkpoints through load_checkpoint."""
    from depth_train.train import load_checkpoint

    pwned = tmp_path / "pwned"
    ckpt = tmp_path / "evil.pt"
    torch.save({"model": {}, "config": {}, "epoch": 1, "x": _Payload(pwned)}, ckpt)
    with pytest.raises(InputError, match="evil.pt") as info:
        load_checkpoint(ckpt)
    assert not pwned.exists(), "the checkpoint's pickle ran code"
    assert "not a readable checkpoint" in str(info.value)


def test_a_crafted_pandaset_sweep_does_not_run_its_code_and_a_real_one_reads(tmp_path):
    pd = pytest.importorskip("pandas")
    from sfm_pseudo.adapters.pandaset import _write_points

    pwned = tmp_path / "pwned"
    evil = tmp_path / "00.pkl.gz"
    with gzip.open(evil, "wb") as f:
        pickle.dump({"x": _Payload(pwned)}, f)
    with pytest.raises(InputError, match="00.pkl.gz"):
        _write_points(evil, tmp_path / "00.npy")
    assert not pwned.exists() and not (tmp_path / "00.npy").exists()
    # What the installed pandas writes for a sweep (PandaSet's columns) is read, values intact.
    rng = np.random.default_rng(0)
    frame = pd.DataFrame(rng.normal(size=(50, 6)), columns=["x", "y", "z", "i", "t", "d"])
    good = tmp_path / "01.pkl.gz"
    frame.to_pickle(good)
    _write_points(good, tmp_path / "01.npy")
    np.testing.assert_array_equal(
        np.load(tmp_path / "01.npy"), frame[["x", "y", "z"]].to_numpy(np.float32)
    )


# --- every verb under one ownership rule --------------------------------------------------


def _invoke(*args):
    from click.testing import CliRunner

    from cli import main

    return CliRunner().invoke(main, [str(a) for a in args])


def _checkpoint(path: Path, *, scale: float = 1.0) -> Path:
    from conftest import small_model
    from depth_train.config import TrainConfig
    from depth_train.networks import SurroundDepthModel

    torch.manual_seed(0)
    state = SurroundDepthModel(small_model()).state_dict()
    for v in state.values():
        if v.is_floating_point():
            v.mul_(scale)
    cfg = TrainConfig(stage="pretrain", model=small_model()).to_dict()
    torch.save({"model": state, "epoch": 1, "config": cfg}, path)
    return path


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return _checkpoint(tmp_path_factory.mktemp("ckpt") / "model.pt")


def test_evaluate_replaces_neither_its_inputs_nor_a_users_file(
    surround_scene, checkpoint, tmp_path
):
    """evaluate --out overwrote any file, even the manifest it had just read."""
    from test_hostile import _refused

    from conftest import write_variant

    manifest = write_variant(surround_scene, tmp_path, lambda d: None, "scene.json")
    before = manifest.read_bytes()
    _refused(tmp_path, "evaluate", "--checkpoint", checkpoint, "--manifests", manifest,
             "--out", manifest, needle="input")  # fmt: skip
    mine = tmp_path / "mine.json"
    mine.write_text("a user's notes")
    _refused(tmp_path, "evaluate", "--checkpoint", checkpoint, "--manifests", manifest,
             "--out", mine, needle="mine.json")  # fmt: skip
    assert manifest.read_bytes() == before and mine.read_text() == "a user's notes"


def test_a_refused_predict_leaves_no_ledger_entry_and_a_later_run_no_stale_cloud(
    surround_scene, checkpoint, tmp_path
):
    """predict marked its targets pending before its checks, and a later run without --ply
    left the first run's surround.ply beside its depths."""
    from conftest import write_variant
    from sfm_pseudo.owned import LEDGER

    out = tmp_path / "out"
    lens = write_variant(
        surround_scene,
        tmp_path,
        lambda d: d["cameras"][d["ring"][0]].update(
            distortion={"model": "SIMPLE_RADIAL", "coeffs": [0.01]}
        ),
        "lens.json",
    )
    res = _invoke("predict", lens, "--checkpoint", checkpoint, "--out", out)
    assert res.exit_code == 2 and "distortion" in res.output, res.output
    assert not (out / LEDGER).exists()
    one = write_variant(surround_scene, tmp_path, lambda d: d.update(frames=d["frames"][:1]))
    assert _invoke("predict", one, "--checkpoint", checkpoint, "--out", out, "--ply").exit_code == 0
    (ply,) = out.rglob("surround.ply")
    assert _invoke("predict", one, "--checkpoint", checkpoint, "--out", out).exit_code == 0
    assert not ply.exists()
    # a user's cloud at that name is theirs: refused with --ply, kept without it
    ply.write_bytes(b"mine")
    res = _invoke("predict", one, "--checkpoint", checkpoint, "--out", out, "--ply")
    assert res.exit_code == 2 and "surround.ply" in res.output
    assert _invoke("predict", one, "--checkpoint", checkpoint, "--out", out).exit_code == 0
    assert ply.read_bytes() == b"mine"


def test_predict_refuses_non_finite_depth_naming_the_checkpoint(surround_scene, tmp_path):
    """Finite but huge weights gave all-NaN depth maps, written with exit 0."""
    from conftest import write_variant

    huge = _checkpoint(tmp_path / "huge.pt", scale=1e30)
    one = write_variant(surround_scene, tmp_path, lambda d: d.update(frames=d["frames"][:1]))
    res = _invoke("predict", one, "--checkpoint", huge, "--out", tmp_path / "out")
    assert res.exit_code == 2 and "huge.pt" in res.output and "NaN" in res.output, res.output
    assert not list((tmp_path / "out").rglob("*.npy"))


@pytest.mark.parametrize("kind", ["fifo", "folder", "garbage"])
def test_a_ledger_that_is_not_the_tools_is_named_and_never_waited_on(pair_scene, tmp_path, kind):
    """predict blocked forever on a FIFO ledger; a corrupt or folder ledger gave errors that
    named a temporary file, or refused the tool's own files."""
    import os
    import signal

    from sfm_pseudo.owned import LEDGER, check_replaceable

    ledger = tmp_path / LEDGER
    {"fifo": lambda: os.mkfifo(ledger), "folder": ledger.mkdir, "garbage": ledger.write_text}[kind](
        *(["{not json"] if kind == "garbage" else [])
    )
    signal.signal(signal.SIGALRM, lambda *a: pytest.fail("the ledger was waited on"))
    signal.alarm(10)
    try:
        with pytest.raises(InputError, match=LEDGER):
            check_replaceable([tmp_path / "a.json"], tmp_path)
    finally:
        signal.alarm(0)


def test_keep_checkpoints_removes_only_the_epochs_this_run_saved(tmp_path):
    """A foreign epoch_1000.pt counted as the newest: the run's real newest epoch and a user's
    epoch_000.pt were deleted."""
    from types import SimpleNamespace

    from depth_train.train import Trainer
    from sfm_pseudo import owned

    for epoch in (1, 2, 3):  # what save() writes and records
        for ext in ("pt", "json"):
            (tmp_path / f"epoch_{epoch:03d}.{ext}").write_text(f"ours {epoch}")
        owned.record([tmp_path / f"epoch_{epoch:03d}.{e}" for e in ("pt", "json")], tmp_path)
    for name in ("epoch_1000.pt", "epoch_000.pt", "epoch_000.json"):
        (tmp_path / name).write_text("a user's")
    Trainer._prune(SimpleNamespace(cfg=SimpleNamespace(keep_checkpoints=1)), tmp_path)
    left = sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("."))
    assert left == ["epoch_000.json", "epoch_000.pt", "epoch_003.json", "epoch_003.pt",
                    "epoch_1000.pt"]  # fmt: skip


def test_the_sweep_removes_only_temporaries_the_tool_made(tmp_path):
    """It deleted a user's hidden file and a whole user folder whose names match the pattern."""
    from sfm_pseudo.atomic import is_temporary, new_temporary, remove_temporaries

    ours = new_temporary(tmp_path / "matches.h5")  # what a killed write leaves
    theirs = tmp_path / ".notes.sfm-pseudo-abcdefgh.tmp"
    theirs.write_text("mine")
    folder = tmp_path / ".colmap.sfm-pseudo-abcdefgh.tmp"
    (folder / "sub").mkdir(parents=True)
    assert is_temporary(theirs) and is_temporary(folder)
    assert remove_temporaries(tmp_path) == 1
    assert not ours.exists() and theirs.read_text() == "mine" and (folder / "sub").is_dir()


def _lens_scene(tmp_path: Path, **kw) -> Path:
    from sfm_pseudo.synthetic import make_synthetic

    return make_synthetic(
        tmp_path / "lens", cameras=2, frames=1, size=(96, 64),
        distortion=("OPENCV", (-0.05, 0.0, 0.0, 0.0)), **kw,
    )  # fmt: skip


def test_undistort_writes_neither_over_its_inputs_nor_before_its_checks(tmp_path):
    """undistort overwrote the lens manifest (--out its parent), replaced the pipeline's
    caches (--pseudo OUT --out OUT), and wrote 43 files before 'no pseudo depths'."""
    import json

    from test_hostile import _refused

    manifest = _lens_scene(tmp_path)
    scene = json.loads(manifest.read_text())["scene"]
    parent = tmp_path / "views_parent"
    (parent / scene).mkdir(parents=True)
    doc = json.loads(manifest.read_text())
    doc["image_root"] = str(manifest.parent)
    (parent / scene / "manifest.json").write_text(json.dumps(doc))
    _refused(tmp_path, "undistort", parent / scene / "manifest.json", "--out", parent,
             needle="input")  # fmt: skip
    out = tmp_path / "out"
    (out / scene).mkdir(parents=True)
    (out / scene / "pseudo_depth.h5").write_bytes(b"the pipeline's")
    _refused(tmp_path, "undistort", manifest, "--pseudo", out, "--out", out, needle="input")
    (out / scene / "pseudo_depth.h5").unlink()
    _refused(tmp_path, "undistort", manifest, "--pseudo", out, "--out", tmp_path / "v",
             needle="no pseudo depths")  # fmt: skip
    # a user's file among the views is refused, not replaced
    assert _invoke("undistort", manifest, "--out", tmp_path / "v").exit_code == 0
    view = next((tmp_path / "v" / scene / "views").glob("*.png"))
    view.write_bytes(b"mine")
    _refused(tmp_path, "undistort", manifest, "--out", tmp_path / "v", needle=view.name)


def test_a_frame_named_mask_leaves_the_masks_masks(tmp_path):
    """views/mask_<camera>.png was both the mask and the image of a frame named 'mask'."""
    import json

    import cv2

    from sfm_pseudo.manifest import load_manifest
    from sfm_pseudo.undistort import undistort

    manifest = _lens_scene(tmp_path)
    doc = json.loads(manifest.read_text())
    doc["frames"][0]["id"] = "mask"
    manifest.write_text(json.dumps(doc))
    views = load_manifest(undistort(manifest, None, tmp_path / "v"))
    for cam in views.cameras.values():
        mask = cv2.imread(str(cam.mask), cv2.IMREAD_UNCHANGED)
        assert mask.ndim == 2 and set(np.unique(mask)) <= {0, 255}
        assert read_rgb(views.frames[0].images[cam.name]).ndim == 3


def read_rgb(path):
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def test_a_second_writer_of_a_synthetic_scene_is_refused_with_the_holders_pid(tmp_path):
    """Two make-synthetic runs into one folder mixed their scenes, and both exited 0."""
    import os

    from sfm_pseudo.lock import output_lock

    with output_lock(tmp_path / "lens", "make-synthetic"):
        with pytest.raises(InputError, match=f"pid {os.getpid()}"):
            _lens_scene(tmp_path)
    assert not (tmp_path / "lens" / "manifest.json").exists()
