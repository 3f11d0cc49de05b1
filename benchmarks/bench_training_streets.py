"""How many training streets does the SfM-learned scale need to hold on a street it has not seen?

    .venv/bin/python benchmarks/bench_training_streets.py \
        [--sets 11,12x8 11,12,14,15x5 11,12,14,15,19,20x4]
        [--epochs 16] [--held-out 13 16 17 18] [--track-weight 10] [--seed 0] [--out rows.json]

Each --sets entry is STREETS x FRAMES: the synthetic streets (world seeds) to pretrain on and
the frames of each. The default sets hold the number of training samples an epoch fixed (2 x 6,
4 x 3, 6 x 2 target frames), so every set trains the same number of steps and only the
diversity of what it sees changes. Each set pretrains once (the recipe's pretraining at 160x96,
ResNet-34 from random init, CVT depth 1, with the track loss at --track-weight: the metric
preset's pretraining less its warm-up) and is scored, without median scaling, on every
held-out street apart (abs rel, median pred/GT scale, the pixel scale inside / outside the
overlaps, and by range of true depth) and on its own training streets (their scale against the
ground truth: what the network learned where it was taught).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from common import MARKDOWN_HELP, tee_markdown
from depth_train.checkpoints import model_from_checkpoint
from depth_train.config import ModelConfig, TrainConfig
from depth_train.evaluate import evaluate
from depth_train.train import Trainer
from recipe.report import DEPTH_BINS, by_depth_range
from recipe.score import pixel_ratios
from scenes import training_scenes


def parse_set(text: str) -> tuple[list[int], int]:
    """'11,12x8' -> ([11, 12], 8)."""
    try:
        streets, frames = text.split("x")
        return [int(s) for s in streets.split(",")], int(frames)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--sets {text!r}: expected STREET,STREET,...xFRAMES, e.g. 11,12x8"
        )


def scale_row(model, manifest: Path) -> dict:
    report = evaluate(model, [manifest], max_depth=80)
    ratio, depth, inside = pixel_ratios(model, [manifest])
    return {
        "abs_rel": report["mean"]["abs_rel"],
        "scale": report["scale_ratio_median"],
        "scale_overlap": float(np.median(ratio[inside])),
        "scale_outside": float(np.median(ratio[~inside])),
        "scale_by_depth": by_depth_range(ratio, depth, np.median),
    }


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--sets",
        type=parse_set,
        nargs="+",
        metavar="STREETSxFRAMES",
        default=[parse_set(s) for s in ("11,12x8", "11,12,14,15x5", "11,12,14,15,19,20x4")],
        help="training sets, each STREET,STREET,...xFRAMES (default: 2x8, 4x5 and 6x4 frames)",
    )
    ap.add_argument("--epochs", type=int, default=16, help="pretraining epochs of every set")
    ap.add_argument(
        "--held-out",
        type=int,
        nargs="+",
        default=[13, 16, 17, 18],
        metavar="SEED",
        help="held-out streets, each scored apart (4 frames each)",
    )
    ap.add_argument(
        "--track-weight",
        type=float,
        default=10.0,
        help="the track loss (0: the recipe's pretraining)",
    )
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument(
        "--out", type=Path, default=None, help="JSON of the rows, written as they finish"
    )
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE", help=MARKDOWN_HELP)
    args = ap.parse_args()
    for streets, _ in args.sets:
        if set(streets) & set(args.held_out):
            ap.error(
                f"--sets {streets}: {sorted(set(streets) & set(args.held_out))} is also held out"
            )
    return args


def main() -> None:
    args = _args()
    with tee_markdown(args.markdown, "Training streets and the learned scale"):
        print(
            f"machine: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}; "
            "160x96, ResNet-34 "
            f"(random init), CVT depth 1, {args.epochs} epochs, track weight {args.track_weight}, "
            "seed "
            f"{args.seed}"
        )
        model = ModelConfig(
            height=96, width=160, cvt_depth=1, encoder_depth=34, pose_encoder_depth=34
        )
        rows = []
        for streets, frames in args.sets:
            with tempfile.TemporaryDirectory() as tmp:
                tmp = Path(tmp)
                train, pseudo, held = training_scenes(tmp, frames, streets, args.held_out)
                cfg = TrainConfig(
                    model=model,
                    stage="pretrain",
                    epochs=args.epochs,
                    seed=args.seed,
                    save_every=10**6,
                    lr_step=max(1, round(0.75 * args.epochs)),
                    track_weight=args.track_weight,
                )
                t0 = time.perf_counter()
                Trainer(cfg, train, pseudo_dir=pseudo, run=tmp / "run").train(progress=False)
                seconds = time.perf_counter() - t0
                net = model_from_checkpoint(tmp / "run" / "checkpoints" / "last.pt")
                row = {
                    "streets": streets,
                    "frames": frames,
                    "steps": args.epochs * len(streets) * (frames - 2),
                    "seconds": round(seconds, 1),
                    "held_out": {s: scale_row(net, m) for s, m in zip(args.held_out, held)},
                    "train": {s: scale_row(net, m) for s, m in zip(streets, train)},
                }
            rows.append(row)
            print(f"  {len(streets)} streets x {frames} frames: {seconds:.0f} s", flush=True)
            if args.out:
                args.out.write_text(
                    json.dumps(
                        {"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}, indent=1
                    )
                )
        print_table(rows, args.held_out)


def print_table(rows: list[dict], held_out: list[int]) -> None:
    """Per held-out street abs rel / scale, their mean, and the range of the training streets'
    scales."""
    head = " | ".join(f"street {s:>2} abs rel / scale" for s in held_out)
    print(
        f"\n{'set':<17} | {'steps':>5} | {head} | {'held-out mean':>13} | training streets: scale"
    )
    for r in rows:
        held = [r["held_out"][s] for s in held_out]
        cells = " | ".join(f"{h['abs_rel']:13.3f} / {h['scale']:.3f}" for h in held)
        mean_abs_rel, mean_scale = (np.mean([h[k] for h in held]) for k in ("abs_rel", "scale"))
        mean = f"{mean_abs_rel:.3f} / {mean_scale:.3f}"
        scales = [t["scale"] for t in r["train"].values()]
        label = f"{len(r['streets'])} x {r['frames']} frames"
        print(
            f"{label:<17} | {r['steps']:5d} | {cells} | {mean:>13} | "
            f"{min(scales):.3f}-{max(scales):.3f}"
        )
    # The scale by true depth, over the held-out streets (the median of their medians) and the
    # training streets: a network that compresses the depth range is too far near and too
    # near far, whatever its one overall scale says.
    ranges = [f"{a}-{b} m" for a, b in zip(DEPTH_BINS, DEPTH_BINS[1:])]
    print(f"\n{'set':<17} | {'streets':<8} | " + " | ".join(f"{t:>7}" for t in ranges))
    for r in rows:
        label = f"{len(r['streets'])} x {r['frames']} frames"
        for kind in ("held_out", "train"):
            by = np.array(
                [
                    [np.nan if v is None else v for v in t["scale_by_depth"]]
                    for t in r[kind].values()
                ]
            )
            print(
                f"{label:<17} | {kind.replace('_', '-'):<8} | "
                + " | ".join(f"{v:7.3f}" for v in np.nanmedian(by, 0))
            )


if __name__ == "__main__":
    main()
