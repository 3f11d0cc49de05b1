"""Training stages: SfM pretraining and photometric finetuning (SurroundDepth's recipe).

- pretrain: sparse pseudo-depth loss (metric, from sfm-pseudo's caches) + temporal photometric
  loss with the joint pose network; this is where the network learns real-world scale;
- finetune: spatial (ring neighbours, known extrinsics) + temporal photometric, from a
  pretrained checkpoint (`init`). The seed paper found this better than training both at once.

Departures, off by default (config.TrainConfig): track_weight supervises the pose network with
the pseudo points' temporal tracks (the recipe's pose never becomes metric in short runs: its
photometric loss over the motion is a narrow basin on a plateau), warmup_steps ramps the
learning rate up (Adam's first steps throw a pretrained network off its scale), spatial_norm
"valid", velocity_weight, gt_poses (an oracle).

The run folder holds config.json (every option, written before training), history.json (the
mean losses of every epoch), history.png (their curves, at the end and every minute), tensorboard/
(with `tensorboard`) and checkpoints/epoch_NNN.pt + last.pt (model, optimiser,
scheduler, epoch; keep_checkpoints > 0 keeps the newest epochs only). A rerun with the same
config resumes from last.pt.

Under torchrun the same code trains data-parallel (DistributedDataParallel): `batch_size` is
the global batch, split evenly over the processes by a DistributedSampler (the one sampler
of single-process runs too, so both see the same global batches in the same order); rank 0
alone writes the run folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import pickle
import random
import re
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from sfm_pseudo import owned
from sfm_pseudo.atomic import (
    TEMP_JOURNAL,
    atomic_copy,
    atomic_path,
    is_temporary,
    remove_temporaries,
    write_json,
)
from sfm_pseudo.errors import InputError
from sfm_pseudo.lock import LOCK_NAME, output_lock

from .config import ModelConfig, TrainConfig
from .curves import save_history_plot
from .data import DataConfig, SurroundDataset
from .distributed import check_device, init_distributed
from .losses import (
    scale_ratio,
    shape_depth_loss,
    smoothness_loss,
    sparse_depth_loss,
    spatial_loss,
    temporal_loss,
    track_loss,
    translation_ratio,
    velocity_loss,
    warp,
)
from .networks import SurroundDepthModel
from .networks.model import FOCAL_REFERENCE_WIDTH


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    # = use_deterministic_algorithms(True, warn_only=True) without its import of torch._inductor
    # (for a compiler flag this package never uses); Adam's first step still imports
    # torch._dynamo, so a train command starts about 0.5 s sooner, not the import's 2.6 s
    torch.set_deterministic_debug_mode("warn")


class Trainer:
    """Methods named after the steps: process_batch -> compute_losses -> train_epoch -> save."""

    def __init__(
        self,
        cfg: TrainConfig,
        manifests: list[Path],
        *,
        pseudo_dir: Path | None,
        run: Path,
        init: Path | None = None,
    ):
        if cfg.stage == "pretrain" and pseudo_dir is None:
            raise InputError(
                "--pseudo", "", "pretraining needs the pseudo-depth caches (--pseudo DIR)"
            )
        if cfg.stage == "finetune" and cfg.finetune_pseudo_weight > 0 and pseudo_dir is None:
            raise InputError(
                "finetune_pseudo_weight",
                str(cfg.finetune_pseudo_weight),
                "needs the pseudo-depth caches (--pseudo DIR)",
            )
        check_run_folder(run)
        check_run_outputs(run, tensorboard=cfg.tensorboard)
        check_device(cfg.device)
        if cfg.tensorboard:
            check_tensorboard()
        self.dist = init_distributed(cfg.device)
        if cfg.batch_size % self.dist.world_size:
            raise InputError(
                "--batch-size",
                str(cfg.batch_size),
                f"the global batch does not split over {self.dist.world_size} processes",
            )
        seed_everything(cfg.seed)
        self.cfg, self.run = cfg, Path(run)
        self.device = self.dist.device(cfg.device)
        mc = cfg.model
        # Finetuning with --pseudo reads the pseudo depths too: not as a loss, as a scale
        # diagnostic.
        self.data = SurroundDataset(
            manifests,
            pseudo_dir=pseudo_dir,
            calibration_dir=pseudo_dir,
            cfg=DataConfig(height=mc.height, width=mc.width, jitter=cfg.jitter),
            seed=cfg.seed,
        )
        if len(self.data) == 0:
            raise InputError(
                "--manifests",
                "",
                "no training samples: a target frame needs a previous and a next "
                "frame, so every scene needs at least 3 frames",
            )
        views = ring_size(self.data.scenes, "--manifests")
        if views != mc.num_views:  # a new network takes the rig's cameras; a trained one cannot
            if init is not None or (self.run / "checkpoints" / "last.pt").is_file():
                raise InputError(
                    "--manifests",
                    "",
                    f"rings of {views} cameras; the network of the run or of --init "
                    f"takes {mc.num_views} views",
                )
            if mc.num_views != ModelConfig.num_views:  # set by the user: never replaced
                raise InputError(
                    "model.num_views",
                    str(mc.num_views),
                    f"the scenes' rings have {views} cameras: set it to {views} or leave it",
                )
            mc = dataclasses.replace(mc, num_views=views)
            self.cfg = cfg = dataclasses.replace(cfg, model=mc)
        if cfg.track_weight > 0 and not self.data.has_track_partners():
            raise InputError(
                "track_weight",
                str(cfg.track_weight),
                "needs pseudo depths with temporal tracks "
                "(--pseudo DIR of a triangulate run with tracks, on scenes of 3+ frames)",
            )
        if cfg.velocity_weight > 0 and not any(
            fr.world_from_camera(m.cameras[m.ring[0]]) is not None
            for m in self.data.scenes
            for fr in m.frames
        ):
            raise InputError(
                "velocity_weight",
                str(cfg.velocity_weight),
                "no scene has world poses to take the "
                "camera travel from (T_world_from_rig or T_world_from_cam)",
            )
        # --init has its weights
        if cfg.init_depth_from_pseudo and mc.init_depth is None and init is None:
            start = self.data.median_pseudo_depth(mc.focal_scale, FOCAL_REFERENCE_WIDTH)
            if start is None:
                raise InputError("init_depth_from_pseudo", "", "needs pseudo depths (--pseudo DIR)")
            # Only the untrained head: a resumed checkpoint loads its weights over it.
            mc = dataclasses.replace(mc, init_depth=start)
        self.model = SurroundDepthModel(mc).to(self.device)
        if cfg.sync_bn:
            if self.device.type != "cuda":
                raise InputError(
                    "sync_bn",
                    "",
                    "needs CUDA devices (torch's SyncBatchNorm has no CPU implementation)",
                )
            self.model = nn.SyncBatchNorm.convert_sync_batchnorm(self.model)
        # Fused Adam: one kernel for all parameters, 3x faster than the per-tensor loop on the
        # CPU (34 against 101 ms a step with ResNet-34: benchmarks/bench_networks.py).
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=cfg.lr, fused=self.device.type in ("cpu", "cuda")
        )
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, cfg.lr_step, cfg.lr_gamma)
        self.epoch = 0
        self.writer = None  # TensorBoard's, opened by train() on rank 0
        self.initialised_from = "resumed"
        if not self._resume():
            self.initialised_from = self._initialise(init)
        self.forward = _Forward(self.model)
        if self.dist.enabled:  # after loading: DDP starts every rank from rank 0's weights
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.forward = nn.parallel.DistributedDataParallel(self.forward, device_ids=ids)

    def _initialise(self, init: Path | None) -> str:
        """A new run's weights: --init's checkpoint, else the encoders' ImageNet weights
        (encoder_weights), else random. Returns which, for the CLI to say."""
        if init is not None:
            _load_weights(self.model, load_checkpoint(init), init)
            return f"checkpoint {init}"
        if self.cfg.encoder_weights is None:
            return "random"
        try:
            self.model.load_encoder_weights(self.cfg.encoder_weights)
        except (OSError, RuntimeError, ValueError, KeyError, pickle.UnpicklingError) as exc:
            raise InputError(
                "--encoder-weights",
                self.cfg.encoder_weights,
                f"not a torchvision ResNet-{self.cfg.model.encoder_depth} state dict "
                f"({str(exc).splitlines()[0][:160]})",
            ) from None
        return f"encoder weights {self.cfg.encoder_weights}"

    # -- steps ---------------------------------------------------------------------------

    def process_batch(self, batch: dict) -> dict:
        """Depth of every view at every scale (upsampled to full size, focal-scaled) and the
        temporal poses, from the jittered input; the losses use the clean images."""
        batch = {k: v.to(self.device) for k, v in batch.items()}
        disp, poses = self.forward(
            batch["images_aug"], batch["prev_aug"], batch["next_aug"], batch["rig_from_cam"]
        )
        # the oracle: the manifest's motion (the pose network's output goes unused)
        if self.cfg.gt_poses:
            poses = {"prev": batch["prev_from_cam"], "next": batch["next_from_cam"]}
        H, W = batch["images"].shape[-2:]
        depth = {
            s: self.model.depth(
                F.interpolate(d.flatten(0, 1), (H, W), mode="bilinear", align_corners=False).view(
                    *d.shape[:2], 1, H, W
                ),
                batch["K"],
            )
            for s, d in disp.items()
        }
        return {"batch": batch, "disp": disp, "depth": depth, "poses": poses}

    def compute_losses(self, out: dict) -> dict[str, torch.Tensor]:
        """The recipe's loss, scale by scale and averaged over the scales: temporal photometric +
        smoothness, plus pseudo_weight x the pseudo-depth L1 (pretrain) or spatial_weight x the
        spatial photometric loss (finetune). Departures: finetune_pseudo_weight keeps the
        pseudo-depth term in finetuning, track_weight and velocity_weight supervise the motion."""
        b, cfg = out["batch"], self.cfg
        flat = lambda x: x.flatten(0, 1)  # noqa: E731  (B, N, ...) -> (B*N, ...)
        target, K, masks = flat(b["images"]), flat(b["K"]), flat(b["masks"])
        pretrain = cfg.stage == "pretrain"
        pseudo_weight = cfg.pseudo_weight if pretrain else cfg.finetune_pseudo_weight
        # pretraining logs its pseudo term even at weight 0
        with_pseudo = pretrain or pseudo_weight > 0
        losses = {"temporal": 0.0, "smooth": 0.0}
        if with_pseudo:
            losses["pseudo"] = 0.0
        if not pretrain:
            losses["spatial"] = 0.0
        for s, depth in out["depth"].items():
            d = flat(depth)
            warped = [
                warp(flat(b[k]), d, K, K, flat(out["poses"][k]), padding="border")[0]
                for k in ("prev", "next")
            ]
            losses["temporal"] = losses["temporal"] + temporal_loss(
                target, warped, [flat(b["prev"]), flat(b["next"])], mask=masks
            )
            disp = flat(out["disp"][s])
            img = F.interpolate(target, disp.shape[-2:], mode="area")
            losses["smooth"] = losses["smooth"] + smoothness_loss(disp, img, s)
            if with_pseudo:
                weight = flat(b["pseudo_weight"])
                if cfg.sigma_weighting:
                    weight = weight / flat(b["pseudo_sigma"]).clamp_min(1e-3)
                term = (
                    shape_depth_loss
                    if cfg.finetune_pseudo_shape and not pretrain
                    else sparse_depth_loss
                )
                losses["pseudo"] = losses["pseudo"] + term(
                    d, flat(b["pseudo_uv"]), flat(b["pseudo_depth"]), weight
                )
            if not pretrain:
                losses["spatial"] = losses["spatial"] + self._spatial(out, s)
        n_scales = len(out["depth"])
        losses = {k: v / n_scales for k, v in losses.items()}
        total = cfg.temporal_weight * losses["temporal"] + losses["smooth"]
        if with_pseudo:
            total = total + pseudo_weight * losses["pseudo"]
        if not pretrain:
            total = total + cfg.spatial_weight * losses["spatial"]
        if cfg.track_weight > 0:
            losses["track"] = self._track(out)
            total = total + cfg.track_weight * losses["track"]
        if cfg.velocity_weight > 0:
            losses["velocity"] = velocity_loss(
                torch.stack([out["poses"]["prev"], out["poses"]["next"]], 1), b["travel"]
            )  # (B, 2, N, 4, 4) against (B, 2, N)
            total = total + cfg.velocity_weight * losses["velocity"]
        losses["total"] = total
        return losses

    @torch.no_grad()
    def diagnostics(self, out: dict, losses: dict) -> dict[str, float]:
        """What makes the scale visible while training (NaN where the data cannot say):
        scale_pseudo = median predicted / pseudo depth, translation_ratio = median predicted /
        true camera travel (world poses), spatial = the spatial photometric loss (also while
        pretraining, where it is no loss term)."""
        b = out["batch"]
        flat = lambda x: x.flatten(0, 1)  # noqa: E731
        diag = {
            "translation_ratio": float(
                translation_ratio(
                    torch.stack([out["poses"]["prev"], out["poses"]["next"]], 1), b["travel"]
                )
            )
        }
        diag["scale_pseudo"] = (
            float(
                scale_ratio(
                    flat(out["depth"][0]),
                    flat(b["pseudo_uv"]),
                    flat(b["pseudo_depth"]),
                    flat(b["pseudo_weight"]),
                )
            )
            if "pseudo_uv" in b
            else float("nan")
        )
        diag["spatial"] = (
            float(losses["spatial"]) if "spatial" in losses else float(self._spatial(out, 0))
        )
        return diag

    def _track(self, out: dict) -> torch.Tensor:
        """The track loss of both temporal sides (the pseudo points' temporal correspondences
        under the predicted motion), averaged."""
        b = out["batch"]
        flat = lambda x: x.flatten(0, 1)  # noqa: E731
        uv, depth, K = flat(b["pseudo_uv"]), flat(b["pseudo_depth"]), flat(b["K"])
        return (
            sum(
                track_loss(
                    uv,
                    depth,
                    K,
                    flat(out["poses"][key]),
                    flat(b["track_uv"][:, :, side]),
                    flat(b["track_weight"][:, :, side] * b["pseudo_weight"]),
                    width=b["images"].shape[-1],
                )
                for side, key in enumerate(("prev", "next"))
            )
            / 2
        )

    def _spatial(self, out: dict, scale: int) -> torch.Tensor:
        """Each view against its two ring neighbours at the same time, with the extrinsics: the
        neighbour's mask is warped along, and an open chain's missing side adds 0."""
        b = out["batch"]
        depth = out["depth"][scale]
        # the neighbours' images, intrinsics and masks (B, N, 2, ...), once per batch
        if "nbr" not in out:
            rows = torch.arange(b["images"].shape[0], device=depth.device)[:, None, None]
            out["nbr"] = {key: b[key][rows, b["neighbours"]] for key in ("images", "K", "masks")}
        nbr = out["nbr"]
        terms = []
        for side in range(2):
            src, K_src, src_mask = (
                nbr[key][:, :, side].flatten(0, 1) for key in ("images", "K", "masks")
            )
            warped, valid = warp(
                src,
                depth.flatten(0, 1),
                b["K"].flatten(0, 1),
                K_src,
                b["nbr_from_cam"][:, :, side].flatten(0, 1),
                source_mask=src_mask,
            )
            valid = valid & b["nbr_valid"][:, :, side].flatten(0, 1).view(-1, 1, 1, 1)
            terms.append(
                spatial_loss(
                    b["images"].flatten(0, 1),
                    warped,
                    valid,
                    b["masks"].flatten(0, 1),
                    norm=self.cfg.spatial_norm,
                )
            )
        return sum(terms) / len(terms)

    def train_epoch(self, progress: bool | None = None) -> dict[str, float]:
        self.model.train()
        self.data.epoch = self.epoch
        sampler = torch.utils.data.DistributedSampler(
            self.data,
            num_replicas=self.dist.world_size,
            rank=self.dist.rank,
            shuffle=True,
            seed=self.cfg.seed,
        )
        sampler.set_epoch(self.epoch)
        loader = torch.utils.data.DataLoader(
            self.data,
            batch_size=self.cfg.batch_size // self.dist.world_size,
            sampler=sampler,
            num_workers=self.cfg.num_workers,
        )
        sums: dict[str, float] = {}
        # Rank 0 only; None = on when writing to a terminal.
        disable = True if not self.dist.is_main else None if progress is None else not progress
        bar = tqdm(
            loader,
            desc=f"{self.cfg.stage} epoch {self.epoch + 1}/{self.cfg.epochs}",
            disable=disable,
            leave=False,
        )
        diags: dict[str, list[float]] = {}
        for i, batch in enumerate(bar):
            out = self.process_batch(batch)
            losses = self.compute_losses(out)
            self.optimizer.zero_grad()
            losses["total"].backward()  # under DDP: gradients averaged over the processes here
            self.step_optimizer(self.epoch * len(loader) + i)
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach() if torch.is_tensor(v) else v)
            step_diags = self.diagnostics(out, losses)
            for k, v in step_diags.items():
                diags.setdefault(k, []).append(v)
            self.log_step(
                self.epoch * len(loader) + i, losses, step_diags, out, first_of_epoch=i == 0
            )
            bar.set_postfix(
                loss=f"{float(losses['total'].detach()):.4f}",
                scale=f"{diags['scale_pseudo'][-1]:.3f}",
                trans=f"{diags['translation_ratio'][-1]:.3f}",
            )
        self.scheduler.step()
        self.epoch += 1
        means = {k: v / max(len(loader), 1) for k, v in sums.items()}
        # Ratios are medians over the epoch's steps (NaN when no step could measure them).
        means.update(
            {
                k: float(np.nanmedian(v)) if np.isfinite(v).any() else float("nan")
                for k, v in diags.items()
                if k != "spatial" or k not in means
            }
        )
        return self.dist.mean(means)

    def log_step(
        self, step: int, losses: dict, diags: dict, out: dict, *, first_of_epoch: bool
    ) -> None:
        """TensorBoard (cfg.tensorboard, rank 0): the losses and diagnostics every log_every
        steps, and the views' depth at the first step of each epoch."""
        if self.writer is None:
            return
        if step % self.cfg.log_every == 0:
            for k, v in {
                **{f"loss/{k}": v for k, v in losses.items()},
                **{f"scale/{k}": v for k, v in diags.items()},
            }.items():
                self.writer.add_scalar(k, float(v.detach() if torch.is_tensor(v) else v), step)
        if first_of_epoch:
            # (N, 1, h, w) of the first sample: near is bright
            disp = out["disp"][0][0].detach().float()
            self.writer.add_images(
                "depth/disparity",
                disp / disp.amax(dim=(1, 2, 3), keepdim=True).clamp_min(1e-6),
                step,
            )

    def step_optimizer(self, step: int) -> None:
        """One Adam step; during the first cfg.warmup_steps steps of a run the learning rate
        ramps linearly up to the scheduled one (Adam's first steps are close to sign descent:
        at the full rate every weight moves by lr at once, which throws a pretrained network
        out of its basin)."""
        factor = min(1.0, (step + 1) / self.cfg.warmup_steps) if self.cfg.warmup_steps > 0 else 1.0
        scheduled = [g["lr"] for g in self.optimizer.param_groups]
        for g in self.optimizer.param_groups:
            g["lr"] *= factor
        self.optimizer.step()
        for g, lr in zip(self.optimizer.param_groups, scheduled):
            g["lr"] = lr

    def train(self, progress: bool | None = None) -> list[dict]:
        """Train to cfg.epochs; returns this call's epochs (loss means), also kept in
        history.json."""
        log = self.run / "history.json"
        # One run per folder (a second one would rewrite config.json and the checkpoints).
        with output_lock(self.run, "train") if self.dist.is_main else contextlib.nullcontext():
            if self.dist.is_main:
                # of a killed run: the lock is ours
                remove_temporaries(self.run, self.run / "checkpoints")
                write_json(self.run / "config.json", self.cfg.to_dict())
                self.writer = tensorboard_writer(self.run) if self.cfg.tensorboard else None
            past = [r for r in read_history(log) if r["epoch"] <= self.epoch]
            history, plotted = [], time.monotonic()
            try:
                while self.epoch < self.cfg.epochs:
                    history.append({"epoch": self.epoch + 1, **self.train_epoch(progress)})
                    if self.dist.is_main:
                        if self.epoch % self.cfg.save_every == 0 or self.epoch == self.cfg.epochs:
                            self.save()
                        write_json(log, past + history)
                        if (
                            self.epoch == self.cfg.epochs
                            or time.monotonic() - plotted > PLOT_EVERY_S
                        ):
                            save_history_plot(past + history, self.run / "history.png")
                            plotted = time.monotonic()
            finally:
                if self.writer is not None:
                    self.writer.close()
            self.dist.barrier()  # the last checkpoint is on disk before any process returns
        return history

    # -- checkpoints ---------------------------------------------------------------------

    def save(self) -> Path:
        state = {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "epoch": self.epoch,
            "config": self.cfg.to_dict(),
        }
        folder = self.run / "checkpoints"
        path = folder / f"epoch_{self.epoch:03d}.pt"
        save_state(state, path)
        atomic_copy(path, folder / "last.pt")
        # options beside the weights; both enter the folder's ledger (sfm_pseudo.owned)
        options = write_json(folder / f"epoch_{self.epoch:03d}.json", self.cfg.to_dict())
        owned.record([path, options], folder)
        if self.cfg.keep_checkpoints > 0:
            self._prune(folder)
        return path

    def _prune(self, folder: Path) -> None:
        """Remove all but the newest keep_checkpoints of the epochs this run's saves wrote: only
        the names save() gives and the ledger has unchanged, so a user's epoch_1000.pt or
        epoch_0_best.pt is neither counted nor removed. last.pt is its own link (or copy)."""
        named = (p for p in folder.glob("epoch_*.pt") if CHECKPOINT_NAME.fullmatch(p.name))
        saved = sorted(owned.owned(named, folder), key=lambda p: int(p.stem.removeprefix("epoch_")))
        for old in saved[: -self.cfg.keep_checkpoints]:
            owned.remove([old, old.with_suffix(".json")], folder)

    def _resume(self) -> bool:
        last = self.run / "checkpoints" / "last.pt"
        if not last.is_file():
            return False
        state = load_checkpoint(last)
        # A field newer than the checkpoint (here or in its model) had its default there.
        mine = _defining(self.cfg.to_dict())
        theirs = _defining(_with_defaults(state["config"], TrainConfig().to_dict()))
        if mine != theirs:
            changed = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            raise InputError(
                last,
                "config",
                f"made with another config ({', '.join(changed)} differ); use a new --run folder",
            )
        _load_weights(self.model, state, last)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.epoch = state["epoch"]
        return True


PLOT_EVERY_S = 60.0  # history.png is drawn at the end and at most this often (~0.3 s a picture)
# may change when a run resumes
RUNTIME_FIELDS = (
    "epochs",
    "device",
    "num_workers",
    "save_every",
    "keep_checkpoints",
    "tensorboard",
    "log_every",
)
# read by finetuning only: a preset sets them for both stages, and they do not define a pretraining
FINETUNE_ONLY_FIELDS = ("finetune_pseudo_weight", "finetune_pseudo_shape")


CHECKPOINT_NAME = re.compile(r"epoch_\d{3,}\.pt")  # what Trainer.save names an epoch's checkpoint


def ring_size(scenes, option: str) -> int:
    """The number of ring cameras, the same in every scene (the networks take a fixed number of
    views); InputError naming `option` otherwise."""
    sizes = sorted({len(m.ring) for m in scenes})
    if len(sizes) != 1:
        raise InputError(
            option,
            "",
            f"scenes with rings of {', '.join(map(str, sizes))} cameras: one network takes "
            "one number of views (run the rigs apart)",
        )
    return sizes[0]


def check_views(model, scenes, checkpoint: Path, option: str) -> None:
    """InputError unless the scenes' rings have as many cameras as the network takes views."""
    views = ring_size(scenes, option)
    if views != model.cfg.num_views:
        raise InputError(
            checkpoint,
            "model.num_views",
            f"the network takes {model.cfg.num_views} views; the "
            f"scenes' rings have {views} cameras",
        )


def check_run_folder(run: Path) -> None:
    """InputError (nothing written) unless `run` can be a run folder: new or empty, or one that
    train wrote (its config.json a TrainConfig's fields), and writable."""
    from sfm_pseudo.run import check_writable

    run = Path(run)
    check_writable(run, "--run")
    if not run.exists() or all(
        p.name in (LOCK_NAME, TEMP_JOURNAL) or is_temporary(p) for p in run.iterdir()
    ):
        return  # new, or empty but for a run's lock or its temporaries
    try:
        doc = json.loads((run / "config.json").read_text())
        ours = isinstance(doc, dict) and {"stage", "model"} <= set(doc) <= set(
            TrainConfig.__dataclass_fields__
        )
    except (OSError, ValueError):
        ours = False
    if not ours:
        raise InputError(
            "--run",
            str(run),
            "a folder that is not a training run (no config.json written by "
            "sfm-pseudo train): give a new or empty folder",
        )
    read_history(run / "history.json")


def check_run_outputs(run: Path, *, tensorboard: bool) -> None:
    """InputError naming the path, before any step, when something the run writes at its end
    or on the way is in the way: checkpoints/ or tensorboard/ a file (or unwritable),
    history.png or config.json a folder."""
    from sfm_pseudo.run import check_writable

    run = Path(run)
    folders = [run / "checkpoints"] + ([run / "tensorboard"] if tensorboard else [])
    for folder in folders:
        if folder.exists() and not folder.is_dir():
            raise InputError(folder, "", "is a file where the run writes a folder")
        if folder.is_dir():
            check_writable(folder, str(folder))
    for file in (run / "history.png", run / "history.json", run / "config.json"):
        if file.exists() and not file.is_file():
            raise InputError(file, "", "is in the way of a file the run writes (not a file)")


def check_tensorboard() -> None:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        raise InputError(
            "--tensorboard",
            "",
            "needs the tensorboard package: pip install 'sfm-pseudo[tensorboard]'",
        ) from None


def tensorboard_writer(run: Path):
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(Path(run) / "tensorboard"))


def read_history(path: Path) -> list[dict]:
    """A run's history.json (the epochs' loss means), [] when there is none; InputError naming
    the file when it is not a list of objects with an integer epoch."""
    if not Path(path).is_file():
        return []
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise InputError(path, "", f"not a readable history ({exc})") from None
    if not isinstance(doc, list) or not all(
        isinstance(r, dict) and isinstance(r.get("epoch"), int) for r in doc
    ):
        raise InputError(path, "", "not a history written by sfm-pseudo train (a list of epochs)")
    return doc


def save_state(state: dict, path: Path) -> None:
    """torch.save, atomically, with a full disk reported as OSError "No space left on device"
    (torch itself says only "enforce fail ... unexpected pos")."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        sink = _Sink(f)
        try:
            torch.save(state, sink)
        except RuntimeError:
            if sink.error is not None:
                raise OSError(sink.error.errno, sink.error.strerror, str(path)) from None
            raise


class _Sink:
    """A file object for torch.save that remembers the OSError its writes met."""

    def __init__(self, f):
        self.f, self.error = f, None

    def write(self, data) -> int:
        try:
            return self.f.write(data)
        except OSError as exc:
            self.error = self.error or exc
            raise

    def flush(self) -> None:
        self.f.flush()


def _with_defaults(config: dict, defaults: dict) -> dict:
    """config with the fields it lacks taken from defaults, nested dicts (the model) too."""
    out = {k: v for k, v in defaults.items() if k not in config}
    for k, v in config.items():
        out[k] = (
            _with_defaults(v, defaults[k])
            if isinstance(v, dict) and isinstance(defaults.get(k), dict)
            else v
        )
    return out


def _defining(config: dict) -> dict:
    """The fields of a TrainConfig that define a run (what a resume must keep): all but the
    runtime settings, so a run can be extended (more epochs) or moved to another device, and
    for a pretraining all but the fields only finetuning reads."""
    skip = RUNTIME_FIELDS + (FINETUNE_ONLY_FIELDS if config.get("stage") == "pretrain" else ())
    return {k: v for k, v in json.loads(json.dumps(config)).items() if k not in skip}


class _Forward(nn.Module):
    """One forward pass of a training step (what DDP wraps): the disparities of every view at
    every scale and the temporal poses {prev, next} (B, N, 4, 4)."""

    def __init__(self, model: SurroundDepthModel):
        super().__init__()
        self.model = model

    def forward(self, images, prev, next_, rig_from_cam):
        return self.model(images), self.model.temporal_poses(images, prev, next_, rig_from_cam)


def load_checkpoint(path: Path) -> dict:
    """A checkpoint written by Trainer.save; InputError naming the file when it is missing,
    unreadable (truncated, corrupt) or not one of ours."""
    # weights_only: torch's unpickler builds tensors and plain containers only, so a crafted
    # .pt cannot run code (what save() writes needs nothing more: state dicts, a config dict)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise InputError(path, "", "checkpoint not found") from None
    # torch raises RuntimeError, pickle errors, EOFError, ... for bad files
    except Exception as exc:
        raise InputError(
            path, "", f"not a readable checkpoint ({type(exc).__name__}: {exc})"
        ) from None
    missing = [
        k for k in ("model", "config", "epoch") if not isinstance(state, dict) or k not in state
    ]
    if missing:
        raise InputError(path, missing[0], "missing: not a checkpoint written by sfm-pseudo train")
    if not isinstance(state["model"], dict):
        raise InputError(
            path, "model", "not a state dict: not a checkpoint written by sfm-pseudo train"
        )
    bad = [
        k
        for k, v in state["model"].items()
        if torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all())
    ]
    if bad:
        raise InputError(
            path,
            f"model.{bad[0]}",
            f"NaN or infinite weights in {len(bad)} tensors (a diverged run?)",
        )
    state["config"] = json.loads(json.dumps(state["config"]))  # tuples -> lists, as in config.json
    return state


def checkpoint_config(path: Path, state: dict | None = None) -> TrainConfig:
    """The TrainConfig a checkpoint was trained with (InputError naming the file)."""
    state = state if state is not None else load_checkpoint(path)
    try:
        return TrainConfig.from_dict(state["config"])
    except ValueError as exc:
        raise InputError(path, "config", str(exc)) from None


def model_from_checkpoint(path: Path) -> SurroundDepthModel:
    state = load_checkpoint(path)
    model = SurroundDepthModel(checkpoint_config(path, state).model)
    _load_weights(model, state, path)
    return model.eval()


def _load_weights(model: nn.Module, state: dict, path: Path) -> None:
    try:
        model.load_state_dict(state["model"])
    except (RuntimeError, TypeError, AttributeError) as exc:
        raise InputError(
            path, "model", f"weights do not fit this network ({str(exc).splitlines()[0]})"
        ) from None
