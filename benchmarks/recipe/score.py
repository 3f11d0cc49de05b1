"""The columns of a trained row, measured on held-out frames against their ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from depth_train.checkpoints import model_from_checkpoint
from depth_train.data import DataConfig, SurroundDataset
from depth_train.evaluate import evaluate, predict
from depth_train.losses import translation_ratio
from sfm_pseudo.config import RegionConfig
from sfm_pseudo.extract_matches import scene_regions
from sfm_pseudo.gt import gt_depth_image
from sfm_pseudo.manifest import load_manifest

from .report import by_depth_range


def score(checkpoint: Path, held: list[Path], train: list[Path]) -> dict:
    """The columns of a row: on the held-out frames, and abs rel on the training frames (the
    gap between the two is what the training streets do not teach about unseen ones)."""
    model = model_from_checkpoint(checkpoint)
    report = evaluate(model, held, max_depth=80)
    ratio, cosine = held_out_motion(model, held)
    return {
        "abs_rel": report["mean"]["abs_rel"],
        "a1": report["mean"]["a1"],
        "scale": report["scale_ratio_median"],
        **overlap_scores(model, held),
        "train_abs_rel": evaluate(model, train, max_depth=80)["mean"]["abs_rel"],
        "consistency": report["consistency"]["mean"].get("abs_rel"),
        "translation_ratio": ratio,
        "translation_cosine": cosine,
    }


def pixel_ratios(model, manifests: list[Path]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M,) pred/GT, GT depth (m) and whether in a camera overlap (calibrated frusta), for every
    pixel of the manifests' frames with ground truth in (0.1, 80) m."""
    ratio, depth, inside = [], [], []
    for m in map(load_manifest, manifests):
        regions = scene_regions(m, RegionConfig())
        for frame in m.frames:
            pred = predict(model, m, frame)
            for k, name in enumerate(m.ring):
                gt, _ = gt_depth_image(frame, m.cameras[name])
                ok = (gt > 0.1) & (gt < 80)
                overlap = np.zeros_like(ok)
                for (src, dst), (a, b) in regions.items():
                    overlap |= a if src == name else b if dst == name else False
                ratio.append(pred[k][ok] / gt[ok])
                depth.append(gt[ok])
                inside.append(overlap[ok])
    return np.concatenate(ratio), np.concatenate(depth), np.concatenate(inside)


def overlap_scores(model, manifests: list[Path]) -> dict:
    """Median pred/GT and the pixels' mean abs rel inside and outside the cameras' overlaps
    (where the pseudo depths and the spatial loss are, and where neither reaches), and the mean
    abs rel by range of true depth (report.DEPTH_BINS; None: no pixel in the range)."""
    ratio, depth, inside = pixel_ratios(model, manifests)
    err = np.abs(ratio - 1)
    return {
        "scale_overlap": float(np.median(ratio[inside])),
        "scale_outside": float(np.median(ratio[~inside])),
        "abs_rel_overlap": float(err[inside].mean()),
        "abs_rel_outside": float(err[~inside].mean()),
        "abs_rel_by_depth": by_depth_range(err, depth),
    }


@torch.no_grad()
def held_out_motion(model, manifests: list[Path]) -> tuple[float, float]:
    """Median predicted / true travel, and median cosine between the predicted and the true
    translation (the direction: a travel of the right length can point anywhere)."""
    cfg = model.cfg
    data = SurroundDataset(manifests, cfg=DataConfig(height=cfg.height, width=cfg.width))
    ratios, cosines = [], []
    for i in range(len(data)):
        b = {k: v[None] for k, v in data[i].items()}
        poses = model.temporal_poses(b["images"], b["prev"], b["next"], b["rig_from_cam"])
        pred = torch.stack([poses["prev"], poses["next"]], 1)
        true = torch.stack([b["prev_from_cam"], b["next_from_cam"]], 1)
        ratios.append(float(translation_ratio(pred, b["travel"])))
        cosines.append(
            torch.nn.functional.cosine_similarity(
                pred[..., :3, 3], true[..., :3, 3], dim=-1
            ).flatten()
        )
    return float(np.median(ratios)), float(torch.cat(cosines).median())
