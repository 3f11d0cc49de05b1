"""What one frame can tell about a rig's calibration: the directions of the 3C rotation
corrections that the ring's pairwise epipolar geometry observes, and what each costs in depth.

    .venv/bin/python benchmarks/bench_single_frame.py [--street 5] [--seed 1] [--deg 0.3]

One synthetic frame (6 cameras, 640x384, every camera but the first rotated by --deg about a
random axis, pixel noise 2 grey levels, gains +-20%). At the true calibration, the Sampson
errors of the scene's spatial matches give the information matrix J^T J over the corrections;
its eigenvectors are the principal directions, and residual spread / sqrt(eigenvalue) is the
1-sigma with which any unbiased estimator from these matches can know each (the Cramer-Rao
bound for independent keypoint errors). Per direction the table prints that sigma, the true
miscalibration along it, the scene calibration's estimate, and the median abs rel of the
pseudo depth when the calibration is the truth but for a 1-sigma error along that direction
(the depth this direction costs an optimal estimator). Rows above the table: the true, the
given and the scene's calibration, the free fit (every direction corrected: what the matches
alone say), and the truth with its weakest directions left at the given calibration. With
--deg 0 the given calibration is the truth, and the free fit shows how far the matches' own
systematic errors pull the weak directions.

The what-if calibrations are written into the scene's own calibration.json (the file
triangulate reads), so the depths come from the pipeline itself.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from common import MARKDOWN_HELP, tee_markdown
from sfm_pseudo.cache import MATCHES_FORMAT, matches_path, open_cache
from sfm_pseudo.calibrate import calibrate
from sfm_pseudo.config import EXTRACT_PRESETS as EXTRACT
from sfm_pseudo.config import CalibrateConfig, EvalConfig
from sfm_pseudo.evaluate_pseudo import evaluate_pseudo
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.robust import robust_spread
from sfm_pseudo.synthetic import Miscalibration, make_synthetic, read_truth
from sfm_pseudo.tracks import (
    SPATIAL,
    SampsonResiduals,
    epipolar_residuals,
    load_graph,
    matches_config,
    rotate_cameras,
)
from sfm_pseudo.triangulate import triangulate


class WhatIf:
    """Pseudo depth of one scene under a chosen correction (rotvec (C, 3), camera frame).

    The scene is calibrated with the defaults first, so that triangulate takes the edited file
    as current and reads its rotations."""

    def __init__(self, manifest: Path, out: Path):
        self.manifest, self.out = manifest, out
        self.m = load_manifest(manifest, check_images=False)
        _, self.path, _ = calibrate(manifest, out)
        self.doc = json.loads(self.path.read_text())

    def depth(self, rotvec: np.ndarray) -> dict:
        doc = dict(self.doc, applied=True)
        doc["cameras"] = {
            n: dict(self.doc["cameras"][n], rotvec=rotvec[c].tolist())
            for c, n in enumerate(self.m.ring)
        }
        self.path.write_text(json.dumps(doc))
        triangulate(self.manifest, self.out, overwrite=False)  # the rotations are in its cache key
        stats = evaluate_pseudo(self.manifest, self.out, EvalConfig(pictures=False))[2]
        self.path.write_text(json.dumps(self.doc))
        return stats


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--street", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1, help="miscalibration seed")
    ap.add_argument("--deg", type=float, default=0.3)
    ap.add_argument("--size", default="640x384")
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE", help=MARKDOWN_HELP)
    return ap.parse_args()


def main() -> None:
    args = _args()
    with tee_markdown(args.markdown, "What one frame observes of a rig"):
        size = tuple(int(v) for v in args.size.split("x"))
        print(
            f"machine: {platform.machine()}, {os.cpu_count()} cores; street {args.street}, 1 "
            "frame, "
            f"{size[0]}x{size[1]}, {args.deg} deg (seed {args.seed})"
        )
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            mc = Miscalibration(rotation_deg=args.deg, noise=2.0, gain=0.2, seed=args.seed)
            manifest = make_synthetic(
                tmp / "scene", cameras=6, frames=1, size=size, seed=args.street, miscalib=mc
            )
            out = tmp / "out"
            extract_matches(manifest, out, EXTRACT["overlap"])
            m = load_manifest(manifest, check_images=False)
            # Every direction counted as observed: the unconstrained fit of the scene's matches.
            _, free_path, _ = calibrate(manifest, out, CalibrateConfig(observable_deg=180.0))
            x_free = np.array(
                [json.loads(free_path.read_text())["cameras"][n]["rotvec"] for n in m.ring]
            )
            C = len(m.ring)
            truth = read_truth(manifest)["T_rig_from_cam"]
            x_true = np.array(
                [
                    Rotation.from_matrix(
                        m.cameras[n].rig_from_cam[:3, :3].T @ truth[n][:3, :3]
                    ).as_rotvec()
                    for n in m.ring
                ]
            )
            what = WhatIf(manifest, out)
            x_ours = (
                np.array([what.doc["cameras"][n]["rotvec"] for n in m.ring])
                if what.doc["applied"]
                else 0 * x_true
            )
            spatial, spread, info, basis, sigma = directions(m, out, x_true)
            rows = [
                ("true calibration", x_true),
                ("given calibration", 0 * x_true),
                ("scene calibration (ours)", x_ours),
                ("free fit: every direction corrected", x_free),
            ]
            for k in (1, 2, 3):
                weak = basis[:, :k]
                rows.append(
                    (
                        f"truth but the {k} weakest left as given",
                        x_true - (weak @ (weak.T @ x_true.ravel())).reshape(C, 3),
                    )
                )
            print(
                f"\n{len(spatial)} spatial matches, Sampson spread at the truth {spread:.3f} px\n"
            )
            print(f"{'calibration':<40} | {'points':>6} | {'median abs rel':>14} | {'p95':>7}")
            for name, x in rows:
                s = what.depth(x)
                print(
                    f"{name:<40} | {s['points']:6d} | {s['median_abs_rel']:14.4f} | "
                    f"{s['p95_abs_rel']:7.4f}"
                )
            print_directions(what, x_true, x_ours, basis, sigma)


def directions(m, out: Path, x_true: np.ndarray):
    """The principal directions of the correction that the scene's spatial matches measure at
    the truth: (matches, their Sampson spread, the information, its eigenvectors, the
    Cramer-Rao 1-sigma of each, radians)."""
    C = len(m.ring)
    with open_cache(matches_path(out, m.scene), MATCHES_FORMAT) as mf:
        g = load_graph(mf, m, use_world_poses=matches_config(mf).get("use_world_poses", True))
        band = matches_config(mf)["match"].get("guided_band") or np.inf
    poses = rotate_cameras(g.world_from_cam, g.camera, Rotation.from_rotvec(x_true).as_matrix())
    spatial = g.edges[
        (g.kind == SPATIAL)
        & (epipolar_residuals(g, poses).max(1) <= 3.0)
        & np.all(epipolar_residuals(g, g.world_from_cam) <= band, 1)
    ]
    sampson = SampsonResiduals(g, spatial)
    J = sampson.jacobian(poses, C)
    spread = robust_spread(np.abs(sampson(poses)))
    info, basis = np.linalg.eigh(J.T @ J)
    sigma = spread / np.sqrt(np.maximum(info, 1e-30))  # radians
    return spatial, spread, info, basis, sigma


def print_directions(what, x_true, x_ours, basis, sigma) -> None:
    C = x_true.shape[0]
    print(
        f"\n{'direction':>9} | {'1-sigma deg':>11} | {'truth deg':>9} | {'ours deg':>8} | "
        f"{'ours - truth':>12} | "
        f"{'median abs rel, truth + 1 sigma':>31}"
    )
    for k in range(3 * C):
        s = what.depth(x_true + (basis[:, k] * sigma[k]).reshape(C, 3))
        t, o = (
            np.degrees(basis[:, k] @ x_true.ravel()),
            np.degrees(basis[:, k] @ np.ravel(x_ours)),
        )
        print(
            f"{k:9d} | {np.degrees(sigma[k]):11.4f} | {t:9.4f} | {o:8.4f} | {o - t:12.4f} "
            "| "
            f"{s['median_abs_rel']:31.4f}"
        )


if __name__ == "__main__":
    main()
