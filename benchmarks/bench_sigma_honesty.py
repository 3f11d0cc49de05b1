"""How honest the pseudo points' depth sigma is, by what sees a point, on rendered and real rigs;
and what the motion stereo bound (`motion_max_rel_sigma`) means on each.

    .venv/bin/python benchmarks/bench_sigma_honesty.py [--realdata ../shared/realdata]
                     [--seeds 1 2 3] [--markdown benchmarks/results/sigma_honesty.md]

Scenes: bench_colmap_rig's (street 5, 4 frames, the clean rig and the rig turned by 0.3 deg per
camera, one draw a seed), the DDAD sample's scene_02 and PandaSet 002 frames 00-09 (when the
real data is there). Each goes through the defaults (extract-matches, triangulate) and is scored
by evaluate-pseudo. Per kind of point (the rig: two cameras at one time; motion stereo: one
camera over frames; across time: two cameras, never at one time): the points that the ground
truth scores, median abs rel and error_over_sigma (the median of abs rel / (sigma / depth):
0.674 where sigma is the error's standard deviation). A motion point at the bound has a median
error of about bound x its kind's error_over_sigma; the last columns give that error against the
rig's, and the bound at which it would equal the rig's median error.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from common import MARKDOWN_HELP, add_realdata_argument, write_markdown
from scenes import manifests, miscalibrated_ring
from sfm_pseudo.config import EvalConfig, TriangulateConfig
from sfm_pseudo.evaluate_pseudo import MOTION, RIG, evaluate_pseudo
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.triangulate import triangulate

BOUND = TriangulateConfig().motion_max_rel_sigma


def scenes(args, tmp: Path) -> dict[str, Path]:
    """name -> manifest: bench_colmap_rig's clean ring and its miscalibrated draws, then the
    real rigs of bench_calibration_real that are present."""
    from sfm_pseudo.synthetic import SURROUND, make_synthetic

    out = {
        "rendered, clean rig, 4 frames": make_synthetic(
            tmp / "clean", frames=4, seed=args.street, rig=SURROUND
        )
    }
    for seed in args.seeds:
        out[f"rendered, 0.3 deg, 4 frames, seed {seed}"] = miscalibrated_ring(
            tmp / f"m{seed}", seed=seed, street=args.street
        )
    present = []
    for name, folder in (("ddad", "ddad_dgp_testscene"), ("pandaset", "pandaset_002_head")):
        if (args.realdata / folder).is_dir():
            present.append(name)
        else:
            print(f"{name} skipped: no {args.realdata / folder}")
    out.update({name: path for name, (path, _) in manifests(args.realdata, tmp, present).items()})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_realdata_argument(ap)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--street", type=int, default=5, help="world seed (bench_calibration's 5)")
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE", help=MARKDOWN_HELP)
    args = ap.parse_args()
    lines = [
        "| scene | kind | scored points | median abs rel | error_over_sigma | a motion point at "
        f"the bound ({BOUND:g}): median error, / the rig's | the bound where it is the rig's |",
        "|---|---|---|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, manifest in scenes(args, tmp).items():
            out = tmp / "out" / name.replace(" ", "_").replace(",", "").replace("(", "")
            extract_matches(manifest, out)
            triangulate(manifest, out)
            _, path, _ = evaluate_pseudo(manifest, out, EvalConfig(pictures=False))
            rows = json.loads(path.read_text())["kinds"]
            rig_error = rows.get(RIG, {}).get("median_abs_rel")
            for kind, r in rows.items():
                if "error_over_sigma" not in r:  # nothing of this kind scored
                    continue
                at_bound = BOUND * r["error_over_sigma"]
                extra = (
                    f"{at_bound:.4f}, {at_bound / rig_error:.2f}x | "
                    f"{rig_error / r['error_over_sigma']:.4f}"
                    if kind == MOTION and rig_error
                    else " | "
                )
                line = (
                    f"| {name} | {kind} | {r['scored']:,} | {r['median_abs_rel']:.4f} | "
                    f"{r['error_over_sigma']:.3f} | {extra} |"
                )
                lines.append(line)
                print(line, flush=True)
    body = (
        "error_over_sigma: the median of abs rel / (sigma / depth), 0.674 where sigma "
        "(computed from pixel_sigma, 0.5 px) is the error's standard deviation. The kinds are "
        "pseudo_eval.json's `kinds`: the rig's points (its pairs' and multi-view tracks'), "
        "motion stereo, across time.\n\n" + "\n".join(lines) + "\n"
    )
    print()
    if args.markdown:
        write_markdown(args.markdown, "How honest the pseudo depths' sigma is", body)
        print(f"wrote {args.markdown}")


if __name__ == "__main__":
    main()
