"""Guided matching on a torch device (a GPU) against the CPU on the DDAD sample: the same
matches, and the seconds per image of each stage.

    .venv/bin/python benchmarks/bench_device.py [--realdata ../shared/realdata] [--device cuda]

Both rows run extract-matches with the defaults in this process (SIFT on the CPU in both,
OpenCV's; the descriptor matching on the row's device), then triangulate on the CPU. The two
matches.h5 are compared group by group: the matches should be the same, up to float rounding at
the band's edge. benchmarks/device_check.sh runs this on a GPU machine. Target (issue 49): both
stages at most 0.25 s per DDAD image with a GPU.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from common import MARKDOWN_HELP, REPO, tee_markdown
from sfm_pseudo.config import ExtractConfig
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.triangulate import triangulate


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realdata", type=Path, default=None)
    ap.add_argument("--device", default="cuda", help="the torch device of the second row")
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE", help=MARKDOWN_HELP)
    return ap.parse_args()


def _row(manifest: Path, out: Path, device: str) -> dict:
    cfg = ExtractConfig(device=device)
    t0 = time.perf_counter()
    _, path, st = extract_matches(manifest, out, cfg, overwrite=True)
    wall = time.perf_counter() - t0
    t0 = time.perf_counter()
    triangulate(manifest, out, overwrite=True)
    return {
        "device": device,
        "stats": st,
        "wall": wall,
        "tri": time.perf_counter() - t0,
        "h5": path,
    }


def _same(a: Path, b: Path) -> tuple[int, int, int]:
    """(groups, groups with identical matches, matches in the groups that differ)."""
    groups = same = differing = 0
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        names = []
        fa.visititems(lambda n, o: names.append(n) if n.endswith("/matches") else None)
        for n in names:
            groups += 1
            x, y = fa[n][()], fb[n][()] if n in fb else np.zeros((0, 2))
            if x.shape == y.shape and np.array_equal(x, y):
                same += 1
            else:
                differing += len({tuple(p) for p in x} ^ {tuple(p) for p in y})
    return groups, same, differing


def main() -> None:
    args = _args()
    if args.realdata:
        os.environ["SFM_PSEUDO_REALDATA"] = str(args.realdata.resolve())
    manifest = REPO / "data_manifests" / "ddad_sample" / "scene_02.json"
    with tee_markdown(args.markdown, "Guided matching on a device against the CPU"):
        import torch

        name = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no CUDA device"
        print(f"torch {torch.__version__}, {name}, {os.cpu_count()} CPU cores")
        with tempfile.TemporaryDirectory() as tmp:
            rows = [_row(manifest, Path(tmp) / d, d) for d in ("cpu", args.device)]
            groups, same, differing = _same(rows[0]["h5"], rows[1]["h5"])
        print(
            f"\n{'device':>8} | {'SIFT s/img':>10} | {'matching s/img':>14} | "
            f"{'extract s/img':>13} | {'+ triangulate':>13} | {'matches':>8}"
        )
        for r in rows:
            st, n = r["stats"], r["stats"]["images"]
            sec = st["seconds"]
            print(
                f"{r['device']:>8} | {sec['sift'] / n:10.3f} | {sec['matching'] / n:14.3f} | "
                f"{r['wall'] / n:13.3f} | {(r['wall'] + r['tri']) / n:13.3f} | "
                f"{st['matches'] + st['temporal_matches'] + st['cross_matches']:8d}"
            )
        print(f"\n{same} of {groups} match groups identical; {differing} matches differ")


if __name__ == "__main__":
    main()
