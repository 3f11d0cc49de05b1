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

from depth_train.commands import evaluate_cmd, predict_cmd, train_cmd
from sfm_pseudo import __version__  # noqa: E402
from sfm_pseudo.commands import convert_cmd, export_colmap_cmd, make_synthetic_cmd, undistort_cmd
from sfm_pseudo.config import EXTRACT_PRESETS, TRIANGULATE_PRESETS, CalibrateConfig, EvalConfig
from sfm_pseudo.options import (
    MIN_SCENE_SIDE,
    FiniteRange,
    ImageSize,
    config_option,
    config_options,
    configure,
    handles_errors,
    set_option,
    stacked,
)

# default first
EXTRACT = {"overlap": EXTRACT_PRESETS["overlap"], "paper": EXTRACT_PRESETS["paper"]}
TRIANGULATE = {"default": TRIANGULATE_PRESETS["default"], "paper": TRIANGULATE_PRESETS["paper"]}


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


_RUN_OPTIONS = stacked(  # how the scenes run: one decorator for every per-scene verb
    click.option(
        "--backend",
        type=click.Choice(["loky", "dask", "ray"]),
        default="loky",
        show_default=True,
        help="Where scenes run (docs/cluster.md).",
    ),
    click.option("--scheduler", metavar="ADDR", help="A running dask scheduler or ray cluster."),
    click.option(
        "--timeout",
        type=FiniteRange(0, min_open=True),
        metavar="SECONDS",
        help="Fail a scene that takes longer [no limit].",
    ),
    click.option("--overwrite", is_flag=True, help="Redo scenes whose output is current."),
    click.option("--strict-paths", is_flag=True, help="Refuse paths outside each image_root."),
)
_SCENES = stacked(
    click.argument(
        "manifests", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path)
    ),
    click.option(
        "--out",
        required=True,
        type=click.Path(file_okay=False, path_type=Path),
        help="Output folder (OUT/<scene>/).",
    ),
    click.option(
        "-j", "--jobs", type=click.IntRange(1), default=None, help="Scenes in parallel [all cores]."
    ),
)


def _scene_options(fn=None, *, cluster: bool = True):
    """The manifests, --out, -j and how the scenes run (cluster: also backend, scheduler,
    timeout, overwrite and strict paths)."""
    if fn is None:
        return functools.partial(_scene_options, cluster=cluster)
    return _SCENES(_RUN_OPTIONS(fn) if cluster else fn)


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


_extract_options = config_options(
    EXTRACT,
    {
        "--features backend_features": (
            "sift.backend",
            click.Choice(["opencv", "colmap"]),
            "SIFT implementation.",
        ),
        "--max-features": ("sift.max_features", click.IntRange(0), "Keypoints per image, 0 = all."),
        "--scale": (
            "sift.scale",
            FiniteRange(0, 1, min_open=True),
            "Working resolution, fraction of the image.",
        ),
        "--gamma": (
            "match.gamma",
            FiniteRange(0, min_open=True),
            "Epipolar gate of the stored inlier flags, px.",
        ),
        "--guided-band": (
            "match.guided_band",
            FiniteRange(0),
            "Match within PX of the epipolar line; 0 = unguided.",
            {"metavar": "PX"},
        ),
        "--temporal/--no-temporal": (
            "temporal",
            None,
            "Match each camera with itself in the next frames (temporal_window, 2).",
        ),
        "--motion/--no-motion": (
            "motion",
            None,
            "With temporal: whole images, for motion stereo points.",
        ),
        "--cross-time/--no-cross-time": (
            "cross_time",
            None,
            "With motion: each pair also across frames (i at t, i+1 at t+1).",
        ),
        "--device": ("device", str, "Torch device of the matching: cpu, cuda, cuda:N."),
    },
)


def _preset_option(presets: dict, help: str):
    """--preset: one of `presets` (the first is the default)."""
    first = next(iter(presets))
    return click.option(
        "--preset", type=click.Choice(list(presets)), default=first, show_default=True, help=help
    )


@main.command("extract-matches")
@_scene_options
@_preset_option(EXTRACT, "overlap, or SurroundDepth's thirds; [a; paper: b] below.")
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
@click.option(
    "--rig",
    metavar="NAME",
    default=None,
    help="Pool the scenes (one rig) into OUT/NAME.calibration.json.",
)
@click.pass_context
@handles_errors
def calibrate_cmd(ctx, **params):
    """Correct each camera's rotation from the scene's own matches -> OUT/<scene>/calibration.json.

    A robust bundle adjustment over all spatial and temporal tracks of the scene: world poses
    and camera centres fixed (they carry the metric scale), 3D points free. triangulate runs
    this itself when the file is missing or stale; run it alone to inspect the rig. With
    --rig, one fit over every scene of one rig, for triangulate --calibration.
    """
    cfg = configure(ctx, {"calibration": CalibrateConfig()})["calibration"]
    if params["rig"] is None:
        return _run("calibrate", params, cfg)
    from sfm_pseudo.calibration.rig import rig_summary
    from sfm_pseudo.run import RunOptions, run_rig_calibration

    opts = RunOptions(overwrite=params["overwrite"], strict_paths=params["strict_paths"])
    status, path, summary = run_rig_calibration(
        params["manifests"], params["out"], cfg, params["rig"], opts
    )
    click.echo(rig_summary(status, path, summary))


_triangulate_options = config_options(
    TRIANGULATE,
    {
        "--calibrate/--no-calibrate calibrate": (
            "calibrate",
            None,
            "Calibrate the rig's rotations first.",
        ),
        "--tracks/--no-tracks": ("tracks", None, "Multi-view tracks, or each pair alone."),
        "--gamma": (
            "gamma",
            FiniteRange(0, min_open=True),
            "Fixed epipolar gate, px.",
            {"none": "adaptive"},
        ),
        "--depth-range": (
            ("min_depth", "max_depth"),
            FiniteRange(),
            "Depth range kept, metres.",
            {"nargs": 2, "metavar": "MIN MAX"},
        ),
        "--calibration": (
            "rig_calibration",
            click.Path(exists=True, dir_okay=False, resolve_path=True),  # for every worker
            "A rig's calibration (calibrate --rig) where the scene confirms none.",
            {"metavar": "FILE", "none": "none"},
        ),
    },
)


@main.command("triangulate")
@_scene_options
@_preset_option(TRIANGULATE, "default, or SurroundDepth's recipe; [a; paper: b] below.")
@_triangulate_options
@functools.partial(set_option, example="min_angle=0.5 or calibration.holdout=0.3")
@click.pass_context
@handles_errors
def triangulate_cmd(ctx, **params):
    """Metric sparse pseudo depths from OUT/<scene>/matches.h5 -> OUT/<scene>/pseudo_depth.h5."""
    cfgs = configure(ctx, {"cfg": TRIANGULATE[params["preset"]], "calibration": CalibrateConfig()})

    def which_calibration(outcome):  # with a rig's calibration: which one each scene used
        for r in outcome.results:
            used = r.stats.get("calibration", {}).get("used")
            if used:
                click.echo(f"{r.manifest}: calibration: {used['source']} ({used['why']})")
            if r.stats.get("timing", {}).get("applied"):
                click.echo(
                    f"{r.manifest}: timing: the time model's trigger offsets applied, the "
                    "rotations kept (its calibration.json says why)"
                )

    _run(
        "triangulate", params, cfgs["cfg"], calibration=cfgs["calibration"], after=which_calibration
    )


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


for _command in (
    make_synthetic_cmd,
    convert_cmd,
    export_colmap_cmd,
    undistort_cmd,
    train_cmd,
    predict_cmd,
    evaluate_cmd,
):
    main.add_command(_command)


if __name__ == "__main__":
    main()
