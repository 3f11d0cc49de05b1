"""`sfm-pseudo demo`: a synthetic six-camera scene through every pipeline stage, with a report."""

from __future__ import annotations

import time
from pathlib import Path

from .atomic import write_json
from .evaluate_pseudo import evaluate_pseudo, format_table
from .extract_matches import extract_matches
from .synthetic import make_synthetic
from .triangulate import triangulate


def run_demo(out: str | Path, *, frames: int = 3, size: tuple[int, int] = (640, 384)) -> dict:
    """make-synthetic -> extract-matches -> triangulate -> evaluate-pseudo under `out`.

    Returns the report (also written to out/demo_report.json); report["table"] is the text
    table of evaluate-pseudo.
    """
    out = Path(out)
    timings = {}
    t = time.perf_counter()
    manifest = make_synthetic(out / "scene", cameras=6, frames=frames, size=size)
    timings["make-synthetic"] = time.perf_counter() - t
    stages = {}
    for name, fn in (("extract-matches", extract_matches), ("triangulate", triangulate),
                     ("evaluate-pseudo", evaluate_pseudo)):
        t = time.perf_counter()
        status, path, stats = fn(manifest, out / "pipeline")
        timings[name] = time.perf_counter() - t
        stages[name] = {"status": status, "output": str(path)}
    metrics = evaluate_pseudo(manifest, out / "pipeline")[2]
    report = {"manifest": str(manifest), "stages": stages,
              "seconds": {k: round(v, 2) for k, v in timings.items()},
              "summary": {k: metrics.get(k) for k in ("points", "scored", "points_per_image", "median_abs_rel",
                                                      "p95_abs_rel", "frac_abs_rel_gt_0_1")},
              "table": format_table(out / "pipeline", manifest)}
    write_json(out / "demo_report.json", report)
    return report
