"""`sfm-pseudo demo`: a synthetic surround scene end to end, with a report."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import write_json
from .gt import true_correspondences
from .manifest import load_manifest
from .synthetic import make_synthetic


def run_demo(out: str | Path) -> dict:
    """Render a six-camera scene into out/scene, run the available stages, write out/demo_report.json.

    Returns the report. Stages that do not exist yet are listed as pending.
    """
    out = Path(out)
    manifest = load_manifest(make_synthetic(out / "scene", cameras=6, frames=3))
    frame = manifest.frames[0]
    pairs = []
    for src, dst in manifest.pairs():
        a, b = manifest.cameras[src], manifest.cameras[dst]
        _, _, vis = true_correspondences(a.K, b.K, manifest.cam_from_cam(frame, src=src, dst=dst),
                                         np.load(frame.depth[src]), np.load(frame.depth[dst]))
        pairs.append({"pair": f"{src}-{dst}", "overlap_fraction_of_src": round(float(vis.mean()), 4)})
    report = {
        "manifest": str(manifest.file),
        "summary": {"scene": manifest.scene, "cameras": len(manifest.cameras), "frames": len(manifest.frames),
                    "pairs": pairs, "pending_stages": ["extract-matches", "triangulate", "evaluate-pseudo"]},
    }
    write_json(out / "demo_report.json", report)
    return report
