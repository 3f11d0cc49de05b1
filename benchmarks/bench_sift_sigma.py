"""SIFT's first-level blur (sift.sigma) through the whole pipeline, on rendered rigs and on the
real DDAD and PandaSet frames, side by side in one run.

OpenCV's SIFT blurs the (2x upsampled) image to sigma = 1.6 (Lowe's value) before its first
octave; a lower sigma keeps finer structure, and so more keypoints of small scale, which are
located more precisely. Whether they are also repeatable enough to match is what this measures:
per scene and sigma, extract-matches (the default preset, only sift.sigma changed) +
triangulate (the default, which calibrates) + evaluate-pseudo against the ground truth (dense
for the rendered rigs of bench_calibration, LiDAR for the real frames). Ratios are against
sigma 1.6 on the same scene.

    .venv/bin/python benchmarks/bench_sift_sigma.py [--sigmas 1.6 1.4] [--seeds 1 2 3]
        [--scenes rendered ddad pandaset] [--realdata ../shared/realdata]
        [--markdown benchmarks/results/sift_sigma.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

from common import MARKDOWN_HELP, add_realdata_argument, machine, tee_markdown
from scenes import label, make_scene, manifests, scenes
from sfm_pseudo.config import EXTRACT_PRESETS, EvalConfig
from sfm_pseudo.evaluate_pseudo import evaluate_pseudo
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.triangulate import triangulate


def rendered(tmp: Path, seeds: list[int], size=(640, 384)) -> dict[str, Path]:
    """bench_calibration's rendered scenes (street 5), by its row labels."""
    out = {}
    for s in scenes([5], seeds):
        out[label(s)] = make_scene(tmp / label(s).replace(" ", "_").replace(",", ""), s, size)
    return out


def run(manifest: Path, out: Path, sigma: float) -> dict:
    """extract-matches (default preset with sift.sigma) + triangulate + evaluate-pseudo."""
    base = EXTRACT_PRESETS["overlap"]
    cfg = dataclasses.replace(base, sift=dataclasses.replace(base.sift, sigma=sigma))
    t0 = time.perf_counter()
    extract_matches(manifest, out, cfg)
    seconds = time.perf_counter() - t0
    triangulate(manifest, out)
    stats = evaluate_pseudo(manifest, out, EvalConfig(pictures=False))[2]
    return {**stats, "extract_s": seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sigmas", type=float, nargs="+", default=[1.6, 1.4])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument(
        "--scenes",
        nargs="+",
        default=["rendered", "ddad", "pandaset"],
        choices=["rendered", "ddad", "pandaset"],
    )
    add_realdata_argument(ap)
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE", help=MARKDOWN_HELP)
    args = ap.parse_args()
    ref = args.sigmas[0]
    with tee_markdown(args.markdown, "SIFT's first-level blur through the pipeline"):
        print(f"machine: {machine()}; sigma {', '.join(f'{s:g}' for s in args.sigmas)}")
        lines = [
            "| scene | sift.sigma | points | median abs rel | share > 10% | points / "
            f"sigma {ref:g} | error / sigma {ref:g} | extract s |",
            "|---|---|---|---|---|---|---|---|",
        ]
        ratios = {s: [] for s in args.sigmas[1:]}
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            todo = rendered(tmp, args.seeds) if "rendered" in args.scenes else {}
            real = [s for s in args.scenes if s != "rendered"]
            if real and args.realdata.is_dir():
                todo.update({k: v for k, (v, _) in manifests(args.realdata, tmp, real).items()})
            elif real:
                print(f"  real data not found at {args.realdata}: {', '.join(real)} skipped")
            for i, (name, manifest) in enumerate(todo.items()):
                base = None  # the first sigma's: the reference of the ratios
                for sigma in args.sigmas:
                    r = run(manifest, tmp / f"out{i}_{sigma:g}", sigma)
                    base = base or r
                    p = r["points"] / max(base["points"], 1)
                    e = r["median_abs_rel"] / base["median_abs_rel"]
                    if sigma != ref:
                        ratios[sigma].append((name, p, e))
                    print(
                        f"  {name}, sigma {sigma:g}: {r['points']:,} @ {r['median_abs_rel']:.4f}",
                        flush=True,
                    )
                    lines.append(
                        f"| {name} | {sigma:g} | {r['points']:,} | {r['median_abs_rel']:.4f} | "
                        f"{r['frac_abs_rel_gt_0_1']:.3f} | {p:.3f} | {e:.3f} | "
                        f"{r['extract_s']:.1f} |"
                    )
        print("\n" + "\n".join(lines) + "\n")
        for sigma, rows in ratios.items():
            better = [n for n, p, e in rows if p >= 1 and e <= 1]
            worse = [f"{n} ({p:.3f}x points, {e:.3f}x error)" for n, p, e in rows if e > 1.02]
            print(
                f"sigma {sigma:g} against {ref:g}: as many points or more at no higher error on "
                f"{len(better)} of {len(rows)} scenes; error more than 2% higher on "
                f"{len(worse)}{': ' + '; '.join(worse) if worse else ''}"
            )


if __name__ == "__main__":
    main()
