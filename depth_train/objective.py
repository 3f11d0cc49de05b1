"""The training objective: the recipe's losses and the departures the config turns on, and
the diagnostics that show the scale while training. Trainer.compute_losses and
Trainer.diagnostics call it on each step's forward pass (Trainer.process_batch's dict)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .config import TrainConfig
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


class Objective:
    """The losses of one TrainConfig (its stage, weights and terms)."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg

    def losses(self, out: dict) -> dict[str, torch.Tensor]:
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
                if cfg.inlier_weighting:
                    weight = weight * flat(b["pseudo_inlier"])
                term = (
                    shape_depth_loss
                    if cfg.finetune_pseudo_shape and not pretrain
                    else sparse_depth_loss
                )
                losses["pseudo"] = losses["pseudo"] + term(
                    d, flat(b["pseudo_uv"]), flat(b["pseudo_depth"]), weight
                )
            if not pretrain:
                losses["spatial"] = losses["spatial"] + self.spatial(out, s)
        n_scales = len(out["depth"])
        losses = {k: v / n_scales for k, v in losses.items()}
        total = cfg.temporal_weight * losses["temporal"] + losses["smooth"]
        if with_pseudo:
            total = total + pseudo_weight * losses["pseudo"]
        if not pretrain:
            total = total + cfg.spatial_weight * losses["spatial"]
        if cfg.track_weight > 0:
            losses["track"] = self.track(out)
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
            float(losses["spatial"]) if "spatial" in losses else float(self.spatial(out, 0))
        )
        return diag

    def track(self, out: dict) -> torch.Tensor:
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

    def spatial(self, out: dict, scale: int) -> torch.Tensor:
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
