"""Forward time and peak memory of the depth network on the CPU: CVT against the Monodepth2-
style baseline (same encoder and decoder, no CVT), 6 views, side by side in one run; then the
time of one Adam step over the whole model (depth and pose networks), torch's per-tensor loop
against its fused kernel (what depth_train uses); then SSIM's 3x3 window means (forward and
backward, the photometric losses' hot path): avg_pool2d against the depthwise box convolution
that depth_train.losses uses.

    .venv/bin/python benchmarks/bench_networks.py [--repeat 4] [--threads 2]

Every model of a size is timed in turn, round after round (best of --repeat rounds each), so
that a change of load on the machine hits all of them alike; ratios are within one precision.
The seed paper reports 0.088 s vs 0.028 s (3.1x) on a GPU at 640x384. Target (issue 5): a CVT
overhead under 1.5x the baseline at 384x640 on this CPU.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import time
from pathlib import Path

import torch

from common import MARKDOWN_HELP, tee_markdown
from depth_train.networks import ModelConfig, SurroundDepthModel

VARIANTS = (
    ("baseline (no CVT)", {"cvt": False}),
    ("CVT Z=8, all levels", {}),
    ("CVT Z=8, levels 2-4", {"cvt_levels": (2, 3, 4)}),
    ("CVT Z=2, all levels", {"cvt_depth": 2}),
)


def depth_params(model) -> float:
    return sum(p.numel() for n, p in model.named_parameters() if not n.startswith("pose_net")) / 1e6


def interleaved(models: dict, x: torch.Tensor, repeat: int) -> dict[str, float]:
    best = {k: float("inf") for k in models}
    with torch.inference_mode():
        for m in models.values():
            m(x)  # warm-up
        for _ in range(repeat):
            for k, m in models.items():
                t0 = time.perf_counter()
                m(x)
                best[k] = min(best[k], time.perf_counter() - t0)
    return best


def adam_steps(model: torch.nn.Module, repeat: int) -> dict[str, float]:
    """Best time of one Adam step (of 5 steps, --repeat rounds) per implementation, on random
    gradients: the optimizer's cost does not depend on the input size."""
    params = list(model.parameters())
    for p in params:
        p.grad = torch.randn_like(p)
    optimizers = {
        name: torch.optim.Adam(params, lr=1e-4, **kw)
        for name, kw in (
            ("per-tensor", {"foreach": False}),
            ("foreach", {"foreach": True}),
            ("fused", {"fused": True}),
        )
    }
    best = {k: float("inf") for k in optimizers}
    for _ in range(repeat):
        for k, opt in optimizers.items():
            opt.step()  # the state exists: the timed steps are the steady ones
            t0 = time.perf_counter()
            for _ in range(5):
                opt.step()
            best[k] = min(best[k], (time.perf_counter() - t0) / 5)
    return best


def box_means(repeat: int) -> dict[tuple[int, int], dict[str, float]]:
    """Best time of forward + backward of the 3x3 means of SSIM's five moments (15 channels) of 6
    views, avg_pool2d against a depthwise convolution (the same numbers to 1e-6)."""
    import torch.nn.functional as F

    out = {}
    for H, W in ((96, 160), (192, 320)):
        x = torch.rand(6, 15, H + 2, W + 2, requires_grad=True)
        box = torch.full((15, 1, 3, 3), 1 / 9)
        ways = {
            "avg_pool2d": lambda: F.avg_pool2d(x, 3, 1),
            "depthwise conv": lambda: F.conv2d(x, box, groups=15),
        }
        assert torch.allclose(ways["avg_pool2d"](), ways["depthwise conv"](), atol=1e-6)
        best = dict.fromkeys(ways, float("inf"))
        for _ in range(repeat):
            for k, f in ways.items():
                t0 = time.perf_counter()
                for _ in range(5):
                    f().sum().backward()
                best[k] = min(best[k], (time.perf_counter() - t0) / 5)
        out[(H, W)] = best
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=4)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE", help=MARKDOWN_HELP)
    args = ap.parse_args()
    with tee_markdown(args.markdown, "Depth network speed and memory"):
        torch.set_num_threads(args.threads)
        print(
            f"machine: {platform.machine()}, {os.cpu_count()} cores ({args.threads} torch "
            "threads), "
            f"torch {torch.__version__}, 6 views, batch 1, best of {args.repeat} interleaved rounds"
        )
        print(
            f"{'size':>8} | {'precision':>9} | {'model':<22} | {'forward s':>9} | "
            f"{'x baseline':>10} | "
            f"{'depth params M':>14}"
        )
        for H, W in ((192, 320), (384, 640)):
            for precision in ("fp32", "bf16"):
                models = {
                    name: SurroundDepthModel(
                        ModelConfig(height=H, width=W, precision=precision, **kw)
                    ).eval()
                    for name, kw in VARIANTS
                }
                times = interleaved(models, torch.rand(1, 6, 3, H, W), args.repeat)
                base = times[VARIANTS[0][0]]
                for name, t in times.items():
                    print(
                        f"{W}x{H:<4} | {precision:>9} | {name:<22} | {t:9.3f} | {t / base:10.2f} | "
                        f"{depth_params(models[name]):14.1f}"
                    )
        print(
            f"\n{'encoders':>9} | {'params M':>8} | {'Adam':<10} | {'step ms':>7} | {'x fused':>7}"
        )
        for depth in (18, 34):  # at the training benchmarks' 160x96, CVT depth 1
            model = SurroundDepthModel(
                ModelConfig(
                    height=96, width=160, cvt_depth=1, encoder_depth=depth, pose_encoder_depth=depth
                )
            )
            n = sum(p.numel() for p in model.parameters()) / 1e6
            times = adam_steps(model, args.repeat)
            for name, t in times.items():
                print(
                    f"ResNet-{depth:<2} | {n:8.1f} | {name:<10} | {t * 1000:7.1f} | "
                    f"{t / times['fused']:7.2f}"
                )
        print(f"\n{'size':>8} | {'SSIM 3x3 means':<14} | {'fwd+bwd ms':>10} | {'x conv':>6}")
        for (H, W), times in box_means(args.repeat).items():
            for name, t in times.items():
                print(
                    f"{W}x{H:<4} | {name:<14} | {t * 1000:10.1f} | "
                    f"{t / times['depthwise conv']:6.2f}"
                )
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"peak resident memory of the run: {peak:.0f} MB")


if __name__ == "__main__":
    main()
