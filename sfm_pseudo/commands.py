"""The commands that make and move scenes: `make-synthetic`, `convert`, `export-colmap`,
`undistort` (click commands; cli.py adds them to `sfm-pseudo`). Each parses its options and
calls the library; the libraries are imported inside, so that --help stays quick."""

from __future__ import annotations

from pathlib import Path

import click

from sfm_pseudo.options import (
    MIN_SCENE_SIDE,
    FiniteRange,
    ImageSize,
    LensModel,
    handles_errors,
)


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


@click.command("make-synthetic")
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
    "--readout-ms",
    type=FiniteRange(0, 100),
    default=0.0,
    show_default=True,
    help="A rolling shutter: each camera reads its rows out over this many ms (pinholes).",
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
    "--passing-speed",
    type=FiniteRange(-10, 10),
    default=0.0,
    show_default=True,
    metavar="M",
    help="A car in the next lane, beside the rig at the first frame, drives M m a frame (the "
    "rig drives 1): an object that moves.",
)
@click.option(
    "--repeated-m",
    type=FiniteRange(0, 100),
    default=0.0,
    show_default=True,
    metavar="M",
    help="The left facades wear one pattern repeating every M m along the street (look-alikes).",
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
    readout_ms,
    miscalib_seed,
    distortion,
    hfov,
    passing_speed,
    repeated_m,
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
    if miscalib or pixel_noise or gain or trigger_ms or readout_ms:
        if readout_ms and distortion is not None:
            raise click.UsageError("--readout-ms: a rolling shutter is rendered for pinholes only")
        errors = Miscalibration(
            rotation_deg=miscalib,
            noise=pixel_noise,
            gain=gain,
            trigger_ms=trigger_ms,
            readout_ms=readout_ms,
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
        passing_speed=passing_speed,
        repeated_m=repeated_m,
    )
    click.echo(
        f"wrote {path} ({cameras} cameras x {frames} frames at {size[0]}x{size[1]})"
        + ("; calibration and capture errors in truth.json" if errors else "")
    )


@click.command("export-colmap")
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


@click.command("undistort")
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


@click.command("convert")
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
