"""`sfm-pseudo demo`: a synthetic six-camera scene through every pipeline stage, with a report."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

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
    train: Callable[[Path, Path], dict] | None = None,
) -> dict:
    """make-synthetic -> extract-matches -> triangulate -> evaluate-pseudo under `out`, each
    stage run as the CLI runs it (sfm_pseudo.run: validation, lock, report); then, when given,
    `train(manifest, out)` (the CLI passes depth_train.demo.pretrain: the pipeline does not
    import the training package) and its report under stages["train"].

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
    if train is not None:
        stages["train"] = train(manifest, out)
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
