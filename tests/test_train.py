"""Training and evaluation: SfM pretraining moves towards the pseudo depths (its convergence to
the metric scale: test_train_convergence.py, `pytest -m slow`), checkpoints round-trip and
resume, finetuning runs, metrics match hand-computed values."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cli import main
from conftest import pretrain, small_model
from depth_train.checkpoints import load_checkpoint, model_from_checkpoint
from depth_train.config import TrainConfig
from depth_train.evaluate import depth_metrics
from depth_train.train import Trainer
from sfm_pseudo.errors import InputError

SMALL = small_model()


@pytest.fixture(scope="module")
def pretrained(surround_scene, surround_pseudo, tmp_path_factory):
    """20 steps of pretraining from the metric preset's start (the median pseudo depth; the
    recipe's start, a fraction of a metre, and its climb to the metric scale:
    test_train_convergence.py) with the track loss, ResNet-18 for speed, a checkpoint every 10
    steps."""
    run = tmp_path_factory.mktemp("run")
    history = pretrain(
        surround_scene, surround_pseudo, run, epochs=20, save_every=10, init_depth_from_pseudo=True
    )
    return run, history


def test_pretraining_fits_the_pseudo_depths_and_starts_to_learn_the_motion(pretrained):
    """The first 20 steps from the median pseudo depth: the pseudo-depth loss falls to well under
    half, the scale against the pseudo depths stays metric, and the pose network's travel grows
    from nothing (0.001 of the true one; test_train_convergence.py takes it to 1)."""
    run, history = pretrained
    assert history[-1]["pseudo"] < 0.5 * history[0]["pseudo"]
    assert all(abs(h["scale_pseudo"] - 1) < 0.25 for h in history)
    late = np.median([h["translation_ratio"] for h in history[-3:]])
    assert history[0]["translation_ratio"] < 0.01 and late > 10 * history[0]["translation_ratio"]
    assert all(np.isfinite(h["translation_ratio"]) and np.isfinite(h["spatial"]) for h in history)
    assert json.loads((run / "history.json").read_text())[-1]["scale_pseudo"] == pytest.approx(
        history[-1]["scale_pseudo"]
    )


def test_checkpoint_round_trip_and_resume(surround_scene, surround_pseudo, pretrained, tmp_path):
    run, _ = pretrained
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    assert state["epoch"] == 20 and (run / "config.json").is_file()
    assert sorted(p.name for p in (run / "checkpoints").glob("epoch_*.pt")) == [
        "epoch_010.pt",
        "epoch_020.pt",
    ]
    assert json.loads((run / "checkpoints" / "epoch_020.json").read_text()) == state["config"]
    model = model_from_checkpoint(run / "checkpoints" / "last.pt")
    again = model_from_checkpoint(run / "checkpoints" / "epoch_020.pt")
    x = torch.rand(1, 6, 3, 64, 96)
    with torch.no_grad():
        torch.testing.assert_close(model(x)[0], again(x)[0])
    cfg = TrainConfig.from_dict(state["config"])
    resumed = Trainer(cfg, [surround_scene], pseudo_dir=surround_pseudo, run=run)
    assert resumed.epoch == 20 and resumed.train(progress=False) == []  # nothing left to do
    with pytest.raises(InputError, match="another config"):
        Trainer(
            TrainConfig(stage="pretrain", epochs=3, model=SMALL),
            [surround_scene],
            pseudo_dir=surround_pseudo,
            run=run,
        )


def _args_of(tmp_path, surround_scene, run):
    return [
        "train", "--stage", "finetune", "--manifests", str(surround_scene),
        "--run", str(tmp_path / "ft"), "--init", str(run / "checkpoints" / "last.pt"),
        "--epochs", "2", "--size", "96x64", "--set", "model.cvt_depth=1",
    ]  # fmt: skip


def test_finetune_from_pretrained_through_the_cli(surround_scene, pretrained, tmp_path):
    run, _ = pretrained
    res = CliRunner().invoke(
        main,
        [
            "train",
            "--stage",
            "finetune",
            "--manifests",
            str(surround_scene),
            "--run",
            str(tmp_path / "ft"),
            "--init",
            str(run / "checkpoints" / "last.pt"),
            "--epochs",
            "2",
            "--size",
            "96x64",
            "--set",
            "model.cvt_depth=1",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "spatial" in res.output
    # a finished run, rerun: says so (it printed an empty "last epoch ;")
    again = CliRunner().invoke(main, res_args := _args_of(tmp_path, surround_scene, run))
    assert again.exit_code == 0 and "nothing to do" in again.output, (res_args, again.output)
    res = CliRunner().invoke(
        main,
        [
            "evaluate",
            "--checkpoint",
            str(tmp_path / "ft" / "checkpoints" / "last.pt"),
            "--manifests",
            str(surround_scene),
            "--median-scaling",
        ],
    )
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "ft" / "checkpoints" / "last_eval.json").read_text())
    strip = tmp_path / "ft" / "checkpoints" / "last_eval_depth.png"
    assert report["depth_strip"] == str(strip) and strip.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert report["median_scaling"] and set(report["cameras"]) == {
        "CAM_FRONT",
        "CAM_FRONT_LEFT",
        "CAM_BACK_LEFT",
        "CAM_BACK",
        "CAM_BACK_RIGHT",
        "CAM_FRONT_RIGHT",
    }
    assert (
        len(report["consistency"]["pairs"]) == 12
        and 0 <= report["consistency"]["mean"]["abs_rel"] < 1
    )
    assert "multi-view consistency abs rel" in res.output


def test_depth_metrics_reference():
    gt, pred = np.array([10.0, 20.0]), np.array([12.0, 20.0])
    m = depth_metrics(pred, gt)
    np.testing.assert_allclose(m["abs_rel"], 0.1)
    np.testing.assert_allclose(m["sq_rel"], (4 / 10) / 2)
    np.testing.assert_allclose(m["rmse"], np.sqrt(2))
    np.testing.assert_allclose(m["rmse_log"], np.sqrt(np.log(1.2) ** 2 / 2))
    assert m["a1"] == 1.0 and m["a2"] == 1.0
    assert depth_metrics(np.array([13.0]), np.array([10.0]))["a1"] == 0.0  # 1.3 >= 1.25


def test_depth_consistency_reference():
    """Two cameras 1 m apart along x, a fronto-parallel wall at 10 m seen by both."""
    from depth_train.evaluate import depth_consistency

    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = -1.0  # camera j sits 1 m to the right of i: x_j = x_i - 1
    wall = np.full((48, 64), 10.0)
    same = depth_consistency(wall, wall, K, K, T, stride=4)
    assert same["abs_rel"] == pytest.approx(0, abs=1e-12) and same["a1"] == 1.0
    # The wall shifts 10 px (f b / z) to the left in j: 13 of the 16 sampled columns land inside.
    assert same["pixels"] == 12 * 13
    off = depth_consistency(wall, np.full((48, 64), 12.0), K, K, T, stride=4)
    assert (
        off["abs_rel"] == pytest.approx(2 / 12)
        and off["sq_rel"] == pytest.approx(4 / 12)
        and off["a1"] == 1.0
    )
    T_far = np.eye(4)
    T_far[0, 3] = -100.0
    assert depth_consistency(wall, wall, K, K, T_far) is None  # no overlap


def test_consistency_of_true_depths_and_of_a_wrong_scale(surround_scene):
    """The true depth maps agree across views up to occlusions; a global scale error breaks
    the agreement, since the extrinsics are metric."""
    from depth_train.evaluate import frame_consistency
    from sfm_pseudo.manifest import load_manifest

    m = load_manifest(surround_scene)
    frame = m.frames[1]
    gt = np.stack([np.load(frame.depth[c]) for c in m.ring])
    true = frame_consistency(gt, m, frame, max_depth=80)
    assert len(true) == 2 * len(m.pairs()) and all(r["pixels"] > 100 for r in true.values())
    mean = lambda rows: np.mean([r["abs_rel"] for r in rows.values()])  # noqa: E731
    assert mean(true) < 0.04  # what remains: occlusions between the views, nearest-pixel lookup
    for scale in (0.5, 2.0):
        assert mean(frame_consistency(scale * gt, m, frame, max_depth=80)) > 2.5 * mean(true)
