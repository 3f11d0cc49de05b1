"""`sfm-pseudo` command line: parses options and calls the library (sfm_pseudo.run for the
per-scene stages); the defaults shown by --help come from the config dataclasses.

Exit codes: 0 success, 1 some scenes failed (the others are kept) or an output could not be
written, 2 bad arguments or input (nothing written), 130 interrupted (Ctrl-C, SIGTERM).
"""

from __future__ import annotations

import functools
import signal
import sys
import threading
from pathlib import Path


def _interrupted_while_starting(signum, frame):
    sys.stderr.write("error: interrupted\n")
    sys.exit(130)


# the command, not a test importing it: Ctrl-C during the imports
if Path(sys.argv[0]).name == "sfm-pseudo":
    signal.signal(signal.SIGINT, _interrupted_while_starting)

import click  # noqa: E402

# (recipe, the default; metric)
from depth_train.config import PRESETS as TRAIN
from depth_train.config import TrainConfig
from sfm_pseudo import __version__  # noqa: E402
from sfm_pseudo.config import EXTRACT_PRESETS, TRIANGULATE_PRESETS, CalibrateConfig, EvalConfig
from sfm_pseudo.errors import InputError  # noqa: E402
from sfm_pseudo.options import (
    Both,
    FiniteRange,
    ImageSize,
    LensModel,
    assignments,
    config_option,
    configure,
    set_option,
)

# default first
EXTRACT = {"overlap": EXTRACT_PRESETS["overlap"], "paper": EXTRACT_PRESETS["paper"]}
TRIANGULATE = {"default": TRIANGULATE_PRESETS["default"], "paper": TRIANGULATE_PRESETS["paper"]}
MIN_SCENE_SIDE = 32  # px: a synthetic image smaller than this has nothing for SIFT to find


def handles_errors(fn):
    """InputError: one line on stderr, exit 2 (nothing was written). OSError while writing
    results (a full disk): one line, exit 1."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except InputError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)
        except OSError as exc:
            where = f"{exc.filename}: " if exc.filename else ""
            click.echo(f"error: {where}{exc.strerror or exc}", err=True)
            sys.exit(1)
        # Ctrl-C, or SIGTERM (_terminate): the locks are released on the way out
        except KeyboardInterrupt:
            click.echo(
                "error: interrupted; what was finished is kept, and a rerun goes on from it",
                err=True,
            )
            sys.exit(130)

    return wrapper


def _terminate(signum, frame):
    """SIGTERM ends a command as Ctrl-C does: through the `finally` blocks that release its lock."""
    raise KeyboardInterrupt


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="sfm-pseudo")
def main():
    """Metric sparse pseudo depths for surround camera rigs, and surround depth training.

    The flow (docs/formats.md has the files): make-synthetic or convert -> extract-matches ->
    triangulate -> evaluate-pseudo -> train -> evaluate. Each scene is one manifest JSON file.
    """
    if threading.current_thread() is threading.main_thread():
        # KeyboardInterrupt: handles_errors says it
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, _terminate)


def _check_synthetic_lens(distortion, rig, size) -> None:
    """--distortion must stay monotonic over every camera's image at its K."""
    import numpy as np

    from sfm_pseudo.camera_models import FISHEYE, check_lens
    from sfm_pseudo.synthetic import intrinsics

    model, coeffs = distortion
    for spec in rig:
        try:
            K = intrinsics(
                spec, *size, fisheye=model in FISHEYE, xi=coeffs[0] if model == "MEI" else 0.0
            )
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="'--distortion'") from None
        problem = check_lens(model, np.array(coeffs, float), K, *size)
        if problem:
            raise click.BadParameter(f"camera {spec.name}: {problem}", param_hint="'--distortion'")


@main.command("make-synthetic")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--cameras",
    default=6,
    show_default=True,
    type=click.IntRange(2, 12),
    help="Rig size: 2 = a left-side pair of the surround rig (golden tests), 6 = DDAD-like "
    "surround rig, other = evenly spaced ring.",
)
@click.option(
    "--frames",
    default=3,
    show_default=True,
    type=click.IntRange(1, 10000),
    help="Number of time steps; the rig moves 1 m forward per frame.",
)
@click.option(
    "--size",
    default="640x384",
    show_default=True,
    type=ImageSize(MIN_SCENE_SIDE),
    help="Image size in pixels.",
)
@click.option(
    "--seed",
    default=0,
    show_default=True,
    type=click.IntRange(0, 2**32 - 1),
    help="Seed of the world layout and textures.",
)
@click.option("--no-masks", is_flag=True, help="Do not write ego-vehicle occlusion masks.")
@click.option(
    "--miscalib",
    type=FiniteRange(0, 10),
    default=0.0,
    show_default=True,
    metavar="DEG",
    help="Write a calibration that is off: every camera but the first rotated by DEG about "
    "an unknown random axis (the images keep the true rig; OUT/truth.json has it).",
)
@click.option(
    "--pixel-noise",
    type=FiniteRange(0, 50),
    default=0.0,
    show_default=True,
    metavar="LEVELS",
    help="Std of Gaussian image noise, grey levels.",
)
@click.option(
    "--gain",
    type=FiniteRange(0, 1, max_open=True),
    default=0.0,
    show_default=True,
    help="Per-camera exposure gains drawn from [1 - GAIN, 1 + GAIN].",
)
@click.option(
    "--trigger-ms",
    type=FiniteRange(0, 100),
    default=0.0,
    show_default=True,
    help="Cameras fire up to this many ms off the frame's timestamp (the manifest keeps one "
    "rig pose per frame).",
)
@click.option(
    "--miscalib-seed",
    type=click.IntRange(0),
    default=0,
    show_default=True,
    help="Seed of the drawn errors (axes, gains, offsets, noise).",
)
@click.option(
    "--distortion",
    type=LensModel(),
    default=None,
    metavar="MODEL:C1,C2,...",
    help="Render through this lens, e.g. OPENCV:-0.3,0.1,0.001,0.001 (models: docs/formats.md).",
)
@click.option(
    "--hfov",
    type=FiniteRange(10, 250),
    default=None,
    metavar="DEG",
    help="Every camera's horizontal field of view (default: the rig's own).",
)
@click.option(
    "--overwrite",
    is_flag=True,
    help="Replace files in OUT that an earlier make-synthetic did not write, or that were edited "
    "since.",
)
@handles_errors
def make_synthetic_cmd(
    out,
    cameras,
    frames,
    size,
    seed,
    no_masks,
    miscalib,
    pixel_noise,
    gain,
    trigger_ms,
    miscalib_seed,
    distortion,
    hfov,
    overwrite,
):
    """Render a synthetic street scene with exact GT depth into OUT (writes OUT/manifest.json)."""
    import dataclasses

    from sfm_pseudo.run import check_writable
    from sfm_pseudo.synthetic import Miscalibration, make_synthetic, ring_rig

    rig = ring_rig(cameras)
    if hfov is not None:
        rig = tuple(dataclasses.replace(spec, hfov_deg=hfov) for spec in rig)
    if distortion is not None:
        _check_synthetic_lens(distortion, rig, size)

    errors = None
    if miscalib or pixel_noise or gain or trigger_ms:
        errors = Miscalibration(
            rotation_deg=miscalib,
            noise=pixel_noise,
            gain=gain,
            trigger_ms=trigger_ms,
            seed=miscalib_seed,
        )
    check_writable(out, "OUT")  # make_synthetic checks the scene before it makes the folder
    path = make_synthetic(
        out,
        cameras=cameras,
        frames=frames,
        size=size,
        seed=seed,
        masks=not no_masks,
        miscalib=errors,
        overwrite=overwrite,
        rig=rig,
        distortion=distortion,
    )
    click.echo(
        f"wrote {path} ({cameras} cameras x {frames} frames at {size[0]}x{size[1]})"
        + ("; calibration and capture errors in truth.json" if errors else "")
    )


@main.command()
@click.option(
    "--out",
    default="sfm_pseudo_demo",
    show_default=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Folder for the synthetic scene and every output.",
)
@click.option(
    "--frames",
    default=3,
    show_default=True,
    type=click.IntRange(1, 100),
    help="Time steps of the synthetic scene (the rig moves 1 m forward per frame).",
)
@click.option(
    "--size",
    default="640x384",
    show_default=True,
    type=ImageSize(MIN_SCENE_SIDE),
    help="Image size in pixels (320x192: a quarter of the pixels, a quicker run).",
)
@click.option(
    "--train",
    "train_too",
    is_flag=True,
    help="Also pretrain the depth network on the pseudo depths for 100 steps at 96x64 "
    "(a couple of minutes on a CPU) and report the learned scale.",
)
@handles_errors
def demo(out, frames, size, train_too):
    """Run the pipeline end to end on a synthetic six-camera scene and print the report."""
    from sfm_pseudo.demo import StageFailed, run_demo
    from sfm_pseudo.run import prepare_out

    train = None
    if train_too:  # the pipeline's demo takes training as a hook: it never imports depth_train
        from depth_train.demo import pretrain as train
    try:
        report = run_demo(prepare_out(out), frames=frames, size=size, train=train)
    except StageFailed as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(1)
    click.echo(report["table"])
    m = report["summary"]
    error = "-" if m.get("median_abs_rel") is None else f"{m['median_abs_rel']:.4f}"
    click.echo(
        f"demo: {m['points']} pseudo-depth points ({m.get('points_per_image', 0)} per image), "
        "median abs rel "
        f"{error} against GT; report {out / 'demo_report.json'}"
    )
    if "train" in report["stages"]:
        t = report["stages"]["train"]
        click.echo(
            f"demo train: pseudo-depth loss {t['first_pseudo_loss_m']} -> "
            f"{t['last_pseudo_loss_m']} m, "
            f"median scale pred/GT {t['scale_ratio_median']} without median scaling, abs rel "
            f"{t['abs_rel']}"
        )


# ---------------------------------------------------------------------------------------
# Per-scene stages (sfm_pseudo.run)
# ---------------------------------------------------------------------------------------


def _scene_options(fn=None, *, cluster: bool = True):
    """The manifests, --out and how the scenes run (cluster: also backend, scheduler, timeout,
    overwrite and strict paths)."""
    if fn is None:
        return functools.partial(_scene_options, cluster=cluster)
    if cluster:
        fn = click.option(
            "--strict-paths", is_flag=True, help="Refuse paths outside each image_root."
        )(fn)
        fn = click.option("--overwrite", is_flag=True, help="Redo scenes whose output is current.")(
            fn
        )
        fn = click.option(
            "--timeout",
            type=FiniteRange(0, min_open=True),
            default=None,
            metavar="SECONDS",
            help="Fail a scene that takes longer [no limit].",
        )(fn)
        fn = click.option(
            "--scheduler",
            default=None,
            metavar="ADDR",
            help="A running dask scheduler or ray cluster.",
        )(fn)
        fn = click.option(
            "--backend",
            type=click.Choice(["loky", "dask", "ray"]),
            default="loky",
            show_default=True,
            help="Where scenes run (docs/cluster.md).",
        )(fn)
    fn = click.option(
        "-j", "--jobs", type=click.IntRange(1), default=None, help="Scenes in parallel [all cores]."
    )(fn)
    fn = click.option(
        "--out",
        required=True,
        type=click.Path(file_okay=False, path_type=Path),
        help="Output folder (OUT/<scene>/).",
    )(fn)
    fn = click.argument(
        "manifests", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path)
    )(fn)
    return fn


def _run(stage: str, params: dict, cfg, *, after=None, **extra) -> None:
    """Run a per-scene stage with the parsed options; call `after(outcome)` (once the stage ran,
    failed scenes or not), then print the summary; exit 1 on failures."""
    from sfm_pseudo.run import RunOptions, run_stage

    opts = RunOptions(
        **{
            k: params[k]
            for k in ("jobs", "backend", "scheduler", "timeout", "overwrite", "strict_paths")
            if k in params
        }
    )
    outcome = run_stage(stage, params["manifests"], params["out"], cfg, opts, **extra)
    if after is not None:
        after(outcome)
    click.echo(outcome.summary())
    for scene, warnings in outcome.warnings.items():
        for w in warnings:
            click.echo(f"  warning: {scene}: {w}", err=True)
    for r in outcome.failed:
        click.echo(f"  failed {r.manifest}: {r.error.splitlines()[0]}", err=True)
    if outcome.failed:
        sys.exit(1)


def _extract_options(fn):
    opt = functools.partial(config_option, presets=EXTRACT)
    for o in reversed(
        [
            opt(
                "--features",
                "backend_features",
                field="sift.backend",
                type=click.Choice(["opencv", "colmap"]),
                help="SIFT implementation.",
            ),
            opt(
                "--max-features",
                field="sift.max_features",
                type=click.IntRange(0),
                help="Keypoints per image, 0 = all.",
            ),
            opt(
                "--scale",
                field="sift.scale",
                type=FiniteRange(0, 1, min_open=True),
                help="Working resolution, fraction of the image.",
            ),
            opt(
                "--gamma",
                field="match.gamma",
                type=FiniteRange(0, min_open=True),
                help="Epipolar gate of the stored inlier flags, px.",
            ),
            opt(
                "--guided-band",
                field="match.guided_band",
                type=FiniteRange(0),
                metavar="PX",
                help="Match within PX of the epipolar line; 0 = unguided.",
            ),
            opt(
                "--temporal/--no-temporal",
                field="temporal",
                help="Match each camera with itself in the next frames (temporal_window, 2).",
            ),
            opt(
                "--motion/--no-motion",
                field="motion",
                help="With temporal: whole images, for motion stereo points.",
            ),
            opt(
                "--cross-time/--no-cross-time",
                field="cross_time",
                help="With motion: each pair also across frames (i at t, i+1 at t+1).",
            ),
        ]
    ):
        fn = o(fn)
    return fn


@main.command("extract-matches")
@_scene_options
@click.option(
    "--preset",
    type=click.Choice(list(EXTRACT)),
    default="overlap",
    show_default=True,
    help="overlap, or SurroundDepth's thirds; [a; paper: b] below.",
)
@_extract_options
@functools.partial(set_option, example="match.ratio=0.8")
@click.option(
    "--chunk-frames",
    type=click.IntRange(1),
    default=None,
    metavar="N",
    help="Split longer scenes into N-frame tasks [no split].",
)
@click.pass_context
@handles_errors
def extract_matches_cmd(ctx, **params):
    """Region-masked SIFT matches with the calibrated epipolar filter -> OUT/<scene>/matches.h5."""
    cfg = configure(ctx, {"cfg": EXTRACT[params["preset"]]})["cfg"]
    _run("extract-matches", params, cfg, chunk_frames=params["chunk_frames"])


@main.command("calibrate")
@_scene_options
@functools.partial(set_option, example="max_rotation_deg=2")
@click.pass_context
@handles_errors
def calibrate_cmd(ctx, **params):
    """Correct each camera's rotation from the scene's own matches -> OUT/<scene>/calibration.json.

    A robust bundle adjustment over all spatial and temporal tracks of the scene: world poses
    and camera centres fixed (they carry the metric scale), 3D points free. triangulate runs
    this itself when the file is missing or stale; run it alone to inspect the rig.
    """
    _run("calibrate", params, configure(ctx, {"calibration": CalibrateConfig()})["calibration"])


def _triangulate_options(fn):
    opt = functools.partial(config_option, presets=TRIANGULATE)
    for o in reversed(
        [
            opt(
                "--calibrate/--no-calibrate",
                "calibrate",
                field="calibrate",
                help="Calibrate the rig's rotations first.",
            ),
            opt(
                "--tracks/--no-tracks",
                field="tracks",
                help="Multi-view tracks, or each pair alone.",
            ),
            opt(
                "--gamma",
                field="gamma",
                type=FiniteRange(0, min_open=True),
                none="adaptive",
                help="Fixed epipolar gate, px.",
            ),
            opt(
                "--depth-range",
                field=("min_depth", "max_depth"),
                nargs=2,
                type=FiniteRange(),
                metavar="MIN MAX",
                help="Depth range kept, metres.",
            ),
        ]
    ):
        fn = o(fn)
    return fn


@main.command("triangulate")
@_scene_options
@click.option(
    "--preset",
    type=click.Choice(list(TRIANGULATE)),
    default="default",
    show_default=True,
    help="default, or SurroundDepth's recipe; [a; paper: b] below.",
)
@_triangulate_options
@functools.partial(set_option, example="min_angle=0.5 or calibration.holdout=0.3")
@click.pass_context
@handles_errors
def triangulate_cmd(ctx, **params):
    """Metric sparse pseudo depths from OUT/<scene>/matches.h5 -> OUT/<scene>/pseudo_depth.h5."""
    cfgs = configure(ctx, {"cfg": TRIANGULATE[params["preset"]], "calibration": CalibrateConfig()})
    _run("triangulate", params, cfgs["cfg"], calibration=cfgs["calibration"])


@main.command("export-colmap")
@click.argument(
    "manifests", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path)
)
@click.option(
    "--out",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="The folder that triangulate wrote; the model goes to OUT/<scene>/colmap/.",
)
@handles_errors
def export_colmap_cmd(manifests, out):
    """The refined rig, frames, images and pseudo-depth tracks as a COLMAP model (pycolmap).

    Open OUT/<scene>/colmap/ in COLMAP's GUI (File > Import model; images under the manifest's
    image_root) or read it with pycolmap.Reconstruction.
    """
    from sfm_pseudo.export_colmap import check_export, export_colmap
    from sfm_pseudo.run import check_writable, load_manifests

    load_manifests(manifests)
    check_writable(out, "--out")
    for path in manifests:  # every scene's inputs and target checked before any is written
        check_export(path, out)
    for path in manifests:
        _, model, stats = export_colmap(path, out)
        click.echo(
            f"export-colmap: {model} ({stats['frames']} frames, {stats['images']} images, "
            f"{stats['points']} points, {stats['observations']} observations)"
        )


@main.command("undistort")
@click.argument(
    "manifests", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path)
)
@click.option(
    "--pseudo",
    type=click.Path(file_okay=False, exists=True, path_type=Path),
    default=None,
    help="The folder that triangulate wrote: its pseudo depths go into the views.",
)
@click.option(
    "--out",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Views folder: OUT/<scene>/manifest.json, its images and pseudo depths.",
)
@click.option(
    "--hfov",
    type=FiniteRange(1, 120),
    default=None,
    metavar="DEG",
    help="Field of view of each pinhole view (default: the lens's own, at most 120).",
)
@click.option(
    "--overwrite", is_flag=True, help="Replace files in OUT/<scene> that undistort did not write."
)
@handles_errors
def undistort_cmd(manifests, pseudo, out, hfov, overwrite):
    """Pinhole views of lens cameras, with their pseudo depths, to train on (depth_train)."""
    from sfm_pseudo.run import check_writable, load_manifests
    from sfm_pseudo.undistort import undistort

    load_manifests(manifests)
    check_writable(out, "--out")
    for path in manifests:
        views = undistort(path, pseudo, out, hfov_deg=hfov, overwrite=overwrite)
        click.echo(f"undistort: {views}")


@main.command("evaluate-pseudo")
@_scene_options(cluster=False)
@config_option(
    "--window-radius",
    field="window_radius",
    presets=EvalConfig(),
    type=click.IntRange(0),
    help="LiDAR: score against the median of valid returns in the (2r+1)^2 window.",
)
@config_option(
    "--max-depth",
    field="max_depth",
    presets=EvalConfig(),
    type=FiniteRange(0, min_open=True),
    help="Ground truth beyond this depth (m) is not scored.",
)
@config_option(
    "--no-pictures",
    field="pictures",
    presets=EvalConfig(),
    is_flag=True,
    flag_value=False,
    help="Skip the PNG pictures (they need the viz extra).",
)
@click.pass_context
@handles_errors
def evaluate_pseudo_cmd(ctx, **params):
    """Score pseudo depths against LiDAR or dense GT -> OUT/<scene>/pseudo_eval.json (+ PNGs)."""
    from sfm_pseudo.evaluate_pseudo import format_table

    def tables(outcome):
        failed = {str(r.manifest) for r in outcome.failed}
        # a failed scene's pseudo_eval.json, if any, is an older run's
        for m in params["manifests"]:
            click.echo(
                f"{m}: failed, no table" if str(m) in failed else format_table(params["out"], m)
            )

    _run("evaluate-pseudo", params, configure(ctx, {"cfg": EvalConfig()})["cfg"], after=tables)


@main.command("convert")
@click.argument("dataset", type=click.Choice(["ddad", "nuscenes", "pandaset"]))
@click.argument("src", type=click.Path(exists=True, path_type=Path))
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--split",
    type=click.Choice(["train", "val", "test"]),
    default=None,
    help="DDAD: scenes of this split of the dataset JSON (default: every listed scene). "
    "(nuScenes keeps its splits in the devkit's code: use --scenes.)",
)
@click.option(
    "--masks",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    default=None,
    help="DDAD: folder of ego-vehicle masks per camera (255 = valid), or VFDepth's folder of mask "
    "sets "
    "with mask_idx_dict.pkl.",
)
@click.option(
    "--root-var",
    default=None,
    metavar="NAME[=DIR]",
    help="Write image_root as ${NAME:-DIR}/<scene> so the environment variable NAME can "
    "relocate the data (DIR defaults to the dataset root).",
)
@click.option(
    "--scenes",
    default=None,
    metavar="NAME,...",
    help="nuScenes: convert only these scenes (comma-separated names, e.g. scene-0061).",
)
@click.option(
    "--version",
    "nusc_version",
    default="v1.0-trainval",
    show_default=True,
    help="nuScenes: the table folder under SRC (v1.0-mini, v1.0-trainval, ...).",
)
@click.option(
    "--min-translation",
    type=FiniteRange(0),
    default=0.0,
    show_default=True,
    help="nuScenes: drop frames whose ego moved less than this (m) since the last kept one.",
)
@click.option(
    "--overwrite",
    is_flag=True,
    help="Replace manifests in OUT that sfm-pseudo did not write or that were edited since.",
)
@handles_errors
def convert_cmd(
    dataset, src, out, split, masks, root_var, scenes, nusc_version, min_translation, overwrite
):
    """Write one manifest per scene of a dataset into OUT.

    \b
    SRC for ddad: a DGP scene dataset JSON (scene_dataset_v1.0.json), the folder holding it,
                  or one scene folder (scene_<hash>.json with calibration/).
    SRC for nuscenes: the dataset root holding samples/, sweeps/ and the VERSION table folder.
    SRC for pandaset: one sequence folder (camera/, lidar/) or a folder of them (needs pandas).
    """
    notes: list[str] = []
    if dataset == "ddad":
        from sfm_pseudo.adapters.ddad import convert_ddad

        paths = convert_ddad(
            src, out, split=split, masks=masks, root_var=root_var, notes=notes, overwrite=overwrite
        )
    elif dataset == "pandaset":
        from sfm_pseudo.adapters.pandaset import convert_pandaset

        paths = convert_pandaset(src, out, root_var=root_var, notes=notes, overwrite=overwrite)
    else:
        from sfm_pseudo.adapters.nuscenes import convert_nuscenes

        paths = convert_nuscenes(
            src,
            out,
            version=nusc_version,
            split=split,
            root_var=root_var,
            scenes=scenes.split(",") if scenes else None,
            min_translation=min_translation,
            notes=notes,
            overwrite=overwrite,
        )
    for note in notes:
        click.echo(f"note: {note}", err=True)
    click.echo(f"convert {dataset}: wrote {len(paths)} manifests to {out}")


def _train_options(fn):
    opt = functools.partial(config_option, presets=TRAIN)
    for o in reversed(
        [
            opt("--epochs", field="epochs", type=click.IntRange(1), help="Epochs."),
            opt(
                "--batch-size",
                field="batch_size",
                type=click.IntRange(1),
                help="Frames (all cameras) per step, all processes.",
            ),
            opt("--lr", field="lr", type=FiniteRange(0, min_open=True), help="Adam learning rate."),
            opt(
                "--size",
                field=("model.width", "model.height"),
                type=ImageSize(),
                sep="x",
                help="Training size, multiples of 32.",
            ),
            opt(
                "--encoder-depth",
                field=("model.encoder_depth", "model.pose_encoder_depth"),
                sep="/",
                type=Both(click.Choice(["18", "34"]), cast=int),
                help="ResNet depth of both encoders.",
            ),
            opt(
                "--precision",
                field="model.precision",
                type=click.Choice(["fp32", "bf16"]),
                help="bf16 autocast (docs/training.md).",
            ),
            opt("--device", field="device", help="torch device: cpu, cuda, cuda:1."),
            opt(
                "--seed",
                field="seed",
                type=click.IntRange(0),
                help="Seed (CPU runs are deterministic).",
            ),
            opt(
                "--workers",
                field="num_workers",
                type=click.IntRange(0),
                help="DataLoader worker processes.",
            ),
            opt(
                "--save-every",
                field="save_every",
                type=click.IntRange(1),
                help="Epochs between checkpoints.",
            ),
            opt(
                "--tensorboard",
                field="tensorboard",
                is_flag=True,
                flag_value=True,
                help="Also write RUN/tensorboard/.",
            ),
            opt(
                "--keep-checkpoints",
                field="keep_checkpoints",
                type=click.IntRange(0),
                help="Newest K epoch checkpoints kept, 0 = all.",
            ),
            opt(
                "--encoder-weights",
                field="encoder_weights",
                type=click.Path(exists=True, dir_okay=False),
                help="Local ImageNet ResNet weights (.pth).",
                none="random init",
            ),
        ]
    ):
        fn = o(fn)
    return fn


@main.command("train")
@click.option(
    "--stage",
    type=click.Choice(["pretrain", "finetune"]),
    required=True,
    help="pretrain on pseudo depths, or finetune from --init.",
)
@click.option(
    "--manifests",
    multiple=True,
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="Scene manifests (repeat the option).",
)
@click.option(
    "--pseudo",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="The folder triangulate wrote (needed to pretrain).",
)
@click.option(
    "--run",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Run folder; a rerun resumes.",
)
@click.option(
    "--init",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Checkpoint to start from (its network is the default).",
)
@click.option(
    "--preset",
    type=click.Choice(list(TRAIN)),
    default=None,
    help="recipe (SurroundDepth's), or metric (docs/training.md).",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="JSON of TrainConfig fields, over the preset.",
)
@click.option(
    "--set",
    "sets",
    multiple=True,
    metavar="FIELD=VALUE",
    help="Any TrainConfig field, e.g. model.cvt_depth=4.",
)
@_train_options
@click.pass_context
@handles_errors
def train_cmd(ctx, stage, manifests, pseudo, run, init, preset, config_file, sets, **_):
    """Pretrain or finetune the surround depth network; checkpoints go to RUN/checkpoints/.

    More than one GPU or machine: start it with torchrun, e.g. `torchrun --nproc_per_node 8 --
    .venv/bin/sfm-pseudo train ...` (the `--` keeps torchrun off train's --run; gloo on the
    CPU, NCCL with --device cuda); --batch-size is the global batch, rank 0 writes RUN.
    """
    import dataclasses

    from depth_train.train import Trainer

    # preset, --init's network, --config; then configure: the options, then each --set, once
    base = compose_train_config(preset=preset, init=init, config_file=config_file)
    cfg = dataclasses.replace(configure(ctx, {"cfg": base})["cfg"], stage=stage)
    trainer = Trainer(cfg, list(manifests), pseudo_dir=pseudo, run=run, init=init)
    if stage == "finetune" and init is None and trainer.epoch == 0:
        click.echo(
            "warning: finetuning without --init starts from random weights (the recipe finetunes a "
            "pretrained checkpoint: --init RUN/checkpoints/last.pt)",
            err=True,
        )
    elif trainer.initialised_from == "random":
        click.echo(
            "note: training from random init: the recipe starts both encoders from ImageNet "
            "weights "
            f"(--encoder-weights resnet{cfg.model.encoder_depth}-*.pth, a local torchvision file)",
            err=True,
        )
    history = trainer.train()
    if not trainer.dist.is_main:
        return
    if not history:  # a finished run, rerun: nothing to train, nothing to report of it
        click.echo(
            f"train {stage}: already at epoch {trainer.epoch} of {cfg.epochs}, nothing to do "
            f"(--epochs N to extend it); checkpoints in {run / 'checkpoints'}"
        )
        return
    click.echo(
        f"train {stage}: {trainer.epoch} epochs; last epoch "
        + ", ".join(f"{k} {v:.4f}" for k, v in history[-1].items() if k != "epoch")
        + f"; checkpoints in {run / 'checkpoints'}"
    )


_checkpoint_option = click.option(
    "--checkpoint",
    required=True,
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="A checkpoint written by train.",
)


@main.command("predict")
@click.argument(
    "manifests", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path)
)
@_checkpoint_option
@click.option(
    "--out",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Output folder: OUT/<scene>/<frame>/<camera>.npy (m), _depth.png (m x 256), _color.png.",
)
@click.option(
    "--ply",
    is_flag=True,
    help="Also each frame's surround point cloud in the rig frame (surround.ply).",
)
@click.option(
    "--batch-size",
    type=click.IntRange(1),
    default=4,
    show_default=True,
    help="Frames per forward pass.",
)
@click.option(
    "--device", default="cpu", show_default=True, help="torch device, e.g. cpu, cuda or cuda:1."
)
@click.option(
    "--overwrite",
    is_flag=True,
    help="Replace files in OUT that predict did not write or that were edited.",
)
@handles_errors
def predict_cmd(manifests, checkpoint, out, ply, batch_size, device, overwrite):
    """Metric depth of every image of the manifests' frames from a trained checkpoint."""
    from depth_train.predict import predict_checkpoint

    report = predict_checkpoint(
        checkpoint,
        list(manifests),
        out,
        batch_size=batch_size,
        ply=ply,
        device=device,
        overwrite=overwrite,
    )
    frames = sum(s["frames"] for s in report["scenes"].values())
    images = sum(s["images"] for s in report["scenes"].values())
    scenes = len(report["scenes"])
    click.echo(
        f"predict: {frames} frames, {images} images of {scenes} scene{'s' * (scenes != 1)} in "
        f"{report['seconds']:.1f}s; depth in {out}, report {out / 'predict_report.json'}"
    )


def compose_train_config(
    *,
    preset: str | None,
    init: Path | None = None,
    config_file: Path | None = None,
    sets: tuple[str, ...] = (),
) -> TrainConfig:
    """The run's config before its options: the preset (recipe by default), with --init the
    network of the checkpoint, then the --config file's fields, then each --set."""
    import dataclasses

    from depth_train.train import checkpoint_config

    cfg = TRAIN[preset or "recipe"]
    # the network of the checkpoint, unless the file, --set or options change it
    if init is not None:
        cfg = dataclasses.replace(cfg, model=checkpoint_config(init).model)
    if config_file is not None:
        cfg = TrainConfig.from_file(config_file, cfg)
    if sets:
        try:
            cfg = TrainConfig.from_dict(assignments(sets), cfg)
        except ValueError as exc:
            raise InputError("--set", " ".join(sets), str(exc)) from None
    return cfg


@main.command("evaluate")
@_checkpoint_option
@click.option(
    "--manifests",
    multiple=True,
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="Scenes to evaluate on (dense GT or LiDAR from the manifest).",
)
@click.option(
    "--median-scaling",
    is_flag=True,
    help="Scale each prediction by median(GT) / median(pred) first.",
)
@click.option(
    "--max-depth",
    type=FiniteRange(0, min_open=True),
    default=200.0,
    show_default=True,
    help="Depth cap of the ground truth (200 m for DDAD, 80 m for nuScenes).",
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="JSON report path [beside the checkpoint: <name>_eval.json].",
)
@handles_errors
def evaluate_cmd(checkpoint, manifests, median_scaling, max_depth, out):
    """Depth metrics of a checkpoint, scale-aware or median-scaled, per camera and averaged."""
    from depth_train.evaluate import METRICS, evaluate_checkpoint

    report, out = evaluate_checkpoint(
        checkpoint, list(manifests), median_scaling=median_scaling, max_depth=max_depth, out=out
    )
    click.echo(f"{'camera':<20}" + "".join(f"{k:>10}" for k in METRICS))
    for name, row in list(report["cameras"].items()) + [("mean", report["mean"])]:
        click.echo(f"{name:<20}" + "".join(f"{row[k]:>10.4f}" for k in METRICS))
    cons = report["consistency"]["mean"]
    click.echo(
        f"evaluate: {report['images']} images, median scale ratio pred/GT "
        f"{report['scale_ratio_median']:.3f}, "
        f"multi-view consistency abs rel {cons.get('abs_rel', float('nan')):.4f}; report {out}"
    )


if __name__ == "__main__":
    main()
