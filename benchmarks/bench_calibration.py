"""Pseudo depth on rigs whose calibration is off, and on rigs whose calibration is right: the
scene calibration (the default) against the given calibration (--no-calibrate) and the paper's
recipe, on rendered synthetic rigs with known errors (dense ground truth).

    .venv/bin/python benchmarks/bench_calibration.py [--size 640x384] [--streets 5] [--seeds 1 2 3]
                     [--markdown benchmarks/results/calibration.md]

Rigs: the six-camera surround ring, a five-camera partial ring (the ring without its last camera,
not closed), and two-camera stereo rigs with 0.3 m and 0.5 m baselines. 'miscalibrated' rotates
every camera but the first about a random axis ('pitch': about its x axis) by the angle named,
with pixel noise of 2 grey levels and exposure gains of +-20%, drawn from each seed of --seeds.

Per scene and recipe: points, median and p95 abs rel. Per scene: whether calibrate applied a
correction and which part (all of it, or its depth-neutral part when no check sees depth), the
rotation error of each camera after calibration, absolute (against the truth) and gauge-free
(after the best common rotation of the rig), the common error as roll, pitch and yaw of the rig
(a straight drive cannot see its roll about the direction of travel), and the clean scene of
the same rig and frames as the reference. For a known pitch (the stereo rows), also the fit's
candidate correction, applied or not, and what the opt-in
`--set calibration.neutral_tolerance=5` gives. The targets of issue 30 close the output. The
real rigs are benchmarks/bench_calibration_real.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from common import machine, replace_block, write_markdown
from scenes import TOLERANT, label, make_scene, only_matches, rotation_errors, scenes
from sfm_pseudo.calibrate import calibrate
from sfm_pseudo.config import EXTRACT_PRESETS as EXTRACT
from sfm_pseudo.config import TRIANGULATE_PRESETS as TRIANGULATE
from sfm_pseudo.config import CalibrateConfig, EvalConfig
from sfm_pseudo.evaluate_pseudo import evaluate_pseudo
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.triangulate import triangulate


def run_scene(tmp: Path, s: dict, size) -> dict:
    root = (
        tmp
        / f"street{s['street']}"
        / s["scene"].replace(" ", "_").replace(",", "")
        / f"m{s['seed']}"
    )
    manifest = make_scene(root, s, size)
    row = {k: v for k, v in s.items() if k != "miscalib"}
    t0 = time.perf_counter()
    extract_matches(manifest, root / "ours", EXTRACT["overlap"])
    row["extract_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, path, _ = calibrate(manifest, root / "ours")
    row["calibrate_s"] = time.perf_counter() - t0
    doc = json.loads(path.read_text())
    row.update(
        applied=doc["applied"],
        part=doc["summary"]["part"],
        sees_depth=doc["decision"]["sees_depth"],
    )
    triangulate(manifest, root / "ours")
    row["ours"] = evaluate_pseudo(manifest, root / "ours", EvalConfig(pictures=False))[2]
    row.update(rotation_errors(manifest, root / "ours"))
    if s["frames"] > 1 and s["error"]:  # COLMAP's gauge: the first camera, right here, is held
        row["reference_camera"] = load_manifest(manifest, check_images=False).ring[0]
        shutil.copytree(root / "ours", root / "reference", ignore=only_matches)
        triangulate(
            manifest,
            root / "reference",
            calibration=CalibrateConfig(reference_camera=row["reference_camera"]),
        )
        row["reference"] = evaluate_pseudo(
            manifest, root / "reference", EvalConfig(pictures=False)
        )[2]
        row["reference_errors"] = rotation_errors(manifest, root / "reference")
    triangulate(
        manifest,
        root / "ours",
        dataclasses.replace(TRIANGULATE["default"], calibrate=False),
        overwrite=True,
    )
    row["given"] = evaluate_pseudo(manifest, root / "ours", EvalConfig(pictures=False))[2]
    if s["error"] and s["error"][1] is not None:  # a known pitch: what the user's opt-in gives
        shutil.copytree(root / "ours", root / "tolerant", ignore=only_matches)
        triangulate(
            manifest, root / "tolerant", calibration=CalibrateConfig(neutral_tolerance=TOLERANT)
        )
        row["tolerant"] = evaluate_pseudo(manifest, root / "tolerant", EvalConfig(pictures=False))[
            2
        ]
    # unguided: triangulate re-gates at paper_gamma
    extract_matches(manifest, root / "paper", EXTRACT["paper"])
    triangulate(
        manifest, root / "paper", dataclasses.replace(TRIANGULATE["paper"], gamma=s["paper_gamma"])
    )
    row["paper"] = evaluate_pseudo(manifest, root / "paper", EvalConfig(pictures=False))[2]
    return row


def tables(rows: list[dict]) -> str:
    clean = {(r["street"], r["rig"], r["frames"]): r for r in rows if r["error"] is None}
    lines = [
        "| scene | recipe | points | median abs rel | p95 abs rel | points / clean | error / clean "
        "|",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ref = clean[(r["street"], r["rig"], r["frames"])]["ours"]
        for name, key in (
            ("default", "ours"),
            ("--no-calibrate", "given"),
            (f"--set calibration.neutral_tolerance={TOLERANT:g}", "tolerant"),
            (f"--set calibration.reference_camera={r.get('reference_camera')}", "reference"),
            (f"paper, gamma {r['paper_gamma']:g}", "paper"),
        ):
            if key not in r:
                continue
            s = r[key]
            med, p95 = s.get("median_abs_rel", np.nan), s.get("p95_abs_rel", np.nan)
            lines.append(
                f"| {label(r)} | {name} | {s['points']} | {med:.4f} | {p95:.4f} "
                f"| {s['points'] / ref['points']:.2f} | {med / ref['median_abs_rel']:.2f} |"
            )
    lines += [
        "",
        "| scene | applied | part | check sees depth | rotation error deg, absolute (max, mean) | "
        "gauge-free (max, mean) | the common error: roll, pitch, yaw deg | calibrate s / "
        "extract-matches s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        a, f = np.array(r["abs_err_deg"]), np.array(r["free_err_deg"])
        common = ", ".join(f"{v:+.3f}" for v in r.get("common_err_deg", [np.nan] * 3))
        lines.append(
            f"| {label(r)} | {r['applied']} | {r['part'] or '-'} | {r['sees_depth']} | "
            f"{a.max():.3f}, "
            f"{a.mean():.3f} | {f.max():.3f}, {f.mean():.3f} | {common} | "
            f"{r['calibrate_s']:.2f} / {r['extract_s']:.1f} |"
        )
        if "reference_errors" in r:
            e = r["reference_errors"]
            a, f = np.array(e["abs_err_deg"]), np.array(e["free_err_deg"])
            common = ", ".join(f"{v:+.3f}" for v in e["common_err_deg"])
            lines.append(
                f"| {label(r)}, reference {r['reference_camera']} | | | | {a.max():.3f}, "
                f"{a.mean():.3f} | {f.max():.3f}, {f.mean():.3f} | {common} | |"
            )
    return "\n".join(lines)


def _ratio(r: dict, a: str, b: str, key: str = "median_abs_rel") -> float:
    return r[a].get(key, np.nan) / max(r[b].get(key, np.nan), 1e-12)


def _line(out: list, what: str, sel: list[dict], ok, worst) -> None:
    """A target's line: how many of the draws `sel` meet it (ok), and the worst value."""
    if sel:
        out.append(
            f"- {what}: {sum(map(ok, sel))} of {len(sel)} draws; worst {max(map(worst, sel)):.3f}"
        )


def targets(rows: list[dict]) -> str:
    """Issue 30's targets, draw by draw: how many draws meet each, and the worst ratio."""
    out = ["Targets (issue 30):"]
    _one_frame_targets(rows, out)
    _stereo_targets([r for r in rows if r["error"] and r["error"][1] is not None], out)
    _four_frame_targets(rows, out)
    return "\n".join(out)


def _one_frame_targets(rows: list[dict], out: list) -> None:
    one_clean = [r for r in rows if r["frames"] == 1 and r["error"] is None]
    _line(
        out,
        "one frame, true calibration: error <= 1.02x and points >= 0.98x of --no-calibrate",
        one_clean,
        lambda r: (
            _ratio(r, "ours", "given") <= 1.02 and _ratio(r, "ours", "given", "points") >= 0.98
        ),
        lambda r: _ratio(r, "ours", "given"),
    )
    mis1 = [r for r in rows if r["frames"] == 1 and r["error"] and r["error"][1] is None]
    _line(
        out,
        "one frame, miscalibrated: error never above --no-calibrate",
        mis1,
        lambda r: _ratio(r, "ours", "given") <= 1.0,
        lambda r: _ratio(r, "ours", "given"),
    )
    if mis1:
        out.append(
            "- one frame, miscalibrated: mean error ratio "
            f"{np.mean([_ratio(r, 'ours', 'given') for r in mis1]):.3f}"
            " (target <= 0.7)"
        )


def _stereo_targets(pitch: list[dict], out: list) -> None:
    _line(
        out,
        "stereo, 0.2 deg pitch: recovered to 0.03 deg (gauge-free, max)",
        pitch,
        lambda r: max(r["free_err_deg"]) <= 0.03,
        lambda r: max(r["free_err_deg"]),
    )
    if all("tolerant" in r for r in pitch):
        out.append(
            "- stereo, 0.2 deg pitch, with --set "
            f"calibration.neutral_tolerance={TOLERANT:g}: error "
            + ", ".join(f"{_ratio(r, 'tolerant', 'given'):.2f}x" for r in pitch)
            + " of --no-calibrate's, points "
            + ", ".join(f"{_ratio(r, 'tolerant', 'given', 'points'):.2f}x" for r in pitch)
        )
    if all("candidate_free_err_deg" in r for r in pitch):
        _line(
            out,
            "stereo, 0.2 deg pitch: the fit's candidate (calibration.json's rotvec, applied or "
            "refused) recovers it to 0.03 deg (gauge-free, max)",
            pitch,
            lambda r: max(r["candidate_free_err_deg"]) <= 0.03,
            lambda r: max(r["candidate_free_err_deg"]),
        )


def _four_frame_targets(rows: list[dict], out: list) -> None:
    clean = {(r["street"], r["rig"], r["frames"]): r for r in rows if r["error"] is None}
    mis4 = [r for r in rows if r["frames"] == 4 and r["error"]]
    base = lambda r: clean[(r["street"], r["rig"], 4)]["ours"]  # noqa: E731
    _line(
        out,
        "four frames, 0.3 deg: >= 90% of the clean scene's points at <= 1.5x its error",
        mis4,
        lambda r: (
            r["ours"]["points"] >= 0.9 * base(r)["points"]
            and r["ours"]["median_abs_rel"] <= 1.5 * base(r)["median_abs_rel"]
        ),
        lambda r: r["ours"]["median_abs_rel"] / base(r)["median_abs_rel"],
    )
    _line(
        out,
        "four frames, 0.3 deg: absolute rotation error <= 0.03 deg per camera",
        mis4,
        lambda r: max(r["abs_err_deg"]) <= 0.03,
        lambda r: max(r["abs_err_deg"]),
    )
    _line(
        out,
        "four frames, 0.3 deg: the same, the common roll about the direction of travel taken out",
        [r for r in mis4 if "abs_err_but_roll_deg" in r],
        lambda r: max(r["abs_err_but_roll_deg"]) <= 0.03,
        lambda r: max(r["abs_err_but_roll_deg"]),
    )
    if mis4 and all("common_err_deg" in r for r in mis4):
        # A straight drive's temporal pairs see no turn about the direction of travel; only the
        # ring's baselines do, weakly, and such a turn of the whole rig barely moves depth.
        roll = np.array([abs(r["common_err_deg"][0]) for r in mis4])
        rest = np.array([np.hypot(*r["common_err_deg"][1:]) for r in mis4])
        out.append(
            "- four frames, 0.3 deg: the common error, a turn of the whole rig: about the "
            f"direction of travel (roll) {roll.mean():.3f} deg on average (worst "
            f"{roll.max():.3f}), about the other two axes {rest.mean():.3f} (worst "
            f"{rest.max():.3f})"
        )
    _reference_targets([r for r in mis4 if "reference_errors" in r], out)


def _reference_targets(held: list[dict], out: list) -> None:
    _line(
        out,
        "four frames, 0.3 deg, with --set calibration.reference_camera=<the first camera> "
        "(held at its calibration, as COLMAP holds its reference sensor; the miscalibration "
        "leaves it right): absolute rotation error <= 0.03 deg per camera",
        held,
        lambda r: max(r["reference_errors"]["abs_err_deg"]) <= 0.03,
        lambda r: max(r["reference_errors"]["abs_err_deg"]),
    )
    if held:
        out.append(
            "- four frames, 0.3 deg, with the reference camera: error "
            + ", ".join(f"{_ratio(r, 'reference', 'ours'):.3f}x" for r in held)
            + " the default's, points "
            + ", ".join(f"{_ratio(r, 'reference', 'ours', 'points'):.3f}x" for r in held)
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="640x384")
    ap.add_argument("--streets", type=int, nargs="+", default=[5], help="street (world) seeds")
    ap.add_argument(
        "--seeds", type=int, nargs="+", default=[1], help="miscalibration draws of each kind"
    )
    ap.add_argument("--out", type=Path, default=None, help="JSON of the rows")
    ap.add_argument("--markdown", type=Path, default=None, help="also write the tables here")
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
    size = tuple(int(v) for v in args.size.split("x"))
    print(
        f"machine: {machine()}; {size[0]}x{size[1]}, dense GT; streets {args.streets}, seeds "
        f"{args.seeds}"
    )
    rows = json.loads(args.from_json.read_text()) if args.from_json else []
    with tempfile.TemporaryDirectory() as tmp:
        for s in [] if args.from_json else scenes(args.streets, args.seeds):
            rows.append(run_scene(Path(tmp), s, size))
            print(
                f"  {label(rows[-1])}: {rows[-1]['ours']['points']} points at "
                f"{rows[-1]['ours']['median_abs_rel']:.4f} (--no-calibrate "
                f"{rows[-1]['given']['points']} at "
                f"{rows[-1]['given']['median_abs_rel']:.4f})",
                flush=True,
            )
            if args.out:
                args.out.write_text(json.dumps(rows, indent=1))
    text = tables(rows) + "\n\n" + targets(rows)
    print(text)
    if args.markdown:
        write_markdown(args.markdown, "Scene calibration on synthetic rigs with known errors", text)
    if args.readme:
        replace_block(args.readme, "benchmarks/bench_calibration.py", summary(rows, args))


def _cell(stats: list[dict]) -> str:
    points = int(np.median([s["points"] for s in stats]))
    if not points:
        return "no points"
    return f"{points:,} @ {np.median([s.get('median_abs_rel', np.nan) for s in stats]):.4f}"


def summary(rows: list[dict], args) -> str:
    """One row per scene kind: the median over its draws of default / --no-calibrate / paper."""
    kinds: dict[str, list[dict]] = {}
    for r in rows:
        kinds.setdefault(r["scene"], []).append(r)
    seeds = sorted({r["seed"] for r in rows})
    lines = [
        f"`.venv/bin/python benchmarks/bench_calibration.py --seeds {' '.join(map(str, seeds))} "
        f"--readme docs/pipeline.md` (rendered {args.size} rigs, dense ground truth; points at "
        "median abs rel, the median over the draws):",
        "",
        "| synthetic scene | draws | default | --no-calibrate | paper recipe | applied | "
        f"`--set calibration.neutral_tolerance={TOLERANT:g}` |",
        "|---|---|---|---|---|---|---|",
    ]
    for scene, rs in kinds.items():
        cell = {k: _cell([r[k] for r in rs]) for k in ("ours", "given", "paper")}
        applied = ", ".join(sorted({(r["part"] or "refused") for r in rs}))
        tolerant = _cell([r["tolerant"] for r in rs]) if all("tolerant" in r for r in rs) else ""
        lines.append(
            f"| {scene} | {len(rs)} | {cell['ours']} | {cell['given']} | {cell['paper']} | "
            f"{applied} | {tolerant} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
