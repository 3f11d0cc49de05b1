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
import pickle
import random
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from sfm_pseudo import owned
from sfm_pseudo.atomic import (
    atomic_copy,
    remove_temporaries,
    write_json,
)
from sfm_pseudo.errors import InputError
from sfm_pseudo.lock import output_lock

from .checkpoints import (
    CHECKPOINT_NAME,
    defining,
    load_checkpoint,
    load_weights,
    save_state,
    with_defaults,
)
from .checks import (
    check_start,
    fit_to_data,
    read_history,
    tensorboard_writer,
)
from .config import TrainConfig
from .curves import save_history_plot
from .data import DataConfig, SurroundDataset
from .distributed import init_distributed
from .networks import SurroundDepthModel
from .networks.model import FOCAL_REFERENCE_WIDTH
from .objective import Objective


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
        check_start(cfg, pseudo_dir=pseudo_dir, run=run)
        self.dist = init_distributed(cfg.device)
        if cfg.batch_size % self.dist.world_size:
            raise InputError(
                "batch_size",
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
                "manifests",
                "",
                "no training samples: a target frame needs a previous and a next "
                "frame, so every scene needs at least 3 frames",
            )
        self.cfg = cfg = fit_to_data(cfg, self.data, run=self.run, init=init)
        mc = cfg.model
        if cfg.init_depth_from_pseudo and mc.init_depth is None and init is None:
            start = self.data.median_pseudo_depth(mc.focal_scale, FOCAL_REFERENCE_WIDTH)
            if start is None:
                raise InputError("init_depth_from_pseudo", "", "needs pseudo depths (--pseudo DIR)")
            # Only the untrained head: a resumed checkpoint loads its weights over it.
            mc = dataclasses.replace(mc, init_depth=start)
        self.objective = Objective(cfg)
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
            load_weights(self.model, load_checkpoint(init), init)
            return f"checkpoint {init}"
        if self.cfg.encoder_weights is None:
            return "random"
        try:
            self.model.load_encoder_weights(self.cfg.encoder_weights)
        except (OSError, RuntimeError, ValueError, KeyError, pickle.UnpicklingError) as exc:
            raise InputError(
                "encoder_weights",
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
        """The step's losses (depth_train.objective.Objective.losses: the recipe's, and the
        departures the config turns on)."""
        return self.objective.losses(out)

    def diagnostics(self, out: dict, losses: dict) -> dict[str, float]:
        """What makes the scale visible while training (Objective.diagnostics)."""
        return self.objective.diagnostics(out, losses)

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
        mine = defining(self.cfg.to_dict())
        theirs = defining(with_defaults(state["config"], TrainConfig().to_dict()))
        if mine != theirs:
            changed = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            raise InputError(
                last,
                "config",
                f"made with another config ({', '.join(changed)} differ); use a new --run folder",
            )
        load_weights(self.model, state, last)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.epoch = state["epoch"]
        return True


PLOT_EVERY_S = 60.0  # history.png is drawn at the end and at most this often (~0.3 s a picture)


class _Forward(nn.Module):
    """One forward pass of a training step (what DDP wraps): the disparities of every view at
    every scale and the temporal poses {prev, next} (B, N, 4, 4)."""

    def __init__(self, model: SurroundDepthModel):
        super().__init__()
        self.model = model

    def forward(self, images, prev, next_, rig_from_cam):
        return self.model(images), self.model.temporal_poses(images, prev, next_, rig_from_cam)
