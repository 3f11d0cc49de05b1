"""extract-matches on the real DDAD sample: core-seconds per image by stage and by kind of
pair, the descriptor comparisons, the keypoint-budget curve, peak memory, -j scaling.

    .venv/bin/python benchmarks/bench_extract.py [--realdata ../shared/realdata] [--no-scaling]

The sample (scene_02: 3 frames x 6 cameras at 1936x1216). Each row runs in its own process on
one thread (OpenCV, torch, BLAS), so its seconds are core-seconds; the peak RSS is that
process's. Every row is triangulated (the paper preset with the paper's triangulation, the
others with the defaults) and scored against the LiDAR, so that speed is read beside points and
error. Rows: the default (the guided search of sfm_pseudo.guided along each keypoint's band),
match.guided_near=2 (each line's depth segment first, then the band for the survivors), the
paper preset, and keypoint budgets (OpenCV's strongest N per image, as COLMAP caps at 8,192).
Then the search alone on the six temporal pairs of frames 0-1: the kernel before this one
(benchmarks/reference_search.py) against sfm_pseudo.guided, the same neighbours, their time.
Targets (issue 49): matching at most the SIFT time; default at most 0.5x the paper preset;
peak RSS at most 2.5 GB; the same points (>= 0.97x) and error (<= 1.03x).
For the -j comparison the scene is listed `--copies` times under different scene names.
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

import numpy as np

from common import MARKDOWN_HELP, REPO, tee_markdown
from sfm_pseudo.config import (
    EXTRACT_PRESETS,
    TRIANGULATE_PRESETS,
    EvalConfig,
    ExtractConfig,
    MatchConfig,
    SiftConfig,
)
from sfm_pseudo.evaluate_pseudo import evaluate_pseudo
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.manifest_doc import expand_root
from sfm_pseudo.parallel import run_scenes
from sfm_pseudo.triangulate import triangulate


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
    ap.add_argument("--no-scaling", action="store_true", help="only the per-image tables")
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE", help=MARKDOWN_HELP)
    return ap.parse_args()


def _cap(n: int) -> ExtractConfig:
    return ExtractConfig(sift=SiftConfig(max_features=n))


ROWS = (  # label, extract config, triangulate preset
    ("default", ExtractConfig(), "default"),
    ("segment first (guided_near 2)", ExtractConfig(match=MatchConfig(guided_near=2.0)), "default"),
    ("paper preset", EXTRACT_PRESETS["paper"], "paper"),
    ("budget 16384 keypoints", _cap(16384), "default"),
    ("budget 8192 keypoints", _cap(8192), "default"),
    ("budget 4096 keypoints", _cap(4096), "default"),
)


def main() -> None:
    args = _args()
    with tee_markdown(args.markdown, "extract-matches on the DDAD sample"):
        if args.realdata:
            os.environ["SFM_PSEUDO_REALDATA"] = str(args.realdata.resolve())
        manifest = REPO / "data_manifests" / "ddad_sample" / "scene_02.json"
        print(
            f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
            f"{platform.python_version()}; one thread per row (core-seconds)"
        )
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            scenes = copies(manifest, args.copies, tmp)
            per_image(scenes[0], tmp)
            kernels(manifest)
            if not args.no_scaling:
                scaling(scenes, tmp, args.copies)


def _one(task, manifest: Path) -> dict:
    """One scene in its own process on one thread: (stats, wall seconds)."""
    t0 = time.perf_counter()
    [res] = run_scenes(task, [manifest], jobs=1, threads=1, progress=False)
    assert res.status == "done", res.error
    return {**res.stats, "wall": time.perf_counter() - t0}


def _row(label: str, cfg: ExtractConfig, tri: str, manifest: Path, out: Path) -> dict:
    ex = _one(partial(extract_matches, out_dir=out, cfg=cfg, overwrite=True), manifest)
    tr = _one(
        partial(triangulate, out_dir=out, cfg=TRIANGULATE_PRESETS[tri], overwrite=True), manifest
    )
    _, _, rep = evaluate_pseudo(manifest, out, EvalConfig(pictures=False))
    m = rep  # the scene metrics
    return {
        "label": label,
        "extract": ex,
        "tri_s": tr["wall"],
        "rss": max(ex["worker_peak_rss_mb"], tr["worker_peak_rss_mb"]),
        **{k: m[k] for k in ("points", "median_abs_rel", "frac_abs_rel_gt_0_1")},
    }


def per_image(manifest: Path, tmp: Path) -> None:
    """Core-seconds per image by stage for each row of ROWS, then the default by kind of pair."""
    rows = [
        _row(label, cfg, tri, manifest, tmp / f"row{k}") for k, (label, cfg, tri) in enumerate(ROWS)
    ]
    _stages_table(rows)
    _kinds_table(rows[0])
    (tmp / "rows.json").write_text(json.dumps(rows, default=str))


def _stages_table(rows: list[dict]) -> None:
    print("\nper image, one core (18 images); triangulate with the row's preset, scored on LiDAR")
    print(
        f"{'row':>28} | {'kp/img':>6} | {'SIFT':>5} | {'match':>5} | {'match/SIFT':>10} | "
        f"{'extract':>7} | {'+ tri':>5} | {'x paper':>7} | {'peak MB':>7} | {'points':>6} | "
        f"{'med absrel':>10} | {'>10%':>6}"
    )
    paper = next(r for r in rows if r["label"] == "paper preset")
    total = lambda r: r["extract"]["seconds"]["total"] + r["tri_s"]  # noqa: E731
    for r in rows:
        st, n = r["extract"], r["extract"]["images"]
        sec = st["seconds"]
        match = sec["matching"] + sec["filtering"]
        print(
            f"{r['label']:>28} | {st['keypoints'] / n:6.0f} | {sec['sift'] / n:5.2f} | "
            f"{match / n:5.2f} | {match / sec['sift']:9.2f}x | {sec['total'] / n:7.2f} | "
            f"{total(r) / n:5.2f} | {total(r) / total(paper):6.2f}x | {r['rss']:7.0f} | "
            f"{r['points']:6d} | {r['median_abs_rel']:10.4f} | {r['frac_abs_rel_gt_0_1']:6.3f}"
        )


def _kinds_table(row: dict) -> None:
    """The default row's matching by kind of pair: its products, its grouping, the rest."""
    kinds = row["extract"].get("by_kind", {})
    print(f"\n{row['label']}: matching by kind of pair (seconds over the scene, one core)")
    print(
        f"{'kind':>16} | {'pairs':>5} | {'matches':>7} | {'M comparisons/pair':>18} | "
        f"{'seconds':>7} | {'products':>8} | {'grouping':>8} | {'rest':>5} | {'ns/comparison':>13}"
    )
    for kind, k in sorted(kinds.items()):
        rest = k["seconds"] - k["products_s"] - k["grouping_s"]
        print(
            f"{kind:>16} | {k['pairs']:5d} | {k['matches']:7d} | "
            f"{k['comparisons'] / max(k['pairs'], 1) / 1e6:18.1f} | {k['seconds']:7.2f} | "
            f"{k['products_s']:8.2f} | {k['grouping_s']:8.2f} | {rest:5.2f} | "
            f"{k['seconds'] / max(k['comparisons'], 1) * 1e9:13.1f}"
        )
    print(
        "products: the batched descriptor and geometry products and their top-2 (torch); "
        "grouping: windows and spans (numpy); rest: subsets, ratio and mutual tests, the epipolar "
        "distances"
    )


def kernels(manifest: Path) -> None:
    """The earlier search against sfm_pseudo.guided on frames 0-1 of each camera, one thread."""
    import torch
    from reference_search import guided_two_nearest as earlier

    from sfm_pseudo.features import detect
    from sfm_pseudo.geometry import relative_pose
    from sfm_pseudo.guided import Guide, guided_two_nearest
    from sfm_pseudo.images import read_image
    from sfm_pseudo.manifest import load_manifest

    torch.set_num_threads(1)
    m = load_manifest(manifest, check_images=False)
    sift = ExtractConfig().sift
    print("\nthe search alone, one core: each camera's frames 0 and 1 (both directions)")
    print(
        f"{'camera':>10} | {'keypoints':>9} | {'earlier s':>9} | {'now s':>6} | {'ratio':>6} | "
        "nearest differ"
    )
    totals = [0.0, 0.0]
    for name in m.ring:
        cam = m.cameras[name]
        a, b = (
            detect(read_image(fr.images[name], grayscale=True), None, sift) for fr in m.frames[:2]
        )
        T = relative_pose(m.frames[0].world_from_camera(cam), m.frames[1].world_from_camera(cam))
        guide = Guide.from_pose(cam.K, cam.K, T, band=16.0)
        t0 = time.process_time()
        old = earlier(a.descriptors, a.uv, b.descriptors, b.uv, guide.F, 16.0)
        t1 = time.process_time()
        new = guided_two_nearest(a.descriptors, a.uv, b.descriptors, b.uv, guide)
        t2 = time.process_time()
        differ = sum(int(np.sum(o[0][:, 0] != n[0])) for o, n in zip(old, new))
        totals[0] += t1 - t0
        totals[1] += t2 - t1
        print(
            f"{name:>10} | {len(a):9d} | {t1 - t0:9.2f} | {t2 - t1:6.2f} | "
            f"{(t1 - t0) / (t2 - t1):5.2f}x | {differ} of {len(a) + len(b)}"
        )
    print(
        f"{'all':>10} | {'':>9} | {totals[0]:9.2f} | {totals[1]:6.2f} | "
        f"{totals[0] / totals[1]:5.2f}x |"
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
