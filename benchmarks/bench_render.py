"""Synthetic renderer speed: seconds per six-camera sample, by image size.

    .venv/bin/python benchmarks/bench_render.py [--repeat 3]

Prints a table (best of --repeat runs). Target (issue 2): six 640x384 images in under 5 s on
the 2-core development machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

from common import MARKDOWN_HELP, tee_markdown
from sfm_pseudo.street import make_world, render
from sfm_pseudo.synthetic import SURROUND, intrinsics, rig_from_cam, world_from_rig


def time_sample(width: int, height: int, repeat: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    world = make_world(0)
    t_world = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        wr = world_from_rig(0)
        for spec in SURROUND:
            render(
                world,
                intrinsics(spec, width, height),
                wr @ rig_from_cam(spec),
                width,
                height,
                world_from_rig=wr,
            )
        best = min(best, time.perf_counter() - t0)
    return t_world, best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE", help=MARKDOWN_HELP)
    args = ap.parse_args()
    with tee_markdown(args.markdown, "Synthetic renderer speed"):
        print(
            f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
            "python "
            f"{platform.python_version()}"
        )
        print(
            f"{'size':>10} | {'world build s':>13} | {'6 images s':>10} | {'per image s':>11} | "
            f"{'Mpix/s':>6}"
        )
        for w, h in [(320, 192), (640, 384), (1936, 1216)]:
            t_world, t = time_sample(w, h, args.repeat if w < 1000 else 1)
            print(
                f"{w}x{h:<5} | {t_world:13.3f} | {t:10.3f} | {t / 6:11.3f} | "
                f"{6 * w * h / t / 1e6:6.2f}"
            )


if __name__ == "__main__":
    main()
