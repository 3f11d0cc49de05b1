"""Training converges (slow: `pytest -m slow`, about 3 minutes on 2 cores; not in the default
suite, whose 6-minute budget it would take half of): SfM pretraining learns the metric scale and
the rig's motion on one synthetic sample, and the metric preset's finetuning keeps the scale."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import pretrain, small_model
from depth_train.checkpoints import model_from_checkpoint
from depth_train.config import TrainConfig
from depth_train.evaluate import evaluate
from depth_train.train import Trainer

pytestmark = pytest.mark.slow

SMALL = small_model()


@pytest.fixture(scope="module")
def pretrained(surround_scene, surround_pseudo, tmp_path_factory):
    """70 steps of pretraining on the one target frame of the synthetic scene: the recipe's
    losses and start (disparity 0.5: a fraction of a metre) plus the track loss that makes the
    pose metric (the metric preset's departure), ResNet-18 for speed, lr 4e-4 decayed x0.1
    after 50 steps, a checkpoint every 35 steps."""
    run = tmp_path_factory.mktemp("run")
    return run, pretrain(surround_scene, surround_pseudo, run, epochs=70, save_every=35)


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


def test_a_short_finetune_with_the_metric_departures_keeps_the_scale_and_improves_the_depth(
    surround_scene, surround_pseudo, pretrained, pretrained_scores, tmp_path
):
    """The metric preset's finetuning (the recipe's losses + the track loss + the pseudo depths'
    shape term; a 10-step warm-up here) from a pretrained checkpoint: the scale is kept (it moves
    by less than 10%), the depth stays metric to 5% and improves."""
    from cli import TRAIN

    metric = TRAIN["metric"]
    # the term is exercised
    assert metric.finetune_pseudo_weight > 0 and metric.finetune_pseudo_shape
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
    # Photometric finetuning alone is free in scale and drifts. These 20 steps do not move the
    # scale towards 1 from wherever it starts: they settle near one scale of their own, 0.964 from
    # a pretrained 0.932 (pseudo depths of next-frame matches only) and 0.967 from 1.013 (the
    # default temporal window of 2; one thread each). So the bound is on the scale
    # itself, not on its distance from 1 growing.
    scale_before, scale_after = before["scale_ratio_median"], after["scale_ratio_median"]
    assert abs(scale_after / scale_before - 1) < 0.1
    assert abs(scale_after - 1) < 0.05
    assert after["mean"]["abs_rel"] < before["mean"]["abs_rel"]
