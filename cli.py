"""`sfm-pseudo` command line: thin wrappers that parse options, call a stage and print.

Exit codes: 0 success, 1 some scenes failed (the others are kept), 2 bad arguments or input.
"""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path

import click

from sfm_pseudo import __version__
from sfm_pseudo.errors import InputError


def _size(ctx, param, value):
    if value is None:
        return None
    try:
        w, h = (int(x) for x in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter("expected WIDTHxHEIGHT, e.g. 640x384") from None
    if w <= 0 or h <= 0:
        raise click.BadParameter("width and height must be positive")
    return w, h


def handles_input_errors(fn):
    """Turn InputError into a one-line message on stderr and exit code 2 (no traceback)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except InputError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)

    return wrapper


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="sfm-pseudo")
def main():
    """Metric sparse pseudo depths for surround camera rigs, and surround depth training.

    The flow (see DESIGN.md): make-synthetic or convert -> extract-matches -> triangulate ->
    evaluate-pseudo -> train -> evaluate. Each scene is one manifest JSON file.
    """


@main.command("make-synthetic")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--cameras", default=6, show_default=True, type=click.IntRange(2, 12),
              help="Rig size: 2 = a left-side pair of the surround rig (golden tests), 6 = DDAD-like "
                   "surround rig, other = evenly spaced ring.")
@click.option("--frames", default=3, show_default=True, type=click.IntRange(1, 10000),
              help="Number of time steps; the rig moves 1 m forward per frame.")
@click.option("--size", default="640x384", show_default=True, callback=_size,
              help="Image size WIDTHxHEIGHT in pixels.")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of the world layout and textures.")
@click.option("--no-masks", is_flag=True, help="Do not write ego-vehicle occlusion masks.")
@handles_input_errors
def make_synthetic_cmd(out, cameras, frames, size, seed, no_masks):
    """Render a synthetic street scene with exact GT depth into OUT (writes OUT/manifest.json)."""
    from sfm_pseudo.synthetic import make_synthetic

    path = make_synthetic(out, cameras=cameras, frames=frames, size=size, seed=seed, masks=not no_masks)
    click.echo(f"wrote {path} ({cameras} cameras x {frames} frames at {size[0]}x{size[1]})")


@main.command()
@click.option("--out", default="sfm_pseudo_demo", show_default=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for the synthetic scene and every output.")
@handles_input_errors
def demo(out):
    """Run the pipeline end to end on a synthetic six-camera scene and print the report."""
    from sfm_pseudo.demo import run_demo

    report = run_demo(out)
    click.echo(json.dumps(report["summary"], indent=2))


# ---------------------------------------------------------------------------------------
# Pipeline stages over many scenes
# ---------------------------------------------------------------------------------------


def _load_all(manifests, strict_paths: bool):
    """Validate every manifest before any work starts: bad input exits 2 with nothing written."""
    from sfm_pseudo.errors import ManifestError
    from sfm_pseudo.manifest import load_manifest

    loaded = [load_manifest(p, check_images=True, strict_paths=strict_paths) for p in manifests]
    seen = {}
    for m in loaded:
        if m.scene in seen:
            raise ManifestError(m.file, "scene", f"scene name '{m.scene}' also used by {seen[m.scene]}")
        seen[m.scene] = m.file
    return loaded


def _run_stage(stage: str, task, manifests, out: Path, jobs, backend) -> None:
    import time

    from sfm_pseudo.parallel import run_scenes, summary_line, write_report

    t0 = time.perf_counter()
    results = run_scenes(task, list(manifests), jobs=jobs, desc=stage, backend=backend)
    seconds = time.perf_counter() - t0
    config = task.keywords["cfg"].to_dict() if hasattr(task, "keywords") else {}
    report = write_report(out / f"{stage.replace('-', '_')}_report.json", stage=stage, config=config,
                          results=results, seconds=seconds)
    click.echo(summary_line(stage, results, seconds, report))
    for r in results:
        if r.status == "failed":
            click.echo(f"  failed {r.manifest}: {r.error.splitlines()[0]}", err=True)
    if any(r.status == "failed" for r in results):
        sys.exit(1)


def _common(fn):
    """Options shared by the per-scene stages."""
    fn = click.option("--strict-paths", is_flag=True,
                      help="Refuse manifests whose paths resolve outside their image_root.")(fn)
    fn = click.option("--overwrite", is_flag=True,
                      help="Redo scenes whose cache exists with the same config and manifest.")(fn)
    fn = click.option("--backend", type=click.Choice(["loky"]), default="loky", show_default=True,
                      help="joblib backend: loky = local worker processes.")(fn)
    fn = click.option("-j", "--jobs", type=click.IntRange(1), default=None,
                      help="Scenes processed in parallel (default: all cores).")(fn)
    fn = click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
                      help="Output folder; each scene writes OUT/<scene>/.")(fn)
    fn = click.argument("manifests", nargs=-1, required=True,
                        type=click.Path(dir_okay=False, path_type=Path))(fn)
    return fn


def _override(cfg, **values):
    """dataclasses.replace with only the options the user gave (None = keep the preset's)."""
    import dataclasses

    given = {k: v for k, v in values.items() if v is not None}
    return dataclasses.replace(cfg, **given) if given else cfg


@main.command("extract-matches")
@_common
@click.option("--preset", type=click.Choice(["overlap", "paper"]), default="overlap", show_default=True,
              help="Starting configuration: 'overlap' = calibrated overlap regions; 'paper' = "
                   "SurroundDepth's left/right thirds. Options below override it.")
@click.option("--features", "backend_features", type=click.Choice(["opencv", "colmap"]), default=None,
              help="SIFT implementation [opencv].")
@click.option("--contrast-threshold", type=float, default=None,
              help="SIFT contrast threshold (OpenCV scale; COLMAP peak threshold = this / 3) [0.01].")
@click.option("--edge-threshold", type=float, default=None, help="SIFT edge threshold [8].")
@click.option("--max-features", type=click.IntRange(0), default=None,
              help="Cap on keypoints per image, 0 = none [8000].")
@click.option("--precise-upscale/--no-precise-upscale", default=None,
              help="OpenCV's exact 2x upsampling for the first octave [on].")
@click.option("--scale", type=click.FloatRange(0, 1, min_open=True), default=None,
              help="Working resolution as a fraction of the image size [1.0].")
@click.option("--region", type=click.Choice(["overlap", "paper", "full"]), default=None,
              help="Where to look for matches: calibrated frustum overlap, the paper's thirds, or "
                   "the whole image [from preset].")
@click.option("--region-fraction", type=click.FloatRange(0, 1, min_open=True), default=None,
              help="Paper rule: width fraction of each image [0.33].")
@click.option("--overlap-depth", nargs=2, type=float, default=None, metavar="NEAR FAR",
              help="Overlap rule: depth range of the projected frustum, metres [2 80].")
@click.option("--ratio", type=click.FloatRange(0, 1, min_open=True), default=None,
              help="Lowe ratio test threshold [0.75].")
@click.option("--gamma", type=click.FloatRange(0, min_open=True), default=None,
              help="Epipolar threshold in pixels at the working resolution, in both images [1.0].")
@click.option("--matcher", type=click.Choice(["auto", "brute", "flann"]), default=None,
              help="Nearest-neighbour search: exact brute force, FLANN, or by size [auto].")
@click.option("--static-calibration", is_flag=True,
              help="Build F from T_rig_from_cam only, ignoring per-frame world poses.")
@handles_input_errors
def extract_matches_cmd(manifests, out, jobs, backend, overwrite, strict_paths, preset, backend_features,
                        contrast_threshold, edge_threshold, max_features, precise_upscale, scale, region,
                        region_fraction, overlap_depth, ratio, gamma, matcher, static_calibration):
    """Region-masked SIFT matches with the calibrated epipolar filter -> OUT/<scene>/matches.h5."""
    import dataclasses
    from functools import partial

    from sfm_pseudo.extract_matches import PRESETS, extract_matches

    base = PRESETS[preset]
    near, far = overlap_depth or (None, None)
    try:
        cfg = dataclasses.replace(
            base,
            sift=_override(base.sift, backend=backend_features, contrast_threshold=contrast_threshold,
                           edge_threshold=edge_threshold, max_features=max_features,
                           precise_upscale=precise_upscale, scale=scale),
            region=_override(base.region, rule=region, fraction=region_fraction, near=near, far=far),
            match=_override(base.match, ratio=ratio, gamma=gamma, matcher=matcher),
            use_world_poses=not static_calibration)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    _load_all(manifests, strict_paths)
    task = partial(extract_matches, out_dir=out, cfg=cfg, overwrite=overwrite)
    _run_stage("extract-matches", task, manifests, out, jobs, backend)


def _not_yet(name: str, issue: str):
    @main.command(name, context_settings={"ignore_unknown_options": True, "allow_extra_args": True},
                  help=f"(not yet available: {issue})", add_help_option=True)
    def cmd():
        click.echo(f"error: '{name}' is not yet available ({issue})", err=True)
        sys.exit(2)

    return cmd


for _name, _issue in [("convert", "dataset adapters"),
                      ("triangulate", "triangulation stage"), ("evaluate-pseudo", "pseudo-depth scoring"),
                      ("train", "depth_train training"), ("evaluate", "depth_train evaluation")]:
    _not_yet(_name, _issue)


if __name__ == "__main__":
    main()
