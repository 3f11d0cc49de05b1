"""One rig, one calibration (issue 52): scenes that cannot check their own calibration,
triangulated with the rig's calibration from the same rig's moving scenes, scored against LiDAR.

    .venv/bin/python benchmarks/bench_rig_calibration.py [--realdata ../shared/realdata]
                     [--scenes ddad pandaset] [--markdown benchmarks/results/rig_calibration.md]
                     [--readme docs/pipeline.md]

DDAD: the sample's scene_02 (3 frames, a moving car) calibrates the rig (`calibrate --rig`); each
of its frames alone (no check sees depth there, so the no-harm rule keeps the given
calibration) is triangulated with the given calibration (the default) and with the rig's
(`triangulate --calibration`). The three frames alone pooled into one rig are a row too: one
frame each, still no check that sees depth. PandaSet 002: frames 30-38 (`pandaset_002_moving`,
the car drives off) calibrate the rig; frames 00-09 (`pandaset_002_head`, the car stands) use it.
Per row: points, the median abs rel against LiDAR and the share of scored points off by more than
10%; per rig, what the pooled fit decided.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path

from common import REPO, real_rig_parser, replace_block, use_realdata, write_markdown
from scenes import single_frames
from sfm_pseudo.calibration.rig import calibrate_rig
from sfm_pseudo.config import EvalConfig, TriangulateConfig
from sfm_pseudo.evaluate_pseudo import evaluate_pseudo
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.triangulate import triangulate


def score(manifest: Path, out: Path, cfg: TriangulateConfig) -> dict:
    """triangulate + evaluate-pseudo: points, median abs rel, share off by more than 10%, and
    which calibration triangulate used."""
    stats = triangulate(manifest, out, cfg, overwrite=True)[2]
    metrics = evaluate_pseudo(manifest, out, EvalConfig(pictures=False))[2]
    scene = load_manifest(manifest, check_images=False).scene
    report = json.loads((out / scene / "pseudo_eval.json").read_text())
    used = stats.get("calibration", {}).get("used", {})
    return {
        "points": metrics["points"],
        "median_abs_rel": metrics["median_abs_rel"],
        "over_10": (report.get("outliers") or {}).get("overall", {}).get("share"),
        "used": used.get(
            "source", "scene" if stats.get("calibration", {}).get("applied") else "given"
        ),
    }


def rig_rows(name: str, calibrating: list[Path], using: dict[str, Path], out: Path) -> dict:
    """Calibrate the rig from `calibrating`, then score each scene of `using` with the given
    calibration (the default) and with the rig's."""
    for m in [*calibrating, *using.values()]:
        extract_matches(m, out)
    status, path, summary = calibrate_rig(calibrating, out, name=name, overwrite=True)
    doc = json.loads(path.read_text())
    rows = {}
    for label, m in using.items():
        rows[f"{label}, default"] = score(m, out, TriangulateConfig())
        with_rig = dataclasses.replace(TriangulateConfig(), rig_calibration=str(path))
        rows[f"{label}, --calibration {path.name}"] = score(m, out, with_rig)
    return {
        "rig": name,
        "calibrated_on": [load_manifest(m, check_images=False).scene for m in calibrating],
        "summary": summary,
        "sees_depth": doc["decision"]["sees_depth"],
        "corrections_deg": {n: c["degrees"] for n, c in doc["cameras"].items()},
        "rows": rows,
    }


def ddad(tmp: Path) -> list[dict]:
    scene = REPO / "data_manifests" / "ddad_sample" / "scene_02.json"
    frames = {label.split(" alone")[0]: p for label, (p, _) in single_frames(scene, tmp).items()}
    out = tmp / "ddad"
    moving = rig_rows("ddad_scene_02", [scene], frames, out)
    moving["rows"] = {
        "scene_02, 3 frames, default": score(scene, out, TriangulateConfig()),
        **moving["rows"],
    }
    pooled = rig_rows("ddad_frames", list(frames.values()), {}, out)
    return [moving, pooled]


def pandaset(realdata: Path, tmp: Path) -> list[dict]:
    from sfm_pseudo.adapters.pandaset import convert_pandaset

    (head,) = convert_pandaset(realdata / "pandaset_002_head", tmp / "manifests")
    (moving,) = convert_pandaset(realdata / "pandaset_002_moving", tmp / "manifests")
    out = tmp / "pandaset"
    rig = rig_rows("pandaset_002", [moving], {"frames 00-09 (standing)": head}, out)
    rig["rows"] = {
        "frames 30-38 (moving), default": score(moving, out, TriangulateConfig()),
        **rig["rows"],
    }
    both = rig_rows("pandaset_002_both", [moving, head], {"frames 00-09 (standing)": head}, out)
    return [rig, both]


def table(results: list[dict]) -> str:
    lines = [
        "| rig | scene, calibration | used | points | median abs rel | > 10% off |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        for label, s in r["rows"].items():
            share = "-" if s["over_10"] is None else f"{s['over_10']:.1%}"
            lines.append(
                f"| {r['rig']} | {label} | {s['used']} | {s['points']} | "
                f"{s['median_abs_rel']:.4f} | {share} |"
            )
    lines += [
        "",
        "| rig | calibrated on | applied | check sees depth | corrections, deg |",
        "|---|---|---|---|---|",
    ]
    for r in results:
        corrections = ", ".join(f"{n} {d:.2f}" for n, d in r["corrections_deg"].items())
        lines.append(
            f"| {r['rig']} | {', '.join(r['calibrated_on'])} | {r['summary']['applied']} | "
            f"{r['sees_depth']} | {corrections} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = real_rig_parser(__doc__)
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    ap.add_argument("--readme", type=Path, default=None, help="fill this document's block")
    args = ap.parse_args()
    use_realdata(args)
    results = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        if "ddad" in args.scenes:
            results += ddad(tmp)
        if "pandaset" in args.scenes:
            results += pandaset(args.realdata, tmp)
    text = table(results)
    print(text)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    if args.markdown:
        body = f"Defaults otherwise; the stages run in this process, on every core.\n\n{text}\n"
        write_markdown(args.markdown, "One rig, one calibration: real rigs against LiDAR", body)
    if args.readme:
        given = " ".join(f"--scenes {' '.join(args.scenes)}".split()) + f" --readme {args.readme}"
        command = f"`.venv/bin/python benchmarks/bench_rig_calibration.py {given}`:"
        replace_block(args.readme, "benchmarks/bench_rig_calibration.py", f"{command}\n\n{text}")


if __name__ == "__main__":
    main()
