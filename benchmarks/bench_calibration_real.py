"""Scene calibration on real rigs, scored against LiDAR: the default (calibrate under the
no-harm rule), the given calibration (--no-calibrate) and the paper recipe, side by side.

    .venv/bin/python benchmarks/bench_calibration_real.py [--realdata ../shared/realdata]
                     [--scenes ddad ddad-frames pandaset]
                     [--markdown benchmarks/results/calibration_real.md]

Scenes: the DDAD sample's scene_02 (6 cameras, 3 frames, a moving car), each of its frames
alone (`ddad-frames`: one frame of a real rig, where no check sees depth) and PandaSet
sequence 002 frames 00-09 (6 cameras, a car standing still; converted with `convert
pandaset`, which needs pandas). Per scene and recipe: points, median and p95 abs rel against
LiDAR; and what calibrate decided (applied, which part, whether a check saw depth), how much
of the fitted correction is one rotation of the whole rig, and calibrate's share of
extract-matches' time. Where no check sees depth, also the opt-in that bench_calibration's
stereo rows use (`--set calibration.neutral_tolerance=5`): what the no-harm rule refuses, on
real rigs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import tempfile
import time
from pathlib import Path

from common import add_realdata_argument, machine, replace_block, write_markdown
from scenes import TOLERANT, manifests, only_matches
from sfm_pseudo.cache import calibration_path
from sfm_pseudo.calibrate import calibrate
from sfm_pseudo.config import EXTRACT_PRESETS as EXTRACT
from sfm_pseudo.config import TRIANGULATE_PRESETS as TRIANGULATE
from sfm_pseudo.config import CalibrateConfig, EvalConfig
from sfm_pseudo.evaluate_pseudo import evaluate_pseudo
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.triangulate import triangulate

# bench_calibration's opt-in for a stereo pitch, here wherever no check sees depth
TOLERANT_RECIPE = f"--set calibration.neutral_tolerance={TOLERANT:g}"


def run_scene(name: str, manifest: Path, paper_gamma: float, tmp: Path) -> dict:
    folder = tmp / name.replace(" ", "_").replace("(", "").replace(")", "")
    ours, paper = folder / "ours", folder / "paper"
    t0 = time.perf_counter()
    extract_matches(manifest, ours, EXTRACT["overlap"])
    extract_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    calibrate(manifest, ours, overwrite=True)
    calibrate_s = time.perf_counter() - t0
    doc = json.loads(
        calibration_path(ours, load_manifest(manifest, check_images=False).scene).read_text()
    )
    rows = {}
    triangulate(manifest, ours, overwrite=True)
    rows["default"] = evaluate_pseudo(manifest, ours, EvalConfig(pictures=False))[2]
    triangulate(
        manifest, ours, dataclasses.replace(TRIANGULATE["default"], calibrate=False), overwrite=True
    )
    rows["--no-calibrate"] = evaluate_pseudo(manifest, ours, EvalConfig(pictures=False))[2]
    if not doc["decision"]["sees_depth"]:
        tolerant = folder / "tolerant"
        shutil.copytree(ours, tolerant, ignore=only_matches)
        triangulate(manifest, tolerant, calibration=CalibrateConfig(neutral_tolerance=TOLERANT))
        rows[TOLERANT_RECIPE] = evaluate_pseudo(manifest, tolerant, EvalConfig(pictures=False))[2]
    extract_matches(manifest, paper, EXTRACT["paper"])
    triangulate(manifest, paper, dataclasses.replace(TRIANGULATE["paper"], gamma=paper_gamma))
    rows[f"paper, gamma {paper_gamma:g}"] = evaluate_pseudo(
        manifest, paper, EvalConfig(pictures=False)
    )[2]
    fitted = [c["fitted_rotvec"] for c in doc["cameras"].values()]
    return {
        "scene": name,
        "rows": rows,
        "extract_s": extract_s,
        "calibrate_s": calibrate_s,
        "applied": doc["applied"],
        "part": doc["summary"]["part"],
        "sees_depth": doc["decision"]["sees_depth"],
        "explained": doc["explained"],
        "fitted_max_deg": max(sum(v * v for v in r) ** 0.5 for r in fitted) * 57.2958,
        "warnings": doc["warnings"],
        "pairs": doc["pairs"],
    }


def table(results: list[dict]) -> str:
    lines = ["| scene | recipe | points | median abs rel | p95 abs rel |", "|---|---|---|---|---|"]
    for r in results:
        for recipe, s in r["rows"].items():
            lines.append(
                f"| {r['scene']} | {recipe} | {s['points']} | {s['median_abs_rel']:.4f} | "
                f"{s['p95_abs_rel']:.4f} |"
            )
    lines += [
        "",
        "| scene | applied | part | check sees depth | fitted max deg | common rotation deg | "
        "common share | calibrate / extract-matches |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        e = r["explained"]
        lines.append(
            f"| {r['scene']} | {r['applied']} | {r['part'] or '-'} | {r['sees_depth']} | "
            f"{r['fitted_max_deg']:.2f} | {e['common_deg']:.2f} | {e['share']:.0%} | "
            f"{r['calibrate_s']:.1f} s / {r['extract_s']:.1f} s = "
            f"{r['calibrate_s'] / r['extract_s']:.0%} |"
        )
    lines += [
        "",
        "Which model explains each scene (held-out residual spread, px; fewest parameters within "
        "5% of "
        "the best wins):",
        "",
        "| scene | measured on | model | parameters | held-out spread px | fitted |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        e = r["explained"]
        for name, mod in e.get("models", {}).items():
            fitted = (
                f"{mod['degrees']:.2f} deg"
                if "degrees" in mod
                else ", ".join(f"{v:+.1f}" for v in mod["dt_ms"]) + " ms"
                if "dt_ms" in mod
                else ", ".join(f"{v:+.3f}" for v in mod["dt_frames"]) + " frames"
                if "dt_frames" in mod
                else ""
            )
            mark = " (verdict)" if name == e.get("verdict") else ""
            spread = mod["held_out_spread_px"]
            lines.append(
                f"| {r['scene']} | {e.get('measured_on')} | {name}{mark} | {mod['parameters']} | "
                f"{'-' if spread is None else f'{spread:.3f}'} | {fitted} |"
            )
        if "trigger offsets" in e and isinstance(e["trigger offsets"], str):
            lines.append(f"| {r['scene']} | | trigger offsets | | | {e['trigger offsets']} |")
    for r in results:
        lines += ["", f"{r['scene']}, calibrate's warnings:"] + [f"- {w}" for w in r["warnings"]]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_realdata_argument(ap)
    ap.add_argument(
        "--scenes",
        nargs="+",
        default=["ddad", "ddad-frames", "pandaset"],
        choices=["ddad", "ddad-frames", "pandaset"],
    )
    ap.add_argument("--markdown", type=Path, default=None, help="also write the tables here")
    ap.add_argument("--out", type=Path, default=None, help="JSON of the results")
    ap.add_argument(
        "--readme", type=Path, default=None, help="fill this document's generated summary block"
    )
    ap.add_argument(
        "--from-json",
        type=Path,
        default=None,
        help="print (and write) the tables of an earlier --out",
    )
    args = ap.parse_args()
    print(f"machine: {machine()}")
    if args.from_json:
        results = json.loads(args.from_json.read_text())
    else:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            results = [
                run_scene(name, path, gamma, tmp)
                for name, (path, gamma) in manifests(args.realdata, tmp, args.scenes).items()
            ]
    text = table(results)
    print(text)
    if args.out:
        args.out.write_text(json.dumps(results, indent=2, default=float))
    if args.markdown:
        write_markdown(args.markdown, "Scene calibration on real rigs (LiDAR ground truth)", text)
    if args.readme:
        replace_block(args.readme, "benchmarks/bench_calibration_real.py", summary(results, args))


def summary(results: list[dict], args) -> str:
    lines = [
        "`.venv/bin/python benchmarks/bench_calibration_real.py --readme docs/pipeline.md` "
        "(LiDAR ground truth; points at median abs rel):",
        "",
        "| real scene | default | --no-calibrate | paper recipe | calibration | one rig rotation "
        "in the fit | "
        f"explained by (held-out spread, px) | no check sees depth: `{TOLERANT_RECIPE}` |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        rows = r["rows"]
        paper = next(v for k, v in rows.items() if k.startswith("paper"))
        cells = [
            f"{s['points']:,} @ {s['median_abs_rel']:.4f}"
            for s in (rows["default"], rows["--no-calibrate"], paper)
        ]
        opt_in = rows.get(TOLERANT_RECIPE)
        tolerant = (
            "-"
            if opt_in is None
            else f"{opt_in['points']:,} @ {opt_in['median_abs_rel']:.4f} "
            f"({opt_in['median_abs_rel'] / rows['--no-calibrate']['median_abs_rel']:.2f}x)"
        )
        e = r["explained"]
        what = (
            ("applied" if r["part"] == "all" else f"{r['part']} part applied")
            if r["applied"]
            else "refused"
        )
        models = e.get("models", {})
        verdict = (
            ", ".join(
                f"{'**' + n + '**' if n == e.get('verdict') else n} {m['held_out_spread_px']:.2f}"
                for n, m in models.items()
                if m["held_out_spread_px"] is not None
            )
            or "-"
        )
        common = f"{e['share']:.0%} ({e['common_deg']:.2f} deg)"
        lines.append(
            f"| {r['scene']} | {' | '.join(cells)} | {what} | {common} | {verdict} (on "
            f"{e.get('measured_on')}) | {tolerant} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
