"""The training step of `sfm-pseudo demo --train`: a short pretraining on the demo's pseudo
depths and the learned scale (sfm_pseudo.demo.run_demo calls it through its `train` hook)."""

from __future__ import annotations

from pathlib import Path

from .checkpoints import model_from_checkpoint
from .config import TrainConfig
from .evaluate import evaluate
from .networks import ModelConfig
from .train import Trainer


def pretrain(manifest: Path, out: Path, steps: int = 100) -> dict:
    """A short SfM pretraining run at 96x64 (a few minutes on a laptop CPU): enough to show the
    network taking the metric scale from the pseudo depths."""
    # The recipe's losses and start; ResNet-18 and lr 2e-4 (x0.1 after 70% of the steps) to be
    # quick.
    cfg = TrainConfig(
        stage="pretrain",
        epochs=steps,
        lr=2e-4,
        lr_step=max(1, int(0.7 * steps)),
        save_every=steps,
        model=ModelConfig(
            height=64, width=96, cvt_depth=1, max_depth=100, encoder_depth=18, pose_encoder_depth=18
        ),
    )
    run = out / "run"
    history = Trainer(cfg, [manifest], pseudo_dir=out / "pipeline", run=run).train()
    report = evaluate(
        model_from_checkpoint(run / "checkpoints" / "last.pt"), [manifest], max_depth=80
    )
    return {
        "run": str(run),
        "first_pseudo_loss_m": round(history[0]["pseudo"], 3) if history else None,
        "last_pseudo_loss_m": round(history[-1]["pseudo"], 3) if history else None,
        "scale_ratio_median": round(report["scale_ratio_median"], 3),
        "abs_rel": round(report["mean"]["abs_rel"], 3),
    }
