"""Pseudo-depth accuracy on the real DDAD sample against LiDAR: the paper's recipe side by side
with ours, and how well sigma predicts the error.

    .venv/bin/python benchmarks/bench_pseudo_ddad.py [--realdata ../shared/realdata]

Scene_02: 3 frames x 6 cameras at 1936x1216 (a correspondence counts once in each of its two
images). Targets (issue 4): at least 2x the points of the paper recipe at gamma 1 px with a
median abs rel <= 0.08; a sigma that predicts the error (median abs rel of the lowest and the
highest sigma quartile). The default keeps motion stereo points (one camera over frames) beside
the rig's; "rig's points only" drops them from the same matches. Two more extractions: without
the pairs across time (--no-cross-time), on COLMAP's SIFT (--features colmap), and with
OpenCV's plain SIFT descriptors instead of the default RootSIFT (--set sift.root=false).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import tempfile
import time
from pathlib import Path

from common import MARKDOWN_HELP, REPO, tee_markdown
from sfm_pseudo.config import EXTRACT_PRESETS as EXTRACT
from sfm_pseudo.config import TRIANGULATE_PRESETS as TRIANGULATE
from sfm_pseudo.config import EvalConfig
from sfm_pseudo.evaluate_pseudo import evaluate_pseudo
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.triangulate import triangulate

ROWS = [
    ("paper recipe, gamma 1 px", "paper", TRIANGULATE["paper"]),
    ("paper recipe, gamma 3 px", "paper", dataclasses.replace(TRIANGULATE["paper"], gamma=3.0)),
    (
        "ours, gamma 3, pairs, no calib.",
        "overlap",
        dataclasses.replace(
            TRIANGULATE["default"], calibrate=False, tracks=False, gamma=3.0, max_reproj=2.0
        ),
    ),
    (
        "ours, given calibration",
        "overlap",
        dataclasses.replace(TRIANGULATE["default"], calibrate=False),
    ),
    (
        "ours, pairs (no tracks)",
        "overlap",
        dataclasses.replace(TRIANGULATE["default"], tracks=False),
    ),
    (
        "ours, rig's points only",
        "overlap",
        dataclasses.replace(TRIANGULATE["default"], motion_points=False),
    ),
    ("ours (default)", "overlap", TRIANGULATE["default"]),
    ("ours, --no-cross-time", "no_cross", TRIANGULATE["default"]),
    ("ours, --features colmap", "colmap_sift", TRIANGULATE["default"]),
    ("ours, --set sift.root=false", "plain_sift", TRIANGULATE["default"]),
    (
        "ours, motion sigma/z <= 0.05",
        "overlap",
        dataclasses.replace(TRIANGULATE["default"], motion_max_rel_sigma=0.05),
    ),
    (
        "ours + sigma/z <= 0.05",
        "overlap",
        dataclasses.replace(TRIANGULATE["default"], max_rel_sigma=0.05),
    ),
]


overlap = EXTRACT["overlap"]
EXTRACTIONS = {  # what the rows' matches come from
    "paper": EXTRACT["paper"],
    "overlap": overlap,
    "no_cross": dataclasses.replace(overlap, cross_time=False),
    "colmap_sift": dataclasses.replace(
        overlap, sift=dataclasses.replace(overlap.sift, backend="colmap")
    ),
    "plain_sift": dataclasses.replace(overlap, sift=dataclasses.replace(overlap.sift, root=False)),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realdata", type=Path, default=None)
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE", help=MARKDOWN_HELP)
    args = ap.parse_args()
    with tee_markdown(args.markdown, "Pseudo depth on the DDAD sample"):
        if args.realdata:
            os.environ["SFM_PSEUDO_REALDATA"] = str(args.realdata.resolve())
        manifest = REPO / "data_manifests" / "ddad_sample" / "scene_02.json"
        print(
            f"machine: {platform.machine()}, {os.cpu_count()} cores; DDAD scene_02, 18 images, "
            "LiDAR r "
            "= 2 window"
        )
        with tempfile.TemporaryDirectory() as tmp:
            outs = {}
            for preset, cfg in EXTRACTIONS.items():
                t0 = time.perf_counter()
                outs[preset] = Path(tmp) / preset
                extract_matches(manifest, outs[preset], cfg)
                print(f"extract-matches {preset}: {time.perf_counter() - t0:.1f} s")
            head = (
                f"{'recipe':<32} | {'points':>6} | {'scored':>6} | {'med absrel':>10} | "
                f"{'mean absrel':>11} | "
                f"{'d<1.25':>6} | {'>10%':>6} | {'x points':>8}"
            )
            print("\n" + head + "\n" + "-" * len(head))
            base = None
            quartiles = {}
            for name, preset, cfg in ROWS:
                _, _, stats = triangulate(manifest, outs[preset], cfg, overwrite=True)
                _, path, s = evaluate_pseudo(manifest, outs[preset], EvalConfig(pictures=False))
                base = base or s["points"]
                import json

                quartiles[name] = json.loads(path.read_text())["sigma_quartiles"]
                print(
                    f"{name:<32} | {s['points']:6d} | {s['scored']:6d} | "
                    f"{s['median_abs_rel']:10.4f} | "
                    f"{s['mean_abs_rel']:11.4f} | {s['delta_1_25']:6.3f} | "
                    f"{s['frac_abs_rel_gt_0_1']:6.3f} | "
                    f"{s['points'] / base:7.2f}x"
                )
                if stats.get("calibration"):
                    c = stats["calibration"]
                    print(
                        f"{'':<32}   (calibration applied: {c['applied']}, largest correction "
                        f"{c['max_correction_deg']:.3f} deg, held-out spread "
                        f"{c['held_out_spread_px']} "
                        "px)"
                    )
            print(
                "\nsigma quartiles of 'ours (default)' (sigma / depth predicted; median abs rel "
                "measured)"
            )
            print(f"{'quartile':>8} | {'points':>6} | {'pred. sigma/z':>13} | {'med absrel':>10}")
            for q in quartiles["ours (default)"]:
                print(
                    f"{q['quartile']:>8} | {q['points']:6d} | "
                    f"{q['median_predicted_rel_sigma']:13.4f} "
                    "| "
                    f"{q['median_abs_rel']:10.3f}"
                )


if __name__ == "__main__":
    main()
