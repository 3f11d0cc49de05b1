"""`sfm-pseudo` command line: thin wrappers that parse options, call a stage and print.

Exit codes: 0 success, 1 some scenes failed (the others are kept), 2 bad arguments or input.
"""

from __future__ import annotations

import functools
import math
import json
import sys
from pathlib import Path

import click

from sfm_pseudo import __version__
from sfm_pseudo.errors import InputError


class FiniteRange(click.FloatRange):
    """click.FloatRange that also refuses NaN and infinities (NaN passes every range check)."""

    name = "finite float range"

    def convert(self, value, param, ctx):
        number = super().convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return number


MAX_SIDE = 8192  # px: larger sizes are a typo (and a renderer or network would not fit in memory)


def _size(ctx, param, value):
    if value is None:
        return None
    try:
        w, h = (int(x) for x in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter("expected WIDTHxHEIGHT, e.g. 640x384") from None
    if not (0 < w <= MAX_SIDE and 0 < h <= MAX_SIDE):
        raise click.BadParameter(f"width and height must be in 1..{MAX_SIDE}")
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
@click.option("--seed", default=0, show_default=True, type=click.IntRange(0, 2**32 - 1),
              help="Seed of the world layout and textures.")
@click.option("--no-masks", is_flag=True, help="Do not write ego-vehicle occlusion masks.")
@click.option("--miscalib", type=FiniteRange(0, 10), default=0.0, show_default=True, metavar="DEG",
              help="Write a calibration that is off: every camera but the first rotated by DEG about "
                   "an unknown random axis (the images keep the true rig; OUT/truth.json has it).")
@click.option("--pixel-noise", type=FiniteRange(0, 50), default=0.0, show_default=True, metavar="LEVELS",
              help="Std of Gaussian image noise, grey levels.")
@click.option("--gain", type=FiniteRange(0, 1, max_open=True), default=0.0, show_default=True,
              help="Per-camera exposure gains drawn from [1 - GAIN, 1 + GAIN].")
@click.option("--trigger-ms", type=FiniteRange(0, 100), default=0.0, show_default=True,
              help="Cameras fire up to this many ms off the frame's timestamp (the manifest keeps one "
                   "rig pose per frame).")
@click.option("--miscalib-seed", type=click.IntRange(0), default=0, show_default=True,
              help="Seed of the drawn errors (axes, gains, offsets, noise).")
@handles_input_errors
def make_synthetic_cmd(out, cameras, frames, size, seed, no_masks, miscalib, pixel_noise, gain, trigger_ms,
                       miscalib_seed):
    """Render a synthetic street scene with exact GT depth into OUT (writes OUT/manifest.json)."""
    from sfm_pseudo.synthetic import Miscalibration, make_synthetic

    errors = None
    if miscalib or pixel_noise or gain or trigger_ms:
        errors = Miscalibration(rotation_deg=miscalib, noise=pixel_noise, gain=gain, trigger_ms=trigger_ms,
                                seed=miscalib_seed)
    path = make_synthetic(out, cameras=cameras, frames=frames, size=size, seed=seed, masks=not no_masks,
                          miscalib=errors)
    click.echo(f"wrote {path} ({cameras} cameras x {frames} frames at {size[0]}x{size[1]})"
               + ("; calibration and capture errors in truth.json" if errors else ""))


@main.command()
@click.option("--out", default="sfm_pseudo_demo", show_default=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for the synthetic scene and every output.")
@click.option("--train", "train_too", is_flag=True,
              help="Also pretrain the depth network on the pseudo depths for 100 steps at 96x64 "
                   "(a couple of minutes on a CPU) and report the learned scale.")
@handles_input_errors
def demo(out, train_too):
    """Run the pipeline end to end on a synthetic six-camera scene and print the report."""
    from sfm_pseudo.demo import run_demo

    report = run_demo(out, train=train_too)
    click.echo(report["table"])
    m = report["summary"]
    click.echo(f"demo: {m['points']} pseudo-depth points ({m['points_per_image']} per image), median abs rel "
               f"{m['median_abs_rel']:.4f} against GT; report {out / 'demo_report.json'}")
    if "train" in report["stages"]:
        t = report["stages"]["train"]
        click.echo(f"demo train: pseudo-depth loss {t['first_pseudo_loss_m']} -> {t['last_pseudo_loss_m']} m, "
                   f"median scale pred/GT {t['scale_ratio_median']} without median scaling, abs rel {t['abs_rel']}")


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


def _run_stage(stage: str, task, manifests, out: Path, jobs, backend, scheduler=None, timeout=None, *,
               units=None, merge=None) -> None:
    """Run a per-scene stage under the output lock; units + merge: scenes split into chunks."""
    import time

    from sfm_pseudo.lock import output_lock
    from sfm_pseudo.parallel import Unit, join_chunks, run_units, summary_line, write_report

    t0 = time.perf_counter()
    with output_lock(out, stage):
        for stale in [*out.glob("*/.*.tmp"), *out.glob("*/*.chunks/.*.tmp")]:  # from a killed run; the lock is ours
            stale.unlink(missing_ok=True)
        units = units or [Unit(Path(m), task) for m in manifests]
        results = run_units(units, jobs=jobs, desc=stage, backend=backend, scheduler=scheduler, timeout=timeout)
        if merge is not None:
            results = join_chunks(results, merge)
    seconds = time.perf_counter() - t0
    config = task.keywords["cfg"].to_dict() if hasattr(task, "keywords") else {}
    try:
        report = write_report(out / f"{stage.replace('-', '_')}_report.json", stage=stage, config=config,
                              results=results, seconds=seconds)
    except OSError as exc:
        click.echo(f"error: {out}: cannot write the run report ({exc.strerror or exc})", err=True)
        sys.exit(1)
    click.echo(summary_line(stage, results, seconds, report))
    for r in results:
        if r.status == "failed":
            click.echo(f"  failed {r.manifest}: {r.error.splitlines()[0]}", err=True)
    if any(r.status == "failed" for r in results):
        sys.exit(1)


def _chunk_units(manifests, loaded, task, n: int) -> list:
    """One unit per scene, or one per chunk of n frames for the longer scenes."""
    from functools import partial

    from sfm_pseudo.parallel import Unit

    units = []
    for path, m in zip(manifests, loaded):
        if len(m.frames) <= n:
            units.append(Unit(Path(path), task))
        else:
            units += [Unit(Path(path), partial(task, chunk=(k, n)), k) for k in range(-(-len(m.frames) // n))]
    return units


def _common(fn):
    """Options shared by the per-scene stages."""
    fn = click.option("--strict-paths", is_flag=True,
                      help="Refuse manifests whose paths resolve outside their image_root.")(fn)
    fn = click.option("--overwrite", is_flag=True,
                      help="Redo scenes whose cache exists with the same config and manifest.")(fn)
    fn = click.option("--timeout", type=FiniteRange(0, min_open=True), default=None, metavar="SECONDS",
                      help="Fail a scene (and kill its process) that takes longer than this; the other "
                           "scenes go on [no limit].")(fn)
    fn = click.option("--scheduler", default=None, metavar="ADDR",
                      help="dask: tcp://HOST:PORT of a running scheduler (default: a local cluster on "
                           "127.0.0.1 with -j workers); ray: the cluster address.")(fn)
    fn = click.option("--backend", type=click.Choice(["loky", "dask", "ray"]), default="loky", show_default=True,
                      help="Where scenes run: loky = local worker processes; dask or ray = a cluster "
                           "(extras 'dask' / 'ray').")(fn)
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
@click.option("--contrast-threshold", type=FiniteRange(), default=None,
              help="SIFT contrast threshold (OpenCV scale; COLMAP peak threshold = this / 3) [0.01].")
@click.option("--edge-threshold", type=FiniteRange(), default=None, help="SIFT edge threshold [8].")
@click.option("--max-features", type=click.IntRange(0), default=None,
              help="Cap on keypoints per image, 0 = none [0].")
@click.option("--precise-upscale/--no-precise-upscale", default=None,
              help="OpenCV's exact 2x upsampling for the first octave [on].")
@click.option("--scale", type=FiniteRange(0, 1, min_open=True), default=None,
              help="Working resolution as a fraction of the image size [1.0].")
@click.option("--crops/--no-crops", default=None,
              help="Run SIFT on aligned crops of each camera's matching regions instead of the whole "
                   "image (the same keypoints away from the crop border, 1.25x faster on DDAD); "
                   "off with --max-features [on; off in the paper preset].")
@click.option("--region", type=click.Choice(["overlap", "paper", "full"]), default=None,
              help="Where to look for matches: calibrated frustum overlap, the paper's thirds, or "
                   "the whole image [from preset].")
@click.option("--region-fraction", type=FiniteRange(0, 1, min_open=True), default=None,
              help="Paper rule: width fraction of each image [0.33].")
@click.option("--overlap-depth", nargs=2, type=FiniteRange(), default=None, metavar="NEAR FAR",
              help="Overlap rule: depth range of the projected frustum, metres [2 80].")
@click.option("--ratio", type=FiniteRange(0, 1, min_open=True), default=None,
              help="Lowe ratio test threshold [0.75].")
@click.option("--gamma", type=FiniteRange(0, min_open=True), default=None,
              help="Epipolar threshold in pixels at the working resolution, in both images [1.0].")
@click.option("--matcher", type=click.Choice(["auto", "brute", "flann"]), default=None,
              help="Nearest-neighbour search of unguided matching: exact brute force, FLANN, or by "
                   "size [auto].")
@click.option("--guided-band", type=FiniteRange(0), default=None, metavar="PX",
              help="Guided matching: compare only keypoints within PX (working resolution) of each "
                   "other's epipolar line, and apply the ratio test among those; 0 = compare with "
                   "the whole region (the paper) [16; 0 in the paper preset]. Must be >= --gamma "
                   "and above any gamma triangulate will use.")
@click.option("--static-calibration", is_flag=True,
              help="Build F from T_rig_from_cam only, ignoring per-frame world poses.")
@click.option("--chunk-frames", type=click.IntRange(1), default=None, metavar="N",
              help="Split scenes longer than N frames into chunks of N frames, run as separate tasks "
                   "and merged into the scene's matches.h5 (the same file as unsplit) [no split].")
@click.option("--temporal/--no-temporal", default=None,
              help="Also match each camera with itself in the next frame, for the scene "
                   "calibration and multi-view tracks (needs world poses) [on; off in the paper preset].")
@handles_input_errors
def extract_matches_cmd(manifests, out, jobs, backend, scheduler, timeout, overwrite, strict_paths, preset,
                        backend_features, contrast_threshold, edge_threshold, max_features, precise_upscale, scale, crops,
                        region,
                        region_fraction, overlap_depth, ratio, gamma, matcher, guided_band, static_calibration, chunk_frames,
                        temporal):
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
                           precise_upscale=precise_upscale, scale=scale, crops=crops),
            region=_override(base.region, rule=region, fraction=region_fraction, near=near, far=far),
            match=_override(base.match, ratio=ratio, gamma=gamma, matcher=matcher, guided_band=guided_band),
            use_world_poses=not static_calibration, temporal=base.temporal if temporal is None else temporal)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    loaded = _load_all(manifests, strict_paths)
    task = partial(extract_matches, out_dir=out, cfg=cfg, overwrite=overwrite)
    units, merge = None, None
    if chunk_frames:
        from sfm_pseudo.extract_matches import merge_chunks

        units = _chunk_units(manifests, loaded, task, chunk_frames)
        merge = partial(merge_chunks, out_dir=out, cfg=cfg, chunk_frames=chunk_frames)
    _run_stage("extract-matches", task, manifests, out, jobs, backend, scheduler, timeout, units=units, merge=merge)


def _calibrate_options(fn):
    """Options of the calibration, shared by `calibrate` and `triangulate`."""
    fn = click.option("--calib-max-rotation", type=FiniteRange(0, 30, min_open=True), default=None,
                      metavar="DEG", help="Largest correction of a camera, degrees; a fit that reaches it "
                                          "is refused [3].")(fn)
    fn = click.option("--calib-prior", type=FiniteRange(0, 30, min_open=True), default=None, metavar="DEG",
                      help="1-sigma prior on each correction: decides only what the scene cannot observe "
                           "(the whole rig's rotation with one frame) [1].")(fn)
    fn = click.option("--calib-holdout", type=FiniteRange(0, 1, min_open=True, max_open=True), default=None,
                      help="Fraction of tracks held out of the fit; the correction is applied only if it "
                           "lowers their residual [0.2].")(fn)
    return fn


def _calibrate_config(max_rotation, prior, holdout):
    from sfm_pseudo.calibrate import CalibrateConfig

    return _override(CalibrateConfig(), max_rotation_deg=max_rotation, prior_deg=prior, holdout=holdout)


@main.command("calibrate")
@_common
@_calibrate_options
@handles_input_errors
def calibrate_cmd(manifests, out, jobs, backend, scheduler, timeout, overwrite, strict_paths, calib_max_rotation,
                  calib_prior, calib_holdout):
    """Correct each camera's rotation from the scene's own matches -> OUT/<scene>/calibration.json.

    A robust bundle adjustment over all spatial and temporal tracks of the scene: world poses
    and camera centres fixed (they carry the metric scale), 3D points free. triangulate runs
    this itself when the file is missing or stale; run it alone to inspect the rig.
    """
    from functools import partial

    from sfm_pseudo.calibrate import calibrate

    try:
        cfg = _calibrate_config(calib_max_rotation, calib_prior, calib_holdout)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    _load_all(manifests, strict_paths)
    _run_stage("calibrate", partial(calibrate, out_dir=out, cfg=cfg, overwrite=overwrite), manifests, out, jobs,
               backend, scheduler, timeout)


@main.command("triangulate")
@_common
@click.option("--preset", type=click.Choice(["default", "paper"]), default="default", show_default=True,
              help="'default' = scene calibration, adaptive gates, multi-view tracks, cheirality, "
                   "angle and 0.5-200 m depth checks; 'paper' = SurroundDepth: the given "
                   "calibration, gamma 1 px, pairs on their own, 0 < z < 200 m. Options below override it.")
@click.option("--calibrate/--no-calibrate", "calibrate", default=None,
              help="Correct the rig's rotations from the scene first (the calibrate stage, "
                   "OUT/<scene>/calibration.json) [on; off in the paper preset].")
@click.option("--tracks/--no-tracks", default=None,
              help="Join matches over pairs and frames into multi-view tracks, each triangulated from "
                   "all its views; --no-tracks triangulates each pair on its own [on; off in paper].")
@click.option("--method", type=click.Choice(["midpoint", "dlt"]), default=None,
              help="Two-view triangulation with --no-tracks [midpoint].")
@click.option("--gamma", type=FiniteRange(0, min_open=True), default=None,
              help="Fixed epipolar gate in both images, pixels of the original image, instead of the "
                   "adaptive one [adaptive; paper preset: 1].")
@click.option("--max-reproj", type=FiniteRange(0, min_open=True), default=None,
              help="Fixed reprojection gate in every view, pixels, instead of the adaptive one "
                   "[adaptive; paper preset: none].")
@click.option("--gate-sigmas", type=FiniteRange(0, min_open=True), default=None,
              help="Adaptive gates: this many robust sigmas of each pair's residuals after "
                   "calibration [3].")
@click.option("--gate-floor", type=FiniteRange(0, min_open=True), default=None, metavar="PX",
              help="Adaptive gates are at least this wide, pixels [1].")
@click.option("--depth-range", nargs=2, type=FiniteRange(), default=None, metavar="MIN MAX",
              help="Keep points with depth in [MIN, MAX] metres in every view [0.5 200].")
@click.option("--min-angle", type=FiniteRange(0), default=None,
              help="Smallest triangulation angle (widest pair of rays), degrees [0.25].")
@click.option("--pixel-sigma", type=FiniteRange(0, min_open=True), default=None,
              help="Matching noise (px) behind the stored 1-sigma depth uncertainty [0.5].")
@click.option("--max-rel-sigma", type=FiniteRange(0, min_open=True), default=None,
              help="Reject points whose predicted sigma exceeds this fraction of their depth [off].")
@_calibrate_options
@handles_input_errors
def triangulate_cmd(manifests, out, jobs, backend, scheduler, timeout, overwrite, strict_paths, preset, calibrate,
                    tracks, method, gamma, max_reproj, gate_sigmas, gate_floor, depth_range, min_angle, pixel_sigma,
                    max_rel_sigma, calib_max_rotation, calib_prior, calib_holdout):
    """Metric sparse pseudo depths from OUT/<scene>/matches.h5 -> OUT/<scene>/pseudo_depth.h5."""
    from functools import partial

    from sfm_pseudo.triangulate import PRESETS, triangulate

    lo, hi = depth_range or (None, None)
    try:
        cfg = _override(PRESETS[preset], calibrate=calibrate, tracks=tracks, method=method, gamma=gamma,
                        max_reproj=max_reproj, gate_sigmas=gate_sigmas, gate_floor=gate_floor, min_depth=lo,
                        max_depth=hi, min_angle=min_angle, pixel_sigma=pixel_sigma, max_rel_sigma=max_rel_sigma)
        calibration = _calibrate_config(calib_max_rotation, calib_prior, calib_holdout)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    _load_all(manifests, strict_paths)
    _run_stage("triangulate", partial(triangulate, out_dir=out, cfg=cfg, overwrite=overwrite, calibration=calibration),
               manifests, out, jobs, backend, scheduler, timeout)


@main.command("export-colmap")
@click.argument("manifests", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="The folder that triangulate wrote; the model goes to OUT/<scene>/colmap/.")
@handles_input_errors
def export_colmap_cmd(manifests, out):
    """The refined rig, frames, images and pseudo-depth tracks as a COLMAP model (pycolmap).

    Open OUT/<scene>/colmap/ in COLMAP's GUI (File > Import model; images under the manifest's
    image_root) or read it with pycolmap.Reconstruction.
    """
    from sfm_pseudo.export_colmap import export_colmap

    _load_all(manifests, strict_paths=False)
    for path in manifests:
        _, model, stats = export_colmap(path, out)
        click.echo(f"export-colmap: {model} ({stats['frames']} frames, {stats['images']} images, "
                   f"{stats['points']} points, {stats['observations']} observations)")


@main.command("evaluate-pseudo")
@click.argument("manifests", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="The folder that triangulate wrote (OUT/<scene>/pseudo_depth.h5).")
@click.option("-j", "--jobs", type=click.IntRange(1), default=None, help="Scenes in parallel (default: all cores).")
@click.option("--window-radius", type=click.IntRange(0), default=2, show_default=True,
              help="LiDAR: score against the median of valid returns in the (2r+1)^2 window.")
@click.option("--max-depth", type=FiniteRange(0, min_open=True), default=200.0, show_default=True,
              help="Ground truth beyond this depth (m) is not scored.")
@click.option("--no-pictures", is_flag=True, help="Skip the PNG pictures (they need the viz extra).")
@handles_input_errors
def evaluate_pseudo_cmd(manifests, out, jobs, window_radius, max_depth, no_pictures):
    """Score pseudo depths against LiDAR or dense GT -> OUT/<scene>/pseudo_eval.json (+ PNGs)."""
    from functools import partial

    from sfm_pseudo.evaluate_pseudo import EvalConfig, evaluate_pseudo, format_table

    from sfm_pseudo.gt import require_ground_truth

    cfg = EvalConfig(window_radius=window_radius, max_depth=max_depth, pictures=not no_pictures)
    for m in _load_all(manifests, strict_paths=False):
        require_ground_truth(m)  # a scene without GT would give an empty table and exit 0
    task = partial(evaluate_pseudo, out_dir=out, cfg=cfg)
    try:
        _run_stage("evaluate-pseudo", task, manifests, out, jobs, "loky")
    finally:
        for m in manifests:
            click.echo(format_table(out, m))


@main.command("convert")
@click.argument("dataset", type=click.Choice(["ddad", "nuscenes"]))
@click.argument("src", type=click.Path(exists=True, path_type=Path))
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--split", type=click.Choice(["train", "val", "test"]), default=None,
              help="DDAD: scenes of this split of the dataset JSON (default: every listed scene). "
                   "(nuScenes keeps its splits in the devkit's code: use --scenes.)")
@click.option("--masks", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="DDAD: folder of ego-vehicle masks per camera (CAMERA_01.png or 01.png, 255 = valid).")
@click.option("--root-var", default=None, metavar="NAME[=DIR]",
              help="Write image_root as ${NAME:-DIR}/<scene> so the environment variable NAME can "
                   "relocate the data (DIR defaults to the dataset root).")
@click.option("--scenes", default=None, metavar="NAME,...",
              help="nuScenes: convert only these scenes (comma-separated names, e.g. scene-0061).")
@click.option("--version", "nusc_version", default="v1.0-trainval", show_default=True,
              help="nuScenes: the table folder under SRC (v1.0-mini, v1.0-trainval, ...).")
@click.option("--min-translation", type=FiniteRange(0), default=0.0, show_default=True,
              help="nuScenes: drop frames whose ego moved less than this (m) since the last kept one.")
@handles_input_errors
def convert_cmd(dataset, src, out, split, masks, root_var, scenes, nusc_version, min_translation):
    """Write one manifest per scene of a dataset into OUT.

    \b
    SRC for ddad: a DGP scene dataset JSON (scene_dataset_v1.0.json), the folder holding it,
                  or one scene folder (scene_<hash>.json with calibration/).
    SRC for nuscenes: the dataset root holding samples/, sweeps/ and the VERSION table folder.
    """
    if dataset == "ddad":
        from sfm_pseudo.adapters.ddad import convert_ddad

        notes: list[str] = []
        paths = convert_ddad(src, out, split=split, masks=masks, root_var=root_var, notes=notes)
    else:
        from sfm_pseudo.adapters.nuscenes import convert_nuscenes

        notes = []
        paths = convert_nuscenes(src, out, version=nusc_version, split=split, root_var=root_var,
                                 scenes=scenes.split(",") if scenes else None, min_translation=min_translation,
                                 notes=notes)
    for note in notes:
        click.echo(f"note: {note}", err=True)
    click.echo(f"convert {dataset}: wrote {len(paths)} manifests to {out}")


@main.command("train")
@click.option("--stage", type=click.Choice(["pretrain", "finetune"]), required=True,
              help="pretrain = pseudo-depth + temporal photometric (learns the scale); finetune = "
                   "spatial + temporal photometric, from --init.")
@click.option("--manifests", multiple=True, required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Scene manifests to train on (repeat the option).")
@click.option("--pseudo", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder that triangulate wrote (DIR/<scene>/pseudo_depth.h5); needed to pretrain. Its "
                   "calibration.json (the scene calibration) refines the extrinsics in both stages.")
@click.option("--run", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Run folder: config.json and checkpoints/; rerunning resumes from checkpoints/last.pt.")
@click.option("--init", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Checkpoint to start from (the pretrained one, to finetune).")
@click.option("--config", "config_file", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="JSON file of TrainConfig fields (as in a run's config.json); options given here override it.")
@click.option("--epochs", type=click.IntRange(1), default=None, help="Epochs [20].")
@click.option("--batch-size", type=click.IntRange(1), default=None,
              help="Samples (all cameras of a frame) per step, over all processes under torchrun [1].")
@click.option("--lr", type=FiniteRange(0, min_open=True), default=None, help="Adam learning rate [1e-4].")
@click.option("--lr-step", type=click.IntRange(1), default=None, help="Epochs between x0.1 decays [15].")
@click.option("--size", default=None, callback=_size, help="Training size WIDTHxHEIGHT, multiples of 32 [320x192].")
@click.option("--cvt/--no-cvt", default=None, help="Cross-view transformer on or off [on].")
@click.option("--cvt-depth", type=click.IntRange(1), default=None, help="Transformer blocks per CVT level [8].")
@click.option("--precision", type=click.Choice(["fp32", "bf16"]), default=None,
              help="bf16: autocast the convolutions and attention (fast on AMX/AVX512-BF16 CPUs and "
                   "Ampere+ GPUs; disparity heads and pose algebra stay fp32) [fp32].")
@click.option("--device", default=None, help="torch device, e.g. cpu or cuda [cpu].")
@click.option("--seed", type=int, default=None, help="Seed; runs on the CPU are deterministic [0].")
@click.option("--workers", type=click.IntRange(0), default=None, help="DataLoader worker processes [0].")
@click.option("--velocity-weight", type=FiniteRange(0), default=None,
              help="Weight of a loss between the predicted camera travel and the one of the manifest's "
                   "world poses (PackNet-SfM's velocity supervision; not in SurroundDepth) [0 = off].")
@click.option("--sync-bn/--no-sync-bn", default=None,
              help="Under torchrun: batch-norm statistics over the global batch (CUDA only) [off].")
@handles_input_errors
def train_cmd(stage, manifests, pseudo, run, init, config_file, epochs, batch_size, lr, lr_step, size, cvt,
              cvt_depth, precision, device, seed, workers, velocity_weight, sync_bn):
    """Pretrain or finetune the surround depth network; checkpoints go to RUN/checkpoints/.

    More than one GPU or machine: start it with torchrun, e.g. `torchrun --nproc_per_node 8 --
    .venv/bin/sfm-pseudo train ...` (the `--` keeps torchrun off train's --run; gloo on the
    CPU, NCCL with --device cuda); --batch-size is the global batch, rank 0 writes RUN.
    """
    from sfm_pseudo.errors import InputError

    from depth_train.train import Trainer, TrainConfig

    try:
        cfg = TrainConfig.from_dict(json.loads(config_file.read_text())) if config_file else TrainConfig()
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise InputError(config_file, "", f"not a train config ({exc})") from None
    w, h = size or (None, None)
    try:
        cfg = _override(cfg, stage=stage, epochs=epochs, batch_size=batch_size, lr=lr, lr_step=lr_step, device=device,
                        seed=seed, num_workers=workers, velocity_weight=velocity_weight, sync_bn=sync_bn)
        cfg = _override(cfg, model=_override(cfg.model, height=h, width=w, cvt=cvt, cvt_depth=cvt_depth,
                                             precision=precision))
        trainer = Trainer(cfg, list(manifests), pseudo_dir=pseudo, run=run, init=init)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    if stage == "finetune" and init is None and trainer.epoch == 0:
        click.echo("warning: finetuning without --init starts from random weights (the recipe finetunes a "
                   "pretrained checkpoint: --init RUN/checkpoints/last.pt)", err=True)
    history = trainer.train()
    if not trainer.dist.is_main:
        return
    last = history[-1] if history else {"epoch": trainer.epoch}
    click.echo(f"train {stage}: {trainer.epoch} epochs; last epoch " +
               ", ".join(f"{k} {v:.4f}" for k, v in last.items() if k != "epoch") + f"; checkpoints in {run / 'checkpoints'}")


@main.command("evaluate")
@click.option("--checkpoint", required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="A checkpoint written by train.")
@click.option("--manifests", multiple=True, required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Scenes to evaluate on (dense GT or LiDAR from the manifest).")
@click.option("--median-scaling", is_flag=True, help="Scale each prediction by median(GT) / median(pred) first.")
@click.option("--max-depth", type=FiniteRange(0, min_open=True), default=200.0, show_default=True,
              help="Depth cap of the ground truth (200 m for DDAD, 80 m for nuScenes).")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="JSON report path [beside the checkpoint: <name>_eval.json].")
@handles_input_errors
def evaluate_cmd(checkpoint, manifests, median_scaling, max_depth, out):
    """Depth metrics of a checkpoint, scale-aware or median-scaled, per camera and averaged."""
    from depth_train.evaluate import METRICS, evaluate, save_depth_strip
    from depth_train.train import model_from_checkpoint
    from sfm_pseudo.atomic import write_json

    from sfm_pseudo.manifest import load_manifest

    from sfm_pseudo.gt import require_ground_truth

    for m in manifests:
        require_ground_truth(load_manifest(m))  # bad input exits 2 before any work
    model = model_from_checkpoint(checkpoint)
    report = evaluate(model, list(manifests), median_scaling=median_scaling, max_depth=max_depth)
    out = out or checkpoint.with_name(checkpoint.stem + "_eval.json")
    strip = save_depth_strip(model, manifests[0], out.with_name(out.stem + "_depth.png"), max_depth=min(max_depth, 80))
    report["depth_strip"] = str(strip) if strip else None
    write_json(out, report)
    click.echo(f"{'camera':<20}" + "".join(f"{k:>10}" for k in METRICS))
    for name, row in list(report["cameras"].items()) + [("mean", report["mean"])]:
        click.echo(f"{name:<20}" + "".join(f"{row[k]:>10.4f}" for k in METRICS))
    cons = report["consistency"]["mean"]
    click.echo(f"evaluate: {report['images']} images, median scale ratio pred/GT {report['scale_ratio_median']:.3f}, "
               f"multi-view consistency abs rel {cons.get('abs_rel', float('nan')):.4f}; report {out}")





if __name__ == "__main__":
    main()
