"""extract-matches on the real DDAD sample: time per six-camera sample by stage, -j scaling,
peak memory per worker.

    .venv/bin/python benchmarks/bench_extract.py [--copies 4] [--realdata ../shared/realdata]

The sample (scene_02: 3 frames x 6 cameras at 1936x1216) is matched at full resolution and at
640x384 (working scale 1/3.025). For the -j comparison the scene is listed `--copies` times under
different scene names, so that the scheduler has several scenes to spread.
Targets (issue 3): everything but SIFT under 25% of the total; -j 2 at least 1.7x faster than
-j 1 on 4 or more scenes; peak memory per worker under 1.5 GB at full resolution.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from functools import partial
from pathlib import Path

from common import MARKDOWN_HELP, REPO, tee_markdown
from sfm_pseudo.config import ExtractConfig, MatchConfig, SiftConfig
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.manifest_doc import expand_root
from sfm_pseudo.parallel import run_scenes


def copies(manifest: Path, n: int, folder: Path) -> list[Path]:
    doc = json.loads(manifest.read_text())
    doc["image_root"] = str((manifest.parent / expand_root(doc["image_root"])).resolve())
    out = []
    for k in range(n):
        doc["scene"] = f"scene_02_copy{k}"
        path = folder / f"copy{k}.json"
        path.write_text(json.dumps(doc))
        out.append(path)
    return out


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--copies", type=int, default=4)
    ap.add_argument("--realdata", type=Path, default=None)
    ap.add_argument("--no-scaling", action="store_true", help="only the per-sample table")
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE", help=MARKDOWN_HELP)
    return ap.parse_args()


ROWS = (  # resolution, SIFT scale, keypoint cap, temporal, guided band
    ("1936x1216", 1.0, 0, True, 16.0),
    ("1936x1216", 1.0, 0, False, 16.0),
    ("1936x1216", 1.0, 0, True, 0.0),
    ("1936x1216", 1.0, 8000, True, 16.0),
    ("640x384", 640 / 1936, 0, True, 16.0),
    ("640x384", 640 / 1936, 0, True, 0.0),
)


def main() -> None:
    args = _args()
    with tee_markdown(args.markdown, "extract-matches on the DDAD sample"):
        if args.realdata:
            os.environ["SFM_PSEUDO_REALDATA"] = str(args.realdata.resolve())
        manifest = REPO / "data_manifests" / "ddad_sample" / "scene_02.json"
        print(
            f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
            f"{platform.python_version()}"
        )
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            scenes = copies(manifest, args.copies, tmp)
            per_sample(scenes, tmp)
            if not args.no_scaling:
                scaling(scenes, tmp, args.copies)


def per_sample(scenes: list[Path], tmp: Path) -> None:
    """Seconds per six-camera sample by step, one scene at -j 1, for each row of ROWS."""
    print("\nper six-camera sample (3 samples, -j 1, one scene)")
    print(
        f"{'resolution':>38} | {'total s':>7} | {'SIFT':>6} | {'matching':>8} | "
        f"{'filtering':>9} | {'I/O':>6} | "
        f"{'non-SIFT %':>10} | {'matches':>7} | {'peak MB':>7}"
    )
    for label, scale, cap, temporal, band in ROWS:
        cfg = ExtractConfig(
            sift=SiftConfig(scale=scale, max_features=cap),
            temporal=temporal,
            match=MatchConfig(guided_band=band),
        )
        label = (
            f"{label}{' cap ' + str(cap) if cap else ''}{' +temporal' if temporal else ''}"
            f"{' unguided' if not band else ''}"
        )
        [res] = run_scenes(
            partial(extract_matches, out_dir=tmp / "one", cfg=cfg, overwrite=True),
            scenes[:1],
            jobs=1,
            progress=False,
        )
        st = res.stats
        sec = st["seconds"]
        per = {k: sec[k] / st["frames"] for k in ("total", "sift", "matching", "filtering", "io")}
        non_sift = 100 * (1 - per["sift"] / per["total"])
        print(
            f"{label:>38} | {per['total']:7.2f} | {per['sift']:6.2f} | "
            f"{per['matching']:8.2f} "
            "| "
            f"{per['filtering']:9.3f} | {per['io']:6.2f} | {non_sift:10.1f} | "
            f"{st['matches']:7d} | "
            f"{st['worker_peak_rss_mb']:7.0f}"
        )


def scaling(scenes: list[Path], tmp: Path, n: int) -> None:
    """Wall time and throughput over `n` scenes at full resolution, by jobs and threads."""
    print(f"\nscaling over {n} scenes at full resolution (loky)")
    print(
        f"{'jobs':>4} | {'threads/job':>11} | {'wall s':>7} | {'images/s':>8} | "
        f"{'speed-up':>8} | "
        f"{'peak MB/worker':>14}"
    )
    base = None
    for jobs, threads in ((1, 1), (1, None), (2, None)):
        t0 = time.perf_counter()
        res = run_scenes(
            partial(extract_matches, out_dir=tmp / f"j{jobs}_{threads}", cfg=ExtractConfig()),
            scenes,
            jobs=jobs,
            progress=False,
            threads=threads,
        )
        wall = time.perf_counter() - t0
        assert all(r.status == "done" for r in res), [r.error for r in res]
        base = base or wall
        images = sum(r.stats["images"] for r in res)
        peak = max(r.stats["worker_peak_rss_mb"] for r in res)
        used = threads or max(1, (os.cpu_count() or 1) // jobs)
        print(
            f"{jobs:>4} | {used:>11} | {wall:7.1f} | {images / wall:8.2f} | "
            f"{base / wall:7.2f}x | {peak:14.0f}"
        )


if __name__ == "__main__":
    main()
