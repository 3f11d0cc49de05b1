"""Forward time and peak memory of the depth network on the CPU: CVT against the Monodepth2-
style baseline (same encoder and decoder, no CVT), 6 views, side by side in one run.

    .venv/bin/python benchmarks/bench_networks.py [--repeat 3] [--threads 2]

The seed paper reports 0.088 s vs 0.028 s (3.1x) on a GPU at 640x384. Target (issue 5): a CVT
overhead under 1.5x the baseline at 384x640 on this CPU.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from depth_train.networks import ModelConfig, SurroundDepthModel  # noqa: E402


def forward_seconds(cfg: ModelConfig, repeat: int) -> tuple[float, float]:
    model = SurroundDepthModel(cfg).eval()
    x = torch.rand(1, cfg.num_views, 3, cfg.height, cfg.width)
    with torch.inference_mode():
        model(x)  # warm-up
        best = float("inf")
        for _ in range(repeat):
            t0 = time.perf_counter()
            model(x)
            best = min(best, time.perf_counter() - t0)
    depth_params = sum(p.numel() for n, p in model.named_parameters() if not n.startswith("pose_net"))
    return best, depth_params / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores ({args.threads} torch threads), "
          f"torch {torch.__version__}, 6 views, batch 1, best of {args.repeat}")
    print(f"{'size':>8} | {'model':<22} | {'forward s':>9} | {'x baseline':>10} | {'depth params M':>14}")
    for H, W in ((192, 320), (384, 640)):
        base, p0 = forward_seconds(ModelConfig(height=H, width=W, cvt=False), args.repeat)
        print(f"{W}x{H:<4} | {'baseline (no CVT)':<22} | {base:9.3f} | {1.0:10.2f} | {p0:14.1f}")
        for z, levels in ((8, (0, 1, 2, 3, 4)), (2, (0, 1, 2, 3, 4)), (8, (2, 3, 4)), (1, (0, 1, 2, 3, 4))):
            cfg = ModelConfig(height=H, width=W, cvt_depth=z, cvt_levels=levels)
            t, p = forward_seconds(cfg, args.repeat)
            name = f"CVT Z={z} levels {''.join(map(str, levels))}"
            print(f"{W}x{H:<4} | {name:<22} | {t:9.3f} | {t / base:10.2f} | {p:14.1f}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory of the run: {peak:.0f} MB")


if __name__ == "__main__":
    main()
