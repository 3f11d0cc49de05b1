"""Pseudo depth on rigs whose calibration is off: the scene calibration against the given one
and against the paper's recipe, on synthetic rigs with known errors (dense ground truth).

    .venv/bin/python benchmarks/bench_calibration.py [--size 640x384] [--streets 5] [--seeds 1]

Scenes (6 cameras, street seeds --streets; 'miscalibrated' = every camera but the first rotated
by 0.3 degrees about a random axis, pixel noise 2 grey levels, exposure gains +-20%, drawn from
each miscalibration seed of --seeds: several seeds show how much a result depends on the draw):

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

SCENES = [  # name, frames, miscalibration (its seed: 1 + the --seeds offset), paper gamma
    ("clean, 4 frames", 4, None, 1.0),
    ("miscalibrated 0.3 deg, 4 frames", 4, Miscalibration(rotation_deg=0.3, noise=2.0, gain=0.2, seed=1), 1.0),
    ("clean, 1 frame", 1, None, 1.0),
    ("miscalibrated 0.3 deg, 1 frame", 1, Miscalibration(rotation_deg=0.3, noise=2.0, gain=0.2, seed=1), 1.0),
    ("nuScenes-like 1.5 deg, 1 frame", 1, Miscalibration(rotation_deg=1.5, noise=2.0, gain=0.2, seed=2), 10.0),
]


def scenes(streets: list[int], seeds: list[int]) -> list[tuple]:
    """(street, name, frames, miscalibration, paper gamma): the clean scenes once a street, the
    miscalibrated ones once a miscalibration seed (seed s shifts each kind's own seed by s - 1,
    so --seeds 1 is the table of the README)."""
    out = []
    for street in streets:
        for name, frames, miscalib, gamma in SCENES:
            for seed in (seeds if miscalib else seeds[:1]):
                mc = dataclasses.replace(miscalib, seed=miscalib.seed + seed - 1) if miscalib else None
                out.append((street, name, frames, mc, gamma))
    return out


def gauge_free_errors(manifest: Path, out: Path) -> np.ndarray:
    m = load_manifest(manifest, check_images=False)
    truth = read_truth(manifest)["T_rig_from_cam"]
    doc = json.loads(calibration_path(out, m.scene).read_text())
    est = {n: np.array(doc["cameras"][n]["T_rig_from_cam"])[:3, :3] for n in m.ring}
    G = Rotation.from_matrix([truth[n][:3, :3] @ est[n].T for n in m.ring]).mean().as_matrix()
    return np.array([np.degrees(Rotation.from_matrix(truth[n][:3, :3].T @ G @ est[n]).magnitude()) for n in m.ring])


def run_scene(tmp: Path, street: int, name: str, frames: int, miscalib, paper_gamma: float, size) -> dict:
    seed = miscalib.seed if miscalib else 0
    root = tmp / f"street{street}" / name.split(",")[0].replace(" ", "_") / f"f{frames}_m{seed}"
    manifest = make_synthetic(root, cameras=6, frames=frames, size=size, seed=street, miscalib=miscalib)
    row = {"scene": name, "street": street, "miscalib_seed": seed}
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


def label(r: dict) -> str:
    return f"{r['scene']} s{r['street']}" + (f" m{r['miscalib_seed']}" if r["miscalib_seed"] else "")


def print_targets(rows: list[dict]) -> None:
    """Each target of issue 12, scene by scene against the clean scene of its street: how many
    draws meet it, and the median and worst of the ratio."""
    clean = {(r["street"], r["scene"].split(", ")[1]): r for r in rows if r["scene"].startswith("clean")}

    def ratios(kind: str, frames: str) -> list[tuple[float, float, dict]]:
        out = []
        for r in rows:
            if r["scene"].startswith(kind) and r["scene"].endswith(frames):
                c = clean[(r["street"], frames)]["ours"]
                out.append((r["ours"]["points"] / c["points"], r["ours"]["median_abs_rel"] / c["median_abs_rel"], r))
        return out

    def line(what: str, items: list, ok) -> None:
        hits = sum(bool(ok(*i)) for i in items)
        med = np.median([i[1] for i in items])
        worst = max(i[1] for i in items)
        print(f"  {what}: {hits} of {len(items)} draws; median error {med:.2f}x clean (worst {worst:.2f}x), "
              f"points {min(i[0] for i in items):.0%}-{max(i[0] for i in items):.0%} of clean")

    print("\ntargets (issue 12), each miscalibrated draw against the clean scene of its street:")
    mis4 = ratios("miscalibrated", "4 frames")
    line("4 frames: >= 90% of the points, <= 1.5x the error, rotation error < 0.03 deg", mis4,
         lambda p, e, r: p >= 0.9 and e <= 1.5 and r["rot_err_deg"].max() < 0.03)
    line("1 frame: >= 70% of the points, <= 2x the error", ratios("miscalibrated", "1 frame"),
         lambda p, e, r: p >= 0.7 and e <= 2.0)
    for r in rows:
        if r["scene"] == "clean, 4 frames":
            o, pp = r["ours"], r["paper"]
            print(f"  clean 4 frames, street {r['street']}: {o['points'] / pp['points']:.2f}x the paper's points "
                  f"(>= 1.5x), median {o['median_abs_rel']:.4f} vs {pp['median_abs_rel']:.4f}, "
                  f"p95 {o['p95_abs_rel']:.4f} vs {pp['p95_abs_rel']:.4f}")
    for r in rows:
        if r["scene"].startswith("nuScenes"):
            print(f"  {label(r)}: {r['ours']['points']} points at {r['ours']['median_abs_rel']:.4f} vs "
                  f"paper gamma 10 {r['paper']['points']} at {r['paper']['median_abs_rel']:.4f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="640x384")
    ap.add_argument("--streets", type=int, nargs="+", default=[5], help="street (world) seeds")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1], help="miscalibration draws of each kind")
    ap.add_argument("--out", type=Path, default=None, help="JSON of the rows")
    args = ap.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; 6 cameras at {size[0]}x{size[1]}, dense GT; "
          f"streets {args.streets}, miscalibration seeds {args.seeds}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for spec in scenes(args.streets, args.seeds):
            rows.append(run_scene(Path(tmp), *spec, size))
            if args.out:
                args.out.write_text(json.dumps(rows, indent=1, default=lambda a: np.asarray(a).tolist()))
    w = max(len(label(r)) for r in rows)
    head = (f"{'scene':<{w}} | {'recipe':<18} | {'points':>6} | {'med absrel':>10} | {'p95 absrel':>10} | "
            f"{'x points':>8}")
    print("\n" + head + "\n" + "-" * len(head))
    for r in rows:
        base = r["paper"]["points"] or 1
        for name, key in (("ours", "ours"), ("ours, given calib.", "given"), (f"paper, gamma {r['paper_gamma']:g}",
                                                                            "paper")):
            s = r[key]
            print(f"{label(r):<{w}} | {name:<18} | {s['points']:6d} | {s.get('median_abs_rel', np.nan):10.4f} | "
                  f"{s.get('p95_abs_rel', np.nan):10.4f} | {s['points'] / base:7.2f}x")
    print(f"\n{'scene':<{w}} | {'applied':>7} | {'rot. err deg (max, mean)':>24} | {'extract s':>9} | "
          f"{'calibrate s':>11} | {'share':>6} | {'triangulate s':>13}")
    for r in rows:
        e = r["rot_err_deg"]
        print(f"{label(r):<{w}} | {str(r['applied']):>7} | {e.max():11.3f}, {e.mean():10.3f} | {r['extract_s']:9.1f} | "
              f"{r['calibrate_s']:11.2f} | {r['calibrate_s'] / r['extract_s']:6.1%} | {r['triangulate_s']:13.2f}")
    print_targets(rows)


if __name__ == "__main__":
    main()
