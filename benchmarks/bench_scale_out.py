"""Pipeline throughput (extract-matches + triangulate) by backend and job count, the fixed
overhead of each backend, and how the time grows with the number of scenes; then an estimate
for the full DDAD and nuScenes training sets.

    .venv/bin/python benchmarks/bench_scale_out.py [--full-res-scenes 2] [--skip-full-res]
        [--realdata DIR] [--markdown benchmarks/results/scale_out.md]
        [--readme docs/cluster.md]

With the shared real data, the DDAD sample too (18 real images: real texture gives SIFT more
keypoints than a rendered street, so its cost per image is the one a dataset estimate needs).
--readme fills the document's generated block with the dataset estimate.

Synthetic six-camera scenes (3 frames at 640x384, 2 frames at 1936x1216), each rendered once
and listed under several scene names, so that every scene is the same work. Targets (issue 7):
time linear in the number of scenes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

from common import MARKDOWN_HELP, REPO, add_realdata_argument, replace_block, tee_markdown
from sfm_pseudo.config import ExtractConfig, TriangulateConfig
from sfm_pseudo.manifest_doc import expand_root
from sfm_pseudo.run import RunOptions, run_stage
from sfm_pseudo.synthetic import make_synthetic

DATASETS = {  # training images, and pixels per image relative to 1936x1216
    "DDAD (train, 1936x1216)": (12_650 * 6, 1.0),
    "nuScenes (trainval keyframes, 1600x900)": (28_130 * 6, 1600 * 900 / (1936 * 1216)),
}


def copies(manifest: Path, n: int, folder: Path, tag: str) -> list[Path]:
    """n copies of the scene under other names (the same work each), image paths resolved."""
    doc = json.loads(manifest.read_text())
    doc["image_root"] = str((manifest.parent / expand_root(doc.get("image_root", "."))).resolve())
    out = []
    for k in range(n):
        doc["scene"] = f"{tag}_{k:02d}"
        out.append(folder / f"{tag}_{k:02d}.json")
        out[-1].write_text(json.dumps(doc))
    return out


def pipeline(scenes: list[Path], out: Path, **kw) -> tuple[float, float, int]:
    """Wall seconds of extract-matches then triangulate (as the CLI runs them: validation, lock,
    report), the scenes' own seconds, images."""
    opts = RunOptions(progress=False, **kw)
    t0 = time.perf_counter()
    res = run_stage("extract-matches", scenes, out, ExtractConfig(), opts).results
    res2 = run_stage("triangulate", scenes, out, TriangulateConfig(), opts).results
    wall = time.perf_counter() - t0
    bad = [r.error for r in res + res2 if r.status != "done"]
    assert not bad, bad
    return wall, sum(r.seconds for r in res + res2), sum(r.stats["images"] for r in res)


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full-res-scenes", type=int, default=2)
    ap.add_argument("--skip-full-res", action="store_true")
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE", help=MARKDOWN_HELP)
    ap.add_argument("--readme", type=Path, default=None, help="fill this document's block")
    add_realdata_argument(ap)
    return ap.parse_args()


def main() -> None:
    args = _args()
    with tee_markdown(args.markdown, "Pipeline throughput by backend"):
        print(
            f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
            f"{platform.python_version()}"
        )
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            small = make_synthetic(tmp / "small", cameras=6, frames=3, size=(640, 384), seed=0)
            tiny = make_synthetic(tmp / "tiny", cameras=2, frames=1, size=(160, 96), seed=0)
            configs = [
                ("loky -j 1", {"jobs": 1}),
                ("loky -j 2", {"jobs": 2}),
                ("dask LocalCluster, 2 workers", {"jobs": 2, "backend": "dask"}),
            ]
            sizes = [("640x384", small, 4)]
            if not args.skip_full_res:
                sizes.append(
                    (
                        "1936x1216",
                        make_synthetic(
                            tmp / "full", cameras=6, frames=2, size=(1936, 1216), seed=0
                        ),
                        args.full_res_scenes,
                    )
                )
            print("\nthroughput, extract-matches + triangulate (defaults)")
            print(
                f"{'size':>9} | {'scenes':>6} | {'backend':<28} | {'wall s':>7} | {'images/s':>8} "
                "| "
                f"{'x -j 1':>6} | "
                f"{'core-s/image':>12}"
            )
            per_image = {}
            for label, manifest, n in sizes:
                scenes = copies(manifest, n, tmp, f"t{label}")
                base = None
                for name, kw in configs:
                    wall, _, images = pipeline(
                        scenes, tmp / f"out_{label}_{name.split()[0]}{kw['jobs']}", **kw
                    )
                    base = base or wall
                    core_s = wall * (os.cpu_count() or 1) / images  # every core was in use
                    per_image.setdefault(label, core_s)
                    per_image[label] = min(per_image[label], core_s)
                    print(
                        f"{label:>9} | {n:6d} | {name:<28} | {wall:7.1f} | {images / wall:8.2f} | "
                        f"{base / wall:5.2f}x | "
                        f"{core_s:12.2f}"
                    )
            overheads(tiny, tmp, configs)
            scaling(small, tmp)
            ddad = ddad_cost(tmp, args.realdata)
            text = estimate({**per_image, **({"DDAD sample": ddad} if ddad else {})}, command(args))
            print("\n" + text)
    if args.readme:
        replace_block(args.readme, "benchmarks/bench_scale_out.py", text)


def overheads(tiny: Path, tmp: Path, configs: list) -> None:
    """The fixed cost of a run by backend: one tiny frame, wall minus the scene's own time."""
    print("\nfixed overhead per run: one 2-camera 160x96 frame (wall minus the scene's own time)")
    print(f"{'backend':<28} | {'wall s':>7} | {'scene s':>7} | {'overhead s':>10}")
    for name, kw in configs:
        wall, own, _ = pipeline(
            copies(tiny, 1, tmp, f"o{name.split()[0]}{kw['jobs']}"),
            tmp / f"over_{name.split()[0]}{kw['jobs']}",
            **kw,
        )
        print(f"{name:<28} | {wall:7.2f} | {own:7.2f} | {wall - own:10.2f}")


def scaling(small: Path, tmp: Path) -> None:
    print("\nscaling with the number of scenes (640x384, loky -j 2)")
    print(f"{'scenes':>6} | {'wall s':>7} | {'s/scene':>7} | {'vs 1 scene':>10}")
    first = None
    for n in (1, 4, 16):
        wall, _, _ = pipeline(copies(small, n, tmp, f"s{n}"), tmp / f"scale{n}", jobs=2)
        first = first or wall
        print(f"{n:6d} | {wall:7.1f} | {wall / n:7.2f} | {wall / n / first:9.2f}x")


def ddad_cost(tmp: Path, realdata: Path) -> float | None:
    """Core-seconds per image of extract-matches + triangulate on the DDAD sample, listed once
    per core under other names (loky -j cores, one thread each: every core in use), or None
    without the shared data."""
    if not (realdata / "ddad_dgp_testscene").is_dir():
        print(f"\n(no DDAD sample under {realdata}: the estimate is from rendered images only)")
        return None
    os.environ["SFM_PSEUDO_REALDATA"] = str(realdata.resolve())
    manifest = REPO / "data_manifests" / "ddad_sample" / "scene_02.json"
    cores = os.cpu_count() or 1
    scenes = copies(manifest, cores, tmp, "ddad")
    wall, _, images = pipeline(scenes, tmp / "ddad", jobs=cores)
    core_s = wall * cores / images
    print(
        f"\nDDAD sample x {cores}, extract-matches + triangulate (defaults, loky -j {cores}): "
        f"{wall:.1f} s"
    )
    print(f"{images} images, {core_s:.2f} core-s/image")
    return core_s


def command(args) -> str:
    """The options that change the block: where the DDAD sample was read, which file."""
    given = f"--realdata {args.realdata} " if args.realdata else ""
    return given + (f"--readme {args.readme}" if args.readme else "")


def estimate(per_image: dict[str, float], given: str = "") -> str:
    """Core-hours of the training sets of DATASETS at each measured cost per image (core-s,
    scaled by pixels from 1936x1216), as the generated block's text."""
    lines = [
        f"`.venv/bin/python benchmarks/bench_scale_out.py {given}` "
        f"(extract-matches + triangulate with the defaults, {os.cpu_count()} cores of "
        f"{platform.processor() or platform.machine()}; core-hours = images x core-s per image):",
        "",
        "| measured on | core-s / image | dataset | images | core-hours | on 64 cores |",
        "|---|---|---|---|---|---|",
    ]
    for source, cost in per_image.items():
        if source == "640x384":
            continue  # a training set is full resolution
        for name, (images, pixels) in DATASETS.items():
            hours = images * cost * pixels / 3600
            shown = {"1936x1216": "a rendered street, 1936x1216"}.get(source, source)
            lines.append(
                f"| {shown} | {cost:.2f} | {name} | {images:,} | {hours:,.0f} | "
                f"{hours / 64:.1f} h |"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
