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
              help="Rig size: 2 = front/front-left pair (golden tests), 6 = DDAD/nuScenes-like "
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


def _not_yet(name: str, issue: str):
    @main.command(name, context_settings={"ignore_unknown_options": True, "allow_extra_args": True},
                  help=f"(not yet available: {issue})", add_help_option=True)
    def cmd():
        click.echo(f"error: '{name}' is not yet available ({issue})", err=True)
        sys.exit(2)

    return cmd


for _name, _issue in [("convert", "dataset adapters"), ("extract-matches", "matching stage"),
                      ("triangulate", "triangulation stage"), ("evaluate-pseudo", "pseudo-depth scoring"),
                      ("train", "depth_train training"), ("evaluate", "depth_train evaluation")]:
    _not_yet(_name, _issue)


if __name__ == "__main__":
    main()
