"""The training commands: `train`, `predict`, `evaluate` (click commands; cli.py adds them to
`sfm-pseudo`), and `compose_train_config`, the run's config before its options."""

from __future__ import annotations

import functools
from pathlib import Path

import click

from depth_train.config import PRESETS as TRAIN  # (recipe, the default; metric)
from depth_train.config import TrainConfig
from sfm_pseudo.errors import InputError
from sfm_pseudo.options import (
    Both,
    FiniteRange,
    ImageSize,
    assignments,
    config_option,
    configure,
    handles_errors,
    stacked,
)

_train_option = functools.partial(config_option, presets=TRAIN)
_train_options = stacked(
    _train_option("--epochs", field="epochs", type=click.IntRange(1), help="Epochs."),
    _train_option(
        "--batch-size",
        field="batch_size",
        type=click.IntRange(1),
        help="Frames (all cameras) per step, all processes.",
    ),
    _train_option(
        "--lr", field="lr", type=FiniteRange(0, min_open=True), help="Adam learning rate."
    ),
    _train_option(
        "--size",
        field=("model.width", "model.height"),
        type=ImageSize(),
        sep="x",
        help="Training size, multiples of 32.",
    ),
    _train_option(
        "--encoder-depth",
        field=("model.encoder_depth", "model.pose_encoder_depth"),
        sep="/",
        type=Both(click.Choice(["18", "34"]), cast=int),
        help="ResNet depth of both encoders.",
    ),
    _train_option(
        "--precision",
        field="model.precision",
        type=click.Choice(["fp32", "bf16"]),
        help="bf16 autocast (docs/training.md).",
    ),
    _train_option("--device", field="device", help="torch device: cpu, cuda, cuda:1."),
    _train_option(
        "--seed",
        field="seed",
        type=click.IntRange(0),
        help="Seed (CPU runs are deterministic).",
    ),
    _train_option(
        "--workers",
        field="num_workers",
        type=click.IntRange(0),
        help="DataLoader worker processes.",
    ),
    _train_option(
        "--save-every",
        field="save_every",
        type=click.IntRange(1),
        help="Epochs between checkpoints.",
    ),
    _train_option(
        "--tensorboard",
        field="tensorboard",
        is_flag=True,
        flag_value=True,
        help="Also write RUN/tensorboard/.",
    ),
    _train_option(
        "--keep-checkpoints",
        field="keep_checkpoints",
        type=click.IntRange(0),
        help="Newest K epoch checkpoints kept, 0 = all.",
    ),
    _train_option(
        "--encoder-weights",
        field="encoder_weights",
        type=click.Path(exists=True, dir_okay=False),
        help="Local ImageNet ResNet weights (.pth).",
        none="random init",
    ),
)


@click.command("train")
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


@click.command("predict")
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

    from depth_train.checkpoints import checkpoint_config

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


@click.command("evaluate")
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
