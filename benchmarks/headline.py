"""The README's headline table, from the JSON the benchmarks wrote (no run of its own):

    .venv/bin/python benchmarks/headline.py [--readme README.md]

- benchmarks/results/calibration_real.json (bench_calibration_real.py --out): the DDAD sample
  and the standing PandaSet car against their LiDAR;
- benchmarks/results/calibration.json (bench_calibration.py --out): the rendered ring, clean
  and miscalibrated by 0.3 degrees, against its dense depth.

Each row: the default, the given calibration (--no-calibrate) and SurroundDepth's recipe, as
points @ median abs rel, with the share of points off by more than 10%.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from common import REPO, replace_block

RESULTS = REPO / "benchmarks" / "results"
REAL_ROWS = ("DDAD scene_02 (3 frames, moving)", "PandaSet 002 frames 00-09 (standing)")
RENDERED_ROWS = ("ring, 4 frames, clean", "ring, 4 frames, 0.3 deg")


def _cell(m: dict | None) -> str:
    if not m or not m.get("points"):
        return "no points"
    return f"{m['points']:,} @ {m['median_abs_rel']:.4f} ({100 * m['frac_abs_rel_gt_0_1']:.1f}%)"


def _median(rows: list[dict], key: str) -> dict:
    """The metrics of the draw with the median error among `rows` (one draw's numbers, so that
    its points and errors belong together)."""
    ms = [r[key] for r in rows if r.get(key)]
    target = statistics.median_low([m["median_abs_rel"] for m in ms])
    return next(m for m in ms if m["median_abs_rel"] == target)


def table() -> str:
    real = {
        r["scene"]: r["rows"] for r in json.loads((RESULTS / "calibration_real.json").read_text())
    }
    rendered = json.loads((RESULTS / "calibration.json").read_text())
    lines = [
        "`.venv/bin/python benchmarks/headline.py --readme README.md` (from "
        "benchmarks/results/calibration_real.json and calibration.json; points @ median abs rel "
        "(share off by more than 10%)):",
        "",
        "| scene | ground truth | default | given calibration | SurroundDepth's recipe |",
        "|---|---|---|---|---|",
    ]
    for scene in REAL_ROWS:
        rows = real[scene]
        paper = next(v for k, v in rows.items() if k.startswith("paper"))
        cells = (rows["default"], rows["--no-calibrate"], paper)
        lines.append(f"| {scene} | LiDAR | " + " | ".join(map(_cell, cells)) + " |")
    for scene in RENDERED_ROWS:
        draws = [r for r in rendered if r["scene"] == scene]
        cells = (_median(draws, k) for k in ("ours", "given", "paper"))
        n = f", the median-error draw of {len(draws)}" if len(draws) > 1 else ""
        lines.append(f"| rendered {scene}{n} | dense | " + " | ".join(map(_cell, cells)) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readme", type=Path, default=None, help="fill this document's block")
    args = ap.parse_args()
    text = table()
    print(text)
    if args.readme:
        replace_block(args.readme, "benchmarks/headline.py", text)


if __name__ == "__main__":
    main()
