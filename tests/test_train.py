"""Training and evaluation: SfM pretraining learns the metric scale on one synthetic sample,
checkpoints round-trip and resume, finetuning runs, metrics match hand-computed values."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cli import main
from conftest import small_model
from depth_train.evaluate import depth_metrics, evaluate
from depth_train.train import TrainConfig, Trainer, load_checkpoint, model_from_checkpoint
from sfm_pseudo.errors import InputError

SMALL = small_model()


@pytest.fixture(scope="module")
def pretrained(surround_scene, surround_pseudo, tmp_path_factory):
    """70 steps of pretraining on the one target frame of the synthetic scene: the recipe's
    losses and start (disparity 0.5: a fraction of a metre) plus the track loss that makes the
    pose metric (the metric preset's departure), ResNet-18 for speed, lr 4e-4 decayed x0.1
    after 50 steps, a checkpoint every 35 steps."""
    run = tmp_path_factory.mktemp("run")
    cfg = TrainConfig(
        stage="pretrain",
        epochs=70,
        lr=4e-4,
        lr_step=50,
        save_every=35,
        model=SMALL,
        track_weight=10.0,
    )
    trainer = Trainer(cfg, [surround_scene], pseudo_dir=surround_pseudo, run=run)
    history = trainer.train(progress=False)
    return run, history


@pytest.fixture(scope="module")
def pretrained_scores(surround_scene, pretrained) -> dict:
    """The pretrained checkpoint's scores on its scene (what the finetuning tests start from)."""
    return evaluate(
        model_from_checkpoint(pretrained[0] / "checkpoints" / "last.pt"),
        [surround_scene],
        max_depth=80,
    )


def test_pretraining_learns_the_metric_scale_and_motion(
    surround_scene, pretrained, pretrained_scores
):
    run, history = pretrained
    assert history[-1]["pseudo"] < 0.2 * history[0]["pseudo"]
    # The diagnostics see it: the scale against the pseudo depths comes to 1, and they are saved.
    late = np.median([h["scale_pseudo"] for h in history[-20:]])  # one step an epoch: a noisy ratio
    assert abs(late - 1) < 0.1 < abs(history[0]["scale_pseudo"] - 1)
    # The pose too: its travel is the true one (the recipe alone stays below 15% of it).
    assert abs(np.median([h["translation_ratio"] for h in history[-20:]]) - 1) < 0.1
    assert all(np.isfinite(h["translation_ratio"]) and np.isfinite(h["spatial"]) for h in history)
    assert json.loads((run / "history.json").read_text())[-1]["scale_pseudo"] == pytest.approx(
        history[-1]["scale_pseudo"]
    )
    report = pretrained_scores  # the last checkpoint's
    # without median scaling: the scale is learned
    assert abs(report["scale_ratio_median"] - 1) < 0.1
    from depth_train.networks import SurroundDepthModel

    torch.manual_seed(0)
    untrained = evaluate(SurroundDepthModel(SMALL).eval(), [surround_scene], max_depth=80)
    assert report["mean"]["abs_rel"] < 0.8 * untrained["mean"]["abs_rel"]


def _finetune(scene, pseudo, pretrained, run, steps: int = 20, **extra) -> dict:
    """The scores after `steps` finetuning steps from the pretrained checkpoint."""
    ckpt = pretrained[0] / "checkpoints" / "last.pt"
    cfg = TrainConfig(stage="finetune", epochs=steps, model=SMALL, save_every=100, **extra)
    Trainer(cfg, [scene], pseudo_dir=pseudo, run=run, init=ckpt).train(progress=False)
    return evaluate(model_from_checkpoint(run / "checkpoints" / "last.pt"), [scene], max_depth=80)


def test_a_short_finetune_with_the_metric_departures_keeps_and_improves_the_scale(
    surround_scene, surround_pseudo, pretrained, pretrained_scores, tmp_path
):
    """The metric preset's finetuning (the recipe's losses + the track loss + the pseudo depths'
    shape term; a 10-step warm-up here) from a pretrained checkpoint: the scale is kept (it moves
    by less than 10%, and not away from the metric one) and the depth improves."""
    from cli import TRAIN

    metric = TRAIN["metric"]
    # the term is exercised
    assert metric.finetune_pseudo_shape and metric.finetune_pseudo_weight > 0
    before = pretrained_scores
    after = _finetune(
        surround_scene,
        surround_pseudo,
        pretrained,
        tmp_path / "ft",
        warmup_steps=10,
        track_weight=metric.track_weight,
        finetune_pseudo_weight=metric.finetune_pseudo_weight,
        finetune_pseudo_shape=metric.finetune_pseudo_shape,
    )
    # Photometric finetuning alone is free in scale and drifts; with the metric departures the
    # scale may move towards the metric one (0.90 -> 0.95 at one thread per xdist worker) but
    # not away from it.
    scale_before, scale_after = before["scale_ratio_median"], after["scale_ratio_median"]
    assert abs(scale_after / scale_before - 1) < 0.1
    assert abs(scale_after - 1) <= abs(scale_before - 1) + 0.02
    assert after["mean"]["abs_rel"] < before["mean"]["abs_rel"]


def test_checkpoint_round_trip_and_resume(surround_scene, surround_pseudo, pretrained, tmp_path):
    run, _ = pretrained
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    assert state["epoch"] == 70 and (run / "config.json").is_file()
    assert sorted(p.name for p in (run / "checkpoints").glob("epoch_*.pt")) == [
        "epoch_035.pt",
        "epoch_070.pt",
    ]
    assert json.loads((run / "checkpoints" / "epoch_070.json").read_text()) == state["config"]
    model = model_from_checkpoint(run / "checkpoints" / "last.pt")
    again = model_from_checkpoint(run / "checkpoints" / "epoch_070.pt")
    x = torch.rand(1, 6, 3, 64, 96)
    with torch.no_grad():
        torch.testing.assert_close(model(x)[0], again(x)[0])
    cfg = TrainConfig.from_dict(state["config"])
    resumed = Trainer(cfg, [surround_scene], pseudo_dir=surround_pseudo, run=run)
    assert resumed.epoch == 70 and resumed.train(progress=False) == []  # nothing left to do
    with pytest.raises(InputError, match="another config"):
        Trainer(
            TrainConfig(stage="pretrain", epochs=3, model=SMALL),
            [surround_scene],
            pseudo_dir=surround_pseudo,
            run=run,
        )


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
