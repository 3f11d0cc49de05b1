"""`sfm-pseudo demo`: a synthetic six-camera scene through every pipeline stage, with a report."""

from __future__ import annotations

import time
from pathlib import Path

from .atomic import write_json
from .config import EXTRACT_PRESETS as EXTRACT_PRESETS
from .config import TRIANGULATE_PRESETS as TRIANGULATE_PRESETS
from .config import CalibrateConfig, EvalConfig
from .evaluate_pseudo import format_table
from .owned import check_replaceable, record
from .run import RunOptions, run_stage
from .synthetic import make_synthetic


class StageFailed(RuntimeError):
    """A stage of the demo failed on its scene (the error names the stage and why)."""


def run_demo(
    out: str | Path,
    *,
    frames: int = 3,
    size: tuple[int, int] = (640, 384),
    train: bool = False,
    train_steps: int = 100,
) -> dict:
    """make-synthetic -> extract-matches -> triangulate -> evaluate-pseudo under `out`, each
    stage run as the CLI runs it (sfm_pseudo.run: validation, lock, report).

    Returns the report (also written to out/demo_report.json); report["table"] is the text
    table of evaluate-pseudo.
    """
    out = Path(out)
    check_replaceable([out / "demo_report.json"], out)  # a user's file of that name stays
    timings = {}
    t = time.perf_counter()
    manifest = make_synthetic(out / "scene", cameras=6, frames=frames, size=size)
    timings["make-synthetic"] = time.perf_counter() - t
    stages = {}
    for name, cfg, extra in (
        ("extract-matches", EXTRACT_PRESETS["overlap"], {}),
        ("triangulate", TRIANGULATE_PRESETS["default"], {"calibration": CalibrateConfig()}),
        ("evaluate-pseudo", EvalConfig(), {}),
    ):
        outcome = run_stage(name, [manifest], out / "pipeline", cfg, RunOptions(jobs=1), **extra)
        [result] = outcome.results
        if result.status == "failed":
            raise StageFailed(f"demo: {name} failed: {result.error.splitlines()[0]}")
        timings[name] = outcome.seconds
        stages[name] = {"status": result.status, "output": result.output}
    metrics = result.stats  # evaluate-pseudo, the last stage, returns the scene metrics
    if train:
        stages["train"] = _train(manifest, out, train_steps)
    report = {
        "manifest": str(manifest),
        "stages": stages,
        "seconds": {k: round(v, 2) for k, v in timings.items()},
        "summary": {
            k: metrics.get(k)
            for k in (
                "points",
                "scored",
                "points_per_image",
                "median_abs_rel",
                "p95_abs_rel",
                "frac_abs_rel_gt_0_1",
            )
        },
        "table": format_table(out / "pipeline", manifest),
    }
    record([write_json(out / "demo_report.json", report)], out)
    return report


def _train(manifest: Path, out: Path, steps: int) -> dict:
    """A short SfM pretraining run at 96x64 (a few minutes on a laptop CPU): enough to show the
    network taking the metric scale from the pseudo depths."""
    from depth_train.evaluate import evaluate
    from depth_train.networks import ModelConfig
    from depth_train.train import TrainConfig, Trainer, model_from_checkpoint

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
