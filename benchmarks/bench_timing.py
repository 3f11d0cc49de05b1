"""A rig whose only error is timing (issue 52): rendered cameras that fire off the frame's time
and read their rows out with a rolling shutter, at 10 m/s, with true rotations. What does the
scene calibration do with it?

    .venv/bin/python benchmarks/bench_timing.py [--seeds 1 2 3] [--trigger-ms 20]
                     [--readout-ms 0 25] [--markdown benchmarks/results/timing.md]

Per draw: whether a rotation correction was applied and its largest rotation (every true
rotation is zero: the issue's target is at most 0.05 deg), which model the scene's held-out
check prefers, whether its trigger offsets were applied (calibration.json's `timing`), the
time model's fit (its held-out spread beside the rotations', its readout, and its largest
trigger offset error about the cameras' mean, which the scene cannot see), the depth error
(median abs rel against the rendered depth) of the default and of the given calibration on the
points both keep (the target: at most 1.02x the given calibration's), and a candidate guard:
whether the fitted rotations make the rig's and the car's motion's depths of the same
keypoints agree better (calibration.evidence.kinds_agreement, a paired sign test's z).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np

from common import write_markdown
from scenes import only_matches
from sfm_pseudo.cache import (
    MATCHES_FORMAT,
    PSEUDO_DEPTH_FORMAT,
    calibration_path,
    matches_path,
    open_cache,
    pseudo_depth_path,
)
from sfm_pseudo.calibration.evidence import kinds_agreement
from sfm_pseudo.config import TriangulateConfig
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.geometry import rotation_matrices
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.synthetic import Miscalibration, make_synthetic
from sfm_pseudo.tracks import load_graph, rotate_cameras
from sfm_pseudo.triangulate import triangulate

STREET = 5  # bench_calibration's street


def points(manifest: Path, out: Path) -> dict[tuple, float]:
    """(frame, camera, u, v) -> abs rel against the rendered depth, of every written point."""
    m = load_manifest(manifest, check_images=False)
    found = {}
    with open_cache(pseudo_depth_path(out, m.scene), PSEUDO_DEPTH_FORMAT, manifest=m) as f:
        for frame in m.frames:
            for name in m.ring:
                uv, z = f[f"{frame.id}/{name}/uv"][()], f[f"{frame.id}/{name}/depth"][()]
                gt = np.load(frame.depth[name])
                g = gt[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
                for (u, v), zi, gi in zip(uv.tolist(), z.tolist(), g.tolist()):
                    if gi > 0:
                        found[(frame.id, name, u, v)] = abs(zi - gi) / gi
    return found


def run(seed: int, trigger_ms: float, readout_ms: float, tmp: Path) -> dict:
    mc = Miscalibration(
        trigger_ms=trigger_ms, readout_ms=readout_ms, seed=seed, noise=2.0, gain=0.2
    )
    manifest = make_synthetic(tmp / f"scene{seed}", frames=4, seed=STREET, miscalib=mc)
    ours, given = tmp / f"ours{seed}", tmp / f"given{seed}"
    extract_matches(manifest, ours)
    shutil.copytree(ours, given, ignore=only_matches)
    triangulate(manifest, ours)
    triangulate(manifest, given, dataclasses.replace(TriangulateConfig(), calibrate=False))
    scene = load_manifest(manifest, check_images=False).scene
    doc = json.loads(calibration_path(ours, scene).read_text())
    a, b = points(manifest, ours), points(manifest, given)
    common = sorted(set(a) & set(b))
    applied = [c["degrees"] for c in doc["cameras"].values()] if doc["applied"] else [0.0]
    truth = json.loads((manifest.parent / "truth.json").read_text())["miscalibration"]
    m = load_manifest(manifest, check_images=False)
    with open_cache(matches_path(ours, scene), MATCHES_FORMAT, manifest=m) as mf:
        g = load_graph(mf, m, motion=False)
    fitted = np.array([doc["cameras"][n]["fitted_rotvec"] for n in m.ring])
    poses = rotate_cameras(g.world_from_cam, g.camera, rotation_matrices(fitted))
    agree_z, _ = kinds_agreement(g, poses, g.world_from_cam)
    timing = doc["explained"]["models"].get("trigger offsets", {})
    held = {k: v["held_out_spread_px"] for k, v in doc["explained"]["models"].items()}
    true_dt = np.array([1000 * c["trigger_s"] for c in truth["cameras"].values()])
    fit_dt = np.array(timing.get("dt_ms", np.full(len(true_dt), np.nan)))
    # a common offset of every camera moves nothing the scene can see: compare about the mean
    dt_error = np.abs((fit_dt - fit_dt.mean()) - (true_dt - true_dt.mean())).max()
    return {
        "seed": seed,
        "trigger_ms": [1000 * c["trigger_s"] for c in truth["cameras"].values()],
        "applied": doc["applied"],
        "timing_applied": doc.get("timing", {}).get("applied", False),
        "part": doc["summary"]["part"],
        "max_applied_deg": max(applied),
        "fitted_max_deg": max(
            float(np.degrees(np.linalg.norm(c["fitted_rotvec"]))) for c in doc["cameras"].values()
        ),
        "verdict": doc["explained"].get("verdict"),
        "agree_z": agree_z,
        "held_out": (held.get("per-camera rotations"), held.get("trigger offsets")),
        "readout_fit_ms": timing.get("readout_ms", float("nan")),
        "dt_error_ms": float(dt_error),
        "points": (len(a), len(b)),
        "common": len(common),
        "median_default": float(np.median([a[k] for k in common])),
        "median_given": float(np.median([b[k] for k in common])),
    }


def table(rows: list[dict]) -> str:
    lines = [
        "| readout ms | draw | trigger offsets ms | rotations applied | largest applied deg | "
        "largest fitted deg | "
        "model the check prefers | offsets applied | held-out px rotations / time model | "
        "fitted readout ms | "
        "offsets' largest error ms | rig / motion agreement z | points default / given | "
        "common | median abs rel default | given | default / given |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        offsets = ", ".join(f"{t:+.0f}" for t in r["trigger_ms"])
        lines.append(
            f"| {r['readout_ms']:g} | {r['seed']} | {offsets} | "
            f"{r['applied']} ({r['part'] or '-'}) | "
            f"{r['max_applied_deg']:.3f} | {r['fitted_max_deg']:.3f} | {r['verdict']} | "
            f"{r['timing_applied']} | "
            f"{r['held_out'][0]:.3f} / {r['held_out'][1]:.3f} | {r['readout_fit_ms']:.1f} | "
            f"{r['dt_error_ms']:.1f} | {r['agree_z']:+.1f} | "
            f"{r['points'][0]} / {r['points'][1]} | {r['common']} | {r['median_default']:.4f} | "
            f"{r['median_given']:.4f} | {r['median_default'] / r['median_given']:.3f} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--trigger-ms", type=float, default=20.0, help="cameras fire within +-MS")
    ap.add_argument(
        "--readout-ms", type=float, nargs="+", default=[0.0, 25.0], help="rolling shutter readouts"
    )
    ap.add_argument("--markdown", type=Path, default=None, help="write the table here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        rows = [
            {**run(s, args.trigger_ms, r, Path(d) / f"r{r:g}"), "readout_ms": r}
            for r in args.readout_ms
            for s in args.seeds
        ]
    text = (
        f"The rendered 4-frame ring (street {STREET}, 640x384, noise 2, gains 0.2), cameras "
        f"firing within +-{args.trigger_ms:g} ms of the frame's time, global shutters (readout "
        "0) or rolling ones, at 10 m/s; every stated rotation is true.\n\n" + table(rows)
    )
    print(text)
    if args.markdown:
        write_markdown(args.markdown, "A rig whose only error is timing", text)


if __name__ == "__main__":
    main()
