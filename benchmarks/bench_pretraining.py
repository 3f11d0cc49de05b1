"""Does SfM pretraining give the network the metric scale? Pretrain + finetune against finetune
from scratch with the same number of steps, on a synthetic six-camera sequence at 96x160.

    .venv/bin/python benchmarks/bench_pretraining.py [--epochs 30] [--frames 5]

Prints scale-aware abs rel and the median scale ratio pred / GT of both (the seed paper: without
SfM pretraining the scale is not learned), of the pretrained model alone, and of both
finetunings with PackNet-SfM's velocity supervision added (the travel of the world poses).
Takes about 15 minutes on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from depth_train.evaluate import evaluate  # noqa: E402
from depth_train.networks import ModelConfig  # noqa: E402
from depth_train.train import Trainer, TrainConfig, model_from_checkpoint  # noqa: E402
from sfm_pseudo.extract_matches import extract_matches  # noqa: E402
from sfm_pseudo.synthetic import make_synthetic  # noqa: E402
from sfm_pseudo.triangulate import triangulate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=30, help="epochs per stage (scratch gets twice as many)")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--velocity-weight", type=float, default=0.05,
                    help="of the two extra rows with PackNet-SfM's velocity supervision in the finetuning")
    args = ap.parse_args()
    model = ModelConfig(height=96, width=160, cvt_depth=1, max_depth=100)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; synthetic 6 cameras x {args.frames} frames, "
          f"trained at 160x96, {args.epochs} epochs per stage")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        manifest = make_synthetic(tmp / "scene", cameras=6, frames=args.frames, seed=3)
        extract_matches(manifest, tmp / "pseudo")
        triangulate(manifest, tmp / "pseudo")
        common = dict(lr=2e-4, lr_step=10 * args.epochs, save_every=10 ** 6, model=model)
        pre = tmp / "pre" / "checkpoints" / "last.pt"

        def train(run: str, stage: str, epochs: int, init=None, **extra) -> float:
            """Train one run folder; returns its seconds."""
            t0 = time.perf_counter()
            Trainer(TrainConfig(stage=stage, epochs=epochs, **common, **extra), [manifest],
                    pseudo_dir=tmp / "pseudo" if stage == "pretrain" else None, run=tmp / run,
                    init=init).train(progress=False)
            return time.perf_counter() - t0

        vel = {"velocity_weight": args.velocity_weight}
        seconds = {"ft": train("pre", "pretrain", args.epochs) + train("ft", "finetune", args.epochs, init=pre),
                   "scratch": train("scratch", "finetune", 2 * args.epochs),
                   "ft_v": train("ft_v", "finetune", args.epochs, init=pre, **vel),
                   "scratch_v": train("scratch_v", "finetune", 2 * args.epochs, **vel)}
        print(f"{'recipe':<28} | {'abs rel':>7} | {'sq rel':>7} | {'rmse':>6} | {'d<1.25':>6} | {'scale pred/GT':>13} | "
              f"{'train s':>7}")
        rows = (("pretrain + finetune", "ft"), ("finetune from scratch", "scratch"), ("pretrain only", "pre"),
                ("pretrain + finetune + vel.", "ft_v"), ("from scratch + velocity", "scratch_v"))
        for name, run in rows:
            secs = seconds.get(run)
            r = evaluate(model_from_checkpoint(tmp / run / "checkpoints" / "last.pt"), [manifest], max_depth=80)
            m = r["mean"]
            print(f"{name:<28} | {m['abs_rel']:7.3f} | {m['sq_rel']:7.3f} | {m['rmse']:6.2f} | {m['a1']:6.3f} | "
                  f"{r['scale_ratio_median']:13.3f} | {'-' if secs is None else str(round(secs)):>7}")


if __name__ == "__main__":
    main()
