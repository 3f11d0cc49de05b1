"""The options of a model and of a training run, as frozen dataclasses (no torch import: the
CLI builds its options from these, and a run's config.json is `TrainConfig.to_dict()`).

The defaults are SurroundDepth's recipe (weiyithu/SurroundDepth: options.py and the DDAD
configs): ResNet-34 encoders, depth scaled by the focal length, the loss weights below, Adam
1e-4 decayed x0.1 after 15 of 20 epochs. Departures from it are options, off by default.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

from sfm_pseudo.errors import InputError

PRECISIONS = ("fp32", "bf16")


@dataclass(frozen=True)
class ModelConfig:
    """The depth and pose networks (SurroundDepth's, docs/training.md).

    Args:
        num_views: cameras of the rig, one image each per sample.
        height: input height, px, a multiple of 32 and >= 64.
        width: input width, px, a multiple of 32 and >= 64.
        encoder_depth: ResNet depth of the depth encoder, 18 or 34 (the recipe: 34, ImageNet
            weights via TrainConfig.encoder_weights).
        cvt: the cross-view transformer over the tokens of all views at each level.
        cvt_levels: the encoder levels (0-4) that get one.
        cvt_depth: transformer blocks per level (the paper's 8).
        cvt_head_dim: channels per attention head (heads = channels / this; ViT's 64).
        cvt_grid: the token grid (rows, columns); None = the 1/32 grid of the input.
        min_depth: the nearest depth the head can output, m.
        max_depth: the farthest, m.
        focal_scale: depth *= fx' / focal_scale, fx' the focal length at a 640 px wide input
            (the recipe's 500 px at its 640x384): cameras of other focal lengths share one
            disparity-to-depth map, and the range does not change with the training size;
            None = no focal scaling.
        init_depth: None = the recipe's start (disparity 0.5, a fraction of a metre); a depth in
            m = start from it everywhere (a departure: the disparity bias is set so).
        precision: "fp32" or "bf16" (autocast of the convolutions and attention; heads in fp32).
        joint_pose: one rig motion from all views, each camera's pose P_i = T_i^-1 P T_i (the
            paper); False: a pose per camera.
        pose_encoder_depth: ResNet depth of the pose encoder, 18 or 34.
        scales: the decoder's output scales (0: full size ... 3: 1/8) that the losses use.
    """

    num_views: int = 6
    height: int = 384
    width: int = 640
    encoder_depth: int = 34
    cvt: bool = True
    cvt_levels: tuple[int, ...] = (0, 1, 2, 3, 4)
    cvt_depth: int = 8
    cvt_head_dim: int = 64
    cvt_grid: tuple[int, int] | None = None
    min_depth: float = 0.1
    max_depth: float = 200.0
    focal_scale: float | None = 500.0
    init_depth: float | None = None
    precision: str = "fp32"
    joint_pose: bool = True
    pose_encoder_depth: int = 34
    scales: tuple[int, ...] = field(default=(0, 1, 2, 3))

    def __post_init__(self):
        if self.height % 32 or self.width % 32:
            raise ValueError(f"image size {self.width}x{self.height} must be a multiple of 32")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got '{self.precision}'")
        _check(
            self,
            {
                "height": (self.height >= MIN_SIZE, f">= {MIN_SIZE}"),
                "width": (self.width >= MIN_SIZE, f">= {MIN_SIZE}"),
                "num_views": (self.num_views >= 1, ">= 1"),
                "encoder_depth": (self.encoder_depth in ENCODER_DEPTHS, "18 or 34"),
                "pose_encoder_depth": (self.pose_encoder_depth in ENCODER_DEPTHS, "18 or 34"),
                "cvt_depth": (self.cvt_depth >= 1, ">= 1"),
                "cvt_head_dim": (self.cvt_head_dim >= 1, ">= 1"),
                "cvt_levels": (
                    _distinct_in(self.cvt_levels, range(5), empty=True),
                    "distinct levels of 0-4",
                ),
                "cvt_grid": (
                    self.cvt_grid is None
                    or (len(self.cvt_grid) == 2 and all(_int(g) and g >= 1 for g in self.cvt_grid)),
                    "null or two integers >= 1",
                ),
                "scales": (
                    _distinct_in(self.scales, range(4)) and 0 in self.scales,
                    "distinct scales of 0-3, with 0",
                ),
                "min_depth": (_finite(self.min_depth) and self.min_depth > 0, "finite and > 0"),
                "max_depth": (
                    _finite(self.max_depth) and self.max_depth > self.min_depth,
                    "finite and > min_depth",
                ),
                "focal_scale": (
                    self.focal_scale is None
                    or (_finite(self.focal_scale) and self.focal_scale > 0),
                    "null or finite and > 0",
                ),
                "init_depth": (
                    self.init_depth is None
                    or (
                        _finite(self.init_depth)
                        and self.min_depth < self.init_depth < self.max_depth
                    ),
                    "null or between min_depth and max_depth",
                ),
            },
        )

    @property
    def grid(self) -> tuple[int, int]:
        return self.cvt_grid or (self.height // 32, self.width // 32)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        d = dict(d)
        for k in ("cvt_levels", "scales", "cvt_grid"):
            if d.get(k) is not None:
                d[k] = tuple(d[k])
        return cls(**d)


STAGES = ("pretrain", "finetune")
SPATIAL_NORMS = ("all", "valid")
ENCODER_DEPTHS = (18, 34)
MIN_SIZE = 64  # pixels: the encoder's deepest features are 1/32 of the input, and need 2 x 2


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _distinct_in(values, allowed, *, empty: bool = False) -> bool:
    return (
        (empty or len(values) > 0)
        and all(_int(v) and v in allowed for v in values)
        and len(set(values)) == len(values)
    )


def _check(cfg, checks: dict[str, tuple[bool, str]]) -> None:
    """ValueError naming the first field whose check fails, and the rule: the dataclasses
    validate themselves, so the CLI's options and a --config file meet the same rules."""
    for name, (ok, rule) in checks.items():
        if not ok:
            raise ValueError(f"{name}: {getattr(cfg, name)!r} is out of range (must be {rule})")


@dataclass(frozen=True)
class TrainConfig:
    """One training stage (docs/training.md): the recipe's defaults, departures off.

    Each loss is computed at every scale (depth upsampled to the input size) and averaged over
    the scales. pretrain: temporal + pseudo_weight x pseudo-depth L1 + smoothness; finetune:
    temporal + spatial_weight x spatial + smoothness.

    Args:
        stage: "pretrain" (on the pseudo depths) or "finetune" (photometric).
        epochs: passes over the training samples.
        batch_size: samples (each all views of a frame) per step, per process.
        lr: Adam's learning rate.
        lr_step: epochs between learning-rate decays (x lr_gamma).
        lr_gamma: the decay, in (0, 1].
        warmup_steps: > 0: the learning rate ramps up linearly over the first steps (a
            departure).
        seed: weights, sample order and augmentation.
        device: "cpu", "cuda", "cuda:1", ...
        num_workers: data-loading processes (0: in the training process).
        pseudo_weight: the pseudo-depth L1 in pretraining.
        finetune_pseudo_weight: > 0: finetuning keeps this x the pseudo-depth term (a
            departure).
        finetune_pseudo_shape: the kept term compares only the shape (log depth up to each
            image's scale, losses.shape_depth_loss), so the photometric losses set the scale.
        sigma_weighting: weight each pseudo point by 1 / its triangulation sigma (a departure).
        inlier_weighting: weight each pseudo point by its inlier_prob (sfm_pseudo.inlier: its
            chance of being right, from its sigma and its neighbours' depths; a departure).
        spatial_weight: the spatial (neighbour camera) photometric loss in finetuning.
        spatial_norm: "all" (the recipe's mean over all pixels) or "valid" (over the overlap; a
            departure).
        temporal_weight: the temporal (t-1, t+1) photometric loss.
        jitter: probability of a colour jitter of the networks' input (never of the loss
            images).
        gt_poses: temporal warps with the manifest's world poses, not the pose network (an
            oracle).
        encoder_weights: a torchvision ResNet state-dict file for both encoders; None = random
            init. Nothing is downloaded.
        track_weight: > 0: supervise the motion with the pseudo points' temporal tracks (a
            departure).
        init_depth_from_pseudo: start an untrained depth head at the training frames' median
            pseudo depth instead of the recipe's disparity 0.5, from which some seeds never
            climb (a departure).
        velocity_weight: > 0: supervise the predicted camera travel with the world poses
            (PackNet-SfM's velocity loss; not in SurroundDepth's recipe).
        save_every: epochs between checkpoints (the last epoch is always saved).
        keep_checkpoints: > 0: only the newest epoch checkpoints are kept (each holds the
            optimizer).
        sync_bn: under torchrun, batch-norm statistics over the global batch (CUDA only).
        tensorboard: write RUN/tensorboard/: losses and diagnostics every log_every steps,
            depth images every epoch.
        log_every: steps between TensorBoard scalars.
        model: the networks (ModelConfig).
    """

    stage: str = "pretrain"
    epochs: int = 20
    batch_size: int = 1
    lr: float = 1e-4
    lr_step: int = 15
    lr_gamma: float = 0.1
    warmup_steps: int = 0
    seed: int = 0
    device: str = "cpu"
    num_workers: int = 0
    pseudo_weight: float = 0.1
    finetune_pseudo_weight: float = 0.0
    finetune_pseudo_shape: bool = False
    sigma_weighting: bool = False
    inlier_weighting: bool = False
    spatial_weight: float = 0.075
    spatial_norm: str = "all"
    temporal_weight: float = 1.0
    jitter: float = 0.5
    gt_poses: bool = False
    encoder_weights: str | None = None
    track_weight: float = 0.0
    init_depth_from_pseudo: bool = False
    velocity_weight: float = 0.0
    save_every: int = 1
    keep_checkpoints: int = 0
    sync_bn: bool = False
    tensorboard: bool = False
    log_every: int = 10
    model: ModelConfig = field(default_factory=lambda: ModelConfig(height=192, width=320))

    def __post_init__(self):
        if self.stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got '{self.stage}'")
        if self.spatial_norm not in SPATIAL_NORMS:
            raise ValueError(
                f"spatial_norm must be one of {SPATIAL_NORMS}, got '{self.spatial_norm}'"
            )
        if not 0 <= self.jitter <= 1:
            raise ValueError(f"jitter is a probability, got {self.jitter}")
        weights = (
            "pseudo_weight",
            "finetune_pseudo_weight",
            "spatial_weight",
            "temporal_weight",
            "track_weight",
            "velocity_weight",
        )
        _check(
            self,
            {
                "epochs": (self.epochs >= 1, ">= 1"),
                "batch_size": (self.batch_size >= 1, ">= 1"),
                "lr": (_finite(self.lr) and self.lr > 0, "finite and > 0"),
                "lr_step": (self.lr_step >= 1, ">= 1"),
                "lr_gamma": (_finite(self.lr_gamma) and 0 < self.lr_gamma <= 1, "in (0, 1]"),
                "warmup_steps": (self.warmup_steps >= 0, ">= 0"),
                "seed": (self.seed >= 0, ">= 0"),
                "num_workers": (self.num_workers >= 0, ">= 0"),
                "save_every": (self.save_every >= 1, ">= 1"),
                "keep_checkpoints": (self.keep_checkpoints >= 0, ">= 0"),
                "log_every": (self.log_every >= 1, ">= 1"),
                **{
                    w: (_finite(getattr(self, w)) and getattr(self, w) >= 0, "finite and >= 0")
                    for w in weights
                },
            },
        )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_file(cls, path: Path, base: "TrainConfig | None" = None) -> "TrainConfig":
        """From a JSON file of TrainConfig fields (`--config`), over `base` (default: the
        defaults); InputError naming the file and the field."""
        from sfm_pseudo.manifest_doc import DuplicateKey, unique_keys

        try:
            doc = json.loads(Path(path).read_text(), object_pairs_hook=unique_keys)
            return cls.from_dict(doc, base)
        except DuplicateKey as exc:
            raise InputError(path, exc.args[0], "set twice in one object: say it once") from None
        except OSError as exc:
            raise InputError(path, "", f"cannot read it ({exc.strerror or exc})") from None
        except ValueError as exc:  # JSONDecodeError is one
            raise InputError(path, "", f"not a train config ({exc})") from None

    @classmethod
    def from_dict(cls, d: dict, base: "TrainConfig | None" = None) -> "TrainConfig":
        """From a run's config.json, or any subset of its fields over `base` (default: the
        defaults; a preset, say): ValueError naming the field that is unknown, of the wrong type
        or out of range. The pipeline's parser (sfm_pseudo.options.apply_assignments)."""
        from sfm_pseudo.options import apply_assignments

        return apply_assignments(base if base is not None else cls(), d)


# The named starting points of a run, for the CLI's --preset and for Python users alike.
# recipe = SurroundDepth's, faithfully; metric = the departures that keep and improve the scale in
# benchmarks/bench_training_recipe.py (the pose supervised by the pseudo tracks, a warm-up, a start
# at the pseudo depths, finetuning that keeps the pseudo depths' shape but not their scale).
PRESETS = {
    "recipe": TrainConfig(),
    "metric": TrainConfig(
        track_weight=10.0,
        warmup_steps=100,
        init_depth_from_pseudo=True,
        finetune_pseudo_weight=0.5,
        finetune_pseudo_shape=True,
    ),
}
