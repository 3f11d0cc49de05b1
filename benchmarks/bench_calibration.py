"""Pseudo depth on rigs whose calibration is off: the scene calibration against the given one
and against the paper's recipe, on synthetic rigs with known errors (dense ground truth).

    .venv/bin/python benchmarks/bench_calibration.py [--size 640x384]

Scenes (6 cameras, street seed 5; 'miscalibrated' = every camera but the first rotated by
0.3 degrees about a random axis, pixel noise 2 grey levels, exposure gains +-20%):

  clean 4 frames / miscalibrated 4 frames / clean 1 frame / miscalibrated 1 frame /
  nuScenes-like 1 frame (rotations of 1.5 degrees: per-pair epipolar offsets of 2-15 px)

For each: points, median and p95 abs rel of `ours` (default) and of `--preset paper` (its
own extract-matches and triangulate; gamma 10 px for the nuScenes-like row), the gauge-free
rotation error of the calibration per camera (after the best common rotation of the rig,
which a scene cannot fix), and the calibration's share of the extract-matches time. The DDAD
row is benchmarks/bench_pseudo_ddad.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sfm_pseudo.cache import calibration_path  # noqa: E402
from sfm_pseudo.calibrate import calibrate  # noqa: E402
from sfm_pseudo.evaluate_pseudo import EvalConfig, evaluate_pseudo  # noqa: E402
from sfm_pseudo.extract_matches import PRESETS as EXTRACT  # noqa: E402
from sfm_pseudo.extract_matches import extract_matches  # noqa: E402
from sfm_pseudo.manifest import load_manifest  # noqa: E402
from sfm_pseudo.synthetic import Miscalibration, make_synthetic, read_truth  # noqa: E402
from sfm_pseudo.triangulate import PRESETS as TRIANGULATE  # noqa: E402
from sfm_pseudo.triangulate import triangulate  # noqa: E402

SCENES = [  # name, frames, miscalibration, paper gamma
    ("clean, 4 frames", 4, None, 1.0),
    ("miscalibrated 0.3 deg, 4 frames", 4, Miscalibration(rotation_deg=0.3, noise=2.0, gain=0.2, seed=1), 1.0),
    ("clean, 1 frame", 1, None, 1.0),
    ("miscalibrated 0.3 deg, 1 frame", 1, Miscalibration(rotation_deg=0.3, noise=2.0, gain=0.2, seed=1), 1.0),
    ("nuScenes-like 1.5 deg, 1 frame", 1, Miscalibration(rotation_deg=1.5, noise=2.0, gain=0.2, seed=2), 10.0),
]


def gauge_free_errors(manifest: Path, out: Path) -> np.ndarray:
    m = load_manifest(manifest, check_images=False)
    truth = read_truth(manifest)["T_rig_from_cam"]
    doc = json.loads(calibration_path(out, m.scene).read_text())
    est = {n: np.array(doc["cameras"][n]["T_rig_from_cam"])[:3, :3] for n in m.ring}
    G = Rotation.from_matrix([truth[n][:3, :3] @ est[n].T for n in m.ring]).mean().as_matrix()
    return np.array([np.degrees(Rotation.from_matrix(truth[n][:3, :3].T @ G @ est[n]).magnitude()) for n in m.ring])


def run_scene(tmp: Path, name: str, frames: int, miscalib, paper_gamma: float, size) -> dict:
    root = tmp / name.split(",")[0].replace(" ", "_") / f"f{frames}"
    manifest = make_synthetic(root, cameras=6, frames=frames, size=size, seed=5, miscalib=miscalib)
    row = {"scene": name}
    t0 = time.perf_counter()
    extract_matches(manifest, root / "ours", EXTRACT["overlap"])
    row["extract_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, _, cal = calibrate(manifest, root / "ours")
    row["calibrate_s"] = time.perf_counter() - t0
    row["applied"] = cal["applied"]
    t0 = time.perf_counter()
    triangulate(manifest, root / "ours")
    row["triangulate_s"] = time.perf_counter() - t0
    row["ours"] = evaluate_pseudo(manifest, root / "ours", EvalConfig(pictures=False))[2]
    row["rot_err_deg"] = gauge_free_errors(manifest, root / "ours")
    triangulate(manifest, root / "ours", dataclasses.replace(TRIANGULATE["default"], calibrate=False), overwrite=True)
    row["given"] = evaluate_pseudo(manifest, root / "ours", EvalConfig(pictures=False))[2]
    extract_matches(manifest, root / "paper", EXTRACT["paper"])  # unguided: triangulate re-gates at paper_gamma
    triangulate(manifest, root / "paper", dataclasses.replace(TRIANGULATE["paper"], gamma=paper_gamma))
    row["paper"] = evaluate_pseudo(manifest, root / "paper", EvalConfig(pictures=False))[2]
    row["paper_gamma"] = paper_gamma
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="640x384")
    args = ap.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; 6 cameras at {size[0]}x{size[1]}, dense GT")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, frames, miscalib, gamma in SCENES:
            rows.append(run_scene(Path(tmp), name, frames, miscalib, gamma, size))
    head = (f"{'scene':<32} | {'recipe':<18} | {'points':>6} | {'med absrel':>10} | {'p95 absrel':>10} | "
            f"{'x points':>8}")
    print("\n" + head + "\n" + "-" * len(head))
    for r in rows:
        base = r["paper"]["points"] or 1
        for label, key in (("ours", "ours"), ("ours, given calib.", "given"), (f"paper, gamma {r['paper_gamma']:g}",
                                                                             "paper")):
            s = r[key]
            print(f"{r['scene']:<32} | {label:<18} | {s['points']:6d} | {s.get('median_abs_rel', np.nan):10.4f} | "
                  f"{s.get('p95_abs_rel', np.nan):10.4f} | {s['points'] / base:7.2f}x")
    print(f"\n{'scene':<32} | {'applied':>7} | {'rot. err deg (max, mean)':>24} | {'extract s':>9} | "
          f"{'calibrate s':>11} | {'share':>6} | {'triangulate s':>13}")
    for r in rows:
        e = r["rot_err_deg"]
        print(f"{r['scene']:<32} | {str(r['applied']):>7} | {e.max():11.3f}, {e.mean():10.3f} | {r['extract_s']:9.1f} | "
              f"{r['calibrate_s']:11.2f} | {r['calibrate_s'] / r['extract_s']:6.1%} | {r['triangulate_s']:13.2f}")
    clean4, mis4, clean1, mis1, nus = rows
    print("\ntargets (issue 12):")
    print(f"  4 frames miscalibrated: points {mis4['ours']['points'] / clean4['ours']['points']:.0%} of clean "
          f"(>= 90%), median {mis4['ours']['median_abs_rel'] / clean4['ours']['median_abs_rel']:.2f}x clean (<= 1.5x), "
          f"rotation error max {mis4['rot_err_deg'].max():.3f} deg (< 0.03)")
    print(f"  1 frame miscalibrated: points {mis1['ours']['points'] / clean1['ours']['points']:.0%} of clean (>= 70%), "
          f"median {mis1['ours']['median_abs_rel'] / clean1['ours']['median_abs_rel']:.2f}x clean (<= 2x)")
    print(f"  clean 4 frames: {clean4['ours']['points'] / clean4['paper']['points']:.2f}x the paper's points (>= 1.5x), "
          f"median {clean4['ours']['median_abs_rel']:.4f} vs {clean4['paper']['median_abs_rel']:.4f}, "
          f"p95 {clean4['ours']['p95_abs_rel']:.4f} vs {clean4['paper']['p95_abs_rel']:.4f}")
    print(f"  nuScenes-like: {nus['ours']['points']} points at {nus['ours']['median_abs_rel']:.4f} vs paper gamma 10 "
          f"{nus['paper']['points']} at {nus['paper']['median_abs_rel']:.4f}")


if __name__ == "__main__":
    main()
