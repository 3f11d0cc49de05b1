"""Lenses through the pipeline (issue 33): pseudo depth on raw images against the same scene as
pinholes, in one run.

Rows:
- DDAD scene_02 re-rendered through a known lens (OPENCV k1 -0.3, k2 0.1, p1 p2 1e-3; then
  OPENCV_FISHEYE 0.05, 0.01, 0, 0): each camera's focal length scaled up just enough that every
  distorted pixel sees content (principal point kept), against the control: the same images
  as pinholes with that same zoomed K. LiDAR ground truth, projected through the lens.
- A synthetic street seen by a 4-camera ring of 190-degree fisheyes (at 640, 1280 and 1920 px:
  1920 px has the pinholes' angular resolution, about 10 px per degree),
  against a 6-camera pinhole ring of the same street, and against the fisheye images
  undistorted to 120-degree pinholes (the rig's points per overlap, motion stereo's left out:
  what undistorting first costs). Points: all of the default's (motion stereo included); "the
  rig's": the same matches without motion stereo. Beside the protocol's score (dense GT at the
  nearest pixel), the rig's points are scored with the GT at their sub-pixel uv, and the lens's
  radial resolution at them is given in px per degree: what bounds a match's precision, and
  what differs most between a pinhole's edges and a fisheye's.

    .venv/bin/python benchmarks/bench_lens.py [--realdata ../shared/realdata]
        [--markdown benchmarks/results/lens.md] [--readme docs/pipeline.md]

The targets: against the control, at least 95% of the points at a median abs rel within 1.1x;
the fisheye ring's error within 1.5x of the pinhole ring's where the two resolve the same angle
(fisheye_targets says why), and more points per overlap than the undistorted images give.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from common import MARKDOWN_HELP, REPO, add_realdata_argument, machine, replace_block, tee_markdown
from sfm_pseudo.camera_models import Lens
from sfm_pseudo.config import EvalConfig, TriangulateConfig
from sfm_pseudo.evaluate_pseudo import ACROSS, MOTION, MULTI_VIEW, evaluate_pseudo
from sfm_pseudo.extract_matches import extract_matches
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.synthetic import make_synthetic
from sfm_pseudo.triangulate import triangulate
from sfm_pseudo.undistort import remap_scene, undistort

DDAD = REPO / "data_manifests" / "ddad_sample" / "scene_02.json"
DDAD_LENSES = {
    "OPENCV": (-0.3, 0.1, 1e-3, 1e-3),
    "OPENCV_FISHEYE": (0.05, 0.01, 0.0, 0.0),
}


def zoomed(lens_of, K: np.ndarray, width: int, height: int) -> Lens:
    """The lens lens_of(K') with K' = K with focal lengths scaled by the smallest s in [1, 3]
    for which every pixel of its image sees the pinhole image (K, width, height)."""
    src = Lens(K=K, width=width, height=height)
    border = np.concatenate(
        [
            np.c_[np.arange(width), np.zeros(width)],
            np.c_[np.arange(width), np.full(width, height - 1)],
            np.c_[np.zeros(height), np.arange(height)],
            np.c_[np.full(height, width - 1), np.arange(height)],
        ]
    ).astype(np.float64)

    def fits(s: float) -> bool:
        lens = lens_of(_scaled(K, s))
        uv, seen = src.project(lens.unproject(border))
        return bool(seen.all()) and bool(np.all((uv >= -0.5) & (uv <= [width - 0.5, height - 0.5])))

    lo, hi = 1.0, 3.0
    if fits(lo):
        return lens_of(_scaled(K, lo))
    for _ in range(30):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if fits(mid) else (mid, hi)
    return lens_of(_scaled(K, hi))


def _scaled(K: np.ndarray, s: float) -> np.ndarray:
    out = K.copy()
    out[0, 0] *= s
    out[1, 1] *= s
    out[0, 1] *= s
    return out


def pseudo_depth(manifest: Path, out: Path) -> dict:
    """extract-matches + triangulate with the defaults, scored: points, median abs rel, the
    two-view points of every pair, seconds; and the rig's points alone (the same matches
    triangulated without motion stereo): points, median abs rel, points over the ring's pairs."""
    t0 = time.perf_counter()
    extract_matches(manifest, out)
    triangulate(manifest, out)
    seconds = time.perf_counter() - t0
    _, path, metrics = evaluate_pseudo(manifest, out, EvalConfig(pictures=False))
    pairs = json.loads(path.read_text()).get("pairs", {})
    per_pair = {k: v["points"] for k, v in pairs.items() if k not in (MULTI_VIEW, MOTION, ACROSS)}
    rig_out = out.parent / f"{out.name}_rig"
    shutil.copytree(out, rig_out)
    triangulate(manifest, rig_out, TriangulateConfig(motion_points=False), overwrite=True)
    rig = evaluate_pseudo(manifest, rig_out, EvalConfig(pictures=False))[2]
    subpixel, px_per_deg = rig_point_diagnostics(manifest, rig_out)
    n_pairs = len(load_manifest(manifest, check_images=False).pairs())
    return {
        "points": metrics["points"],
        "median_abs_rel": metrics["median_abs_rel"],
        "pairs": per_pair,
        "rig_points": rig["points"],
        "rig_median_abs_rel": rig["median_abs_rel"],
        "points_per_overlap": rig["points"] / n_pairs,
        "rig_median_abs_rel_subpixel": subpixel,
        "rig_px_per_deg": px_per_deg,
        "seconds": seconds,
    }


def rig_point_diagnostics(manifest: Path, out: Path) -> tuple[float, float]:
    """Two diagnostics of a dense-GT scene's points, beside the protocol's score: the median abs
    rel with the ground truth read at each point's sub-pixel uv (bilinear where the four pixels
    around it agree within 5%, else the protocol's nearest pixel: the protocol's rounding alone
    costs up to half a pixel of depth gradient, most where a lens compresses its periphery),
    and the lens's median radial resolution at the points, px per degree off the axis (the
    angular resolution that bounds a match's precision: a pinhole's grows as 1/cos^2 towards
    its edges, an equidistant fisheye's stays f)."""
    import h5py
    from scipy.ndimage import map_coordinates

    from sfm_pseudo.cache import pseudo_depth_path
    from sfm_pseudo.evaluate_pseudo import gt_at

    m = load_manifest(manifest, check_images=False)
    rel, res = [], []
    with h5py.File(pseudo_depth_path(out, m.scene), "r") as f:
        for frame in m.frames:
            for name in m.ring:
                g = f[f"{frame.id}/{name}"]
                uv, z = g["uv"][()].astype(float), g["depth"][()].astype(float)
                res.append(_radial_px_per_deg(m.cameras[name].lens, uv))
                if not frame.depth:  # LiDAR: the protocol's score alone
                    continue
                gt = np.load(frame.depth[name])
                h, w = gt.shape
                u0 = np.clip(np.floor(uv[:, 0]).astype(int), 0, w - 2)
                v0 = np.clip(np.floor(uv[:, 1]).astype(int), 0, h - 2)
                corners = np.stack([gt[v0, u0], gt[v0, u0 + 1], gt[v0 + 1, u0], gt[v0 + 1, u0 + 1]])
                smooth = (corners.min(0) > 0) & (corners.max(0) < 1.05 * corners.min(0))
                near = gt_at(gt, uv, 0)  # the protocol's value
                bilinear = map_coordinates(gt, [uv[:, 1], uv[:, 0]], order=1, mode="nearest")
                truth = np.where(smooth, bilinear, near)
                ok = truth > 0
                rel.append(np.abs(z[ok] / truth[ok] - 1))
    subpixel = float(np.median(np.concatenate(rel))) if rel else float("nan")
    return subpixel, float(np.median(np.concatenate(res)))


def _radial_px_per_deg(lens: Lens, uv: np.ndarray, step_deg: float = 0.01) -> np.ndarray:
    """Pixels (N,) that a ray moves on the image when it turns step_deg away from the axis, per
    degree: the lens's radial resolution at raw pixels uv (N, 2)."""
    rays = lens.unproject(uv)
    theta = np.arccos(np.clip(rays[:, 2], -1.0, 1.0))
    phi = np.arctan2(rays[:, 1], rays[:, 0])
    turned = theta + np.radians(step_deg)
    moved = np.stack(
        [np.sin(turned) * np.cos(phi), np.sin(turned) * np.sin(phi), np.cos(turned)], 1
    )
    return np.linalg.norm(lens.project(moved)[0] - uv, axis=1) / step_deg


def ddad_rows(tmp: Path) -> list[dict]:
    rows = []
    for model, coeffs in DDAD_LENSES.items():
        cams = load_manifest(DDAD, check_images=False).cameras.values()
        lenses = {
            cam.name: zoomed(
                lambda K2, cam=cam: Lens(
                    K=K2, width=cam.width, height=cam.height, model=model, coeffs=np.array(coeffs)
                ),
                cam.K,
                cam.width,
                cam.height,
            )
            for cam in cams
        }
        zoom = {cam.name: float(lenses[cam.name].K[0, 0] / cam.K[0, 0]) for cam in cams}
        scene = remap_scene(DDAD, tmp / f"ddad_{model}", lambda cam: lenses[cam.name])
        control = remap_scene(
            DDAD,
            tmp / f"ddad_{model}_control",
            lambda cam: Lens(K=lenses[cam.name].K, width=cam.width, height=cam.height),
        )
        ours = pseudo_depth(scene, tmp / f"out_{model}")
        ref = pseudo_depth(control, tmp / f"out_{model}_control")
        rows.append(
            {
                "scene": f"DDAD scene_02 through {model} {list(coeffs)}",
                "ours": ours,
                "control": ref,
                "zoom": zoom,
            }
        )
        print(
            f"  {rows[-1]['scene']}: {ours['points']} @ {ours['median_abs_rel']:.4f} against "
            f"the control's {ref['points']} @ {ref['median_abs_rel']:.4f}",
            flush=True,
        )
    return rows


def fisheye_rows(tmp: Path, sizes: list[int]) -> list[dict]:
    """A 6-camera pinhole ring of a street; a 4-camera ring of 190-degree fisheyes of the same
    street at each size (px square); and those images undistorted to 120-degree pinholes
    (`sfm-pseudo undistort --hfov 120`)."""
    from sfm_pseudo.synthetic import SURROUND, CameraSpec

    ring = tuple(
        CameraSpec(
            f"CAM_{k}",
            90.0 * k,
            190.0,
            (2.3 * np.cos(np.radians(90 * k)), 0.95 * np.sin(np.radians(90 * k)), 1.55),
        )
        for k in range(4)
    )
    pin = make_synthetic(tmp / "pin", rig=SURROUND, frames=3, size=(640, 384), seed=4)
    f_pin = [c.K[0, 0] for c in load_manifest(pin, check_images=False).cameras.values()]
    scenes = [(f"6 pinholes (the surround rig, f {min(f_pin):.0f}-{max(f_pin):.0f} px)", pin)]
    for size in sizes:
        fish = make_synthetic(
            tmp / f"fish{size}",
            rig=ring,
            frames=3,
            size=(size, size),
            seed=4,
            distortion=("OPENCV_FISHEYE", (0.0, 0.0, 0.0, 0.0)),
        )
        f = load_manifest(fish, check_images=False).cameras["CAM_0"].K[0, 0]
        flat = undistort(fish, None, tmp / f"flat{size}", hfov_deg=120.0)
        scenes += [
            (f"4 x 190-degree fisheyes, {size} px (f {f:.0f} px/rad)", fish),
            (f"the same undistorted to 120-degree pinholes, {size} px", flat),
        ]
    rows = []
    for k, (name, manifest) in enumerate(scenes):
        r = pseudo_depth(manifest, tmp / f"out_{k}")
        rows.append({"scene": f"synthetic street: {name}", "ours": r})
        print(
            f"  {rows[-1]['scene']}: {r['points']} @ {r['median_abs_rel']:.4f}; the rig's "
            f"{r['rig_points']} @ {r['rig_median_abs_rel']:.4f} ("
            f"{r['rig_median_abs_rel_subpixel']:.4f} with GT at the sub-pixel uv), "
            f"{r['rig_px_per_deg']:.1f} px/degree, {r['points_per_overlap']:.0f} points per "
            "overlap",
            flush=True,
        )
    return rows


def table(ddad: list[dict], fish: list[dict]) -> str:
    lines = [
        "| scene | points | median abs rel | control | points / control | error / control |",
        "|---|---|---|---|---|---|",
    ]
    for r in ddad:
        o, c = r["ours"], r["control"]
        lines.append(
            f"| {r['scene']} (zoom {min(r['zoom'].values()):.2f}-"
            f"{max(r['zoom'].values()):.2f}) | {o['points']:,} | "
            f"{o['median_abs_rel']:.4f} | {c['points']:,} @ {c['median_abs_rel']:.4f} | "
            f"{o['points'] / c['points']:.2f} | "
            f"{o['median_abs_rel'] / c['median_abs_rel']:.2f} |"
        )
    if fish:
        lines += [
            "",
            "| synthetic rig | points | median abs rel | the rig's points | their median abs "
            "rel | the same, GT at the sub-pixel uv | radial px / degree at them | the rig's "
            "points per overlap | s |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in fish:
            o = r["ours"]
            lines.append(
                f"| {r['scene']} | {o['points']:,} | {o['median_abs_rel']:.4f} | "
                f"{o['rig_points']:,} | {o['rig_median_abs_rel']:.4f} | "
                f"{o['rig_median_abs_rel_subpixel']:.4f} | {o['rig_px_per_deg']:.1f} | "
                f"{o['points_per_overlap']:.0f} | {o['seconds']:.1f} |"
            )
        lines += ["", "Targets (issue 33):", *fisheye_targets(fish)]
    return "\n".join(lines)


def fisheye_targets(fish: list[dict]) -> list[str]:
    """Per fisheye size: its error against the pinhole ring's (all points; the rig's), at what
    angular resolution, and its points per overlap against its undistorted images'; then the
    target's verdict at the size whose angular resolution is the pinholes'.

    A triangulated depth's error is its rays' angular error times depth over baseline, and a
    match's angular error is its pixel error over the lens's px per degree. At the same image
    width a 190-degree lens has about a third of a pinhole's px per degree, whatever the
    pipeline does; so the 1.5x target is judged where the two rings resolve the same angle, and
    every size also gives its ratio scaled to the pinholes' resolution (the error ratio times
    the ratio of px per degree): what the camera-model path itself adds."""
    pin = fish[0]["ours"]
    out, scaled = [], []
    for r, flat in zip(fish[1::2], fish[2::2]):
        o, u = r["ours"], flat["ours"]
        ratio = o["median_abs_rel"] / pin["median_abs_rel"]
        scaled.append((abs(np.log(o["rig_px_per_deg"] / pin["rig_px_per_deg"])), r, ratio))
        out.append(
            f"- {r['scene'].split(': ')[1]}: error {ratio:.2f}x the pinhole ring's "
            f"(the rig's points "
            f"{o['rig_median_abs_rel'] / pin['rig_median_abs_rel']:.2f}x) at "
            f"{o['rig_px_per_deg']:.1f} px/degree against {pin['rig_px_per_deg']:.1f}: "
            f"{ratio * o['rig_px_per_deg'] / pin['rig_px_per_deg']:.2f}x scaled to the "
            f"pinholes' resolution; {o['points_per_overlap']:.0f} points per overlap against "
            f"the undistorted images' {u['points_per_overlap']:.0f} "
            f"({'more' if o['points_per_overlap'] > u['points_per_overlap'] else 'NOT more'})"
        )
    gap, r, ratio = min(scaled, key=lambda t: t[0])
    if gap <= np.log(1.1):  # within 10% of the pinholes' px per degree
        verdict = "met" if ratio <= 1.5 else "NOT met"
        out.append(
            f"- at the pinholes' angular resolution ({r['scene'].split(': ')[1]}, "
            f"{r['ours']['rig_px_per_deg']:.1f} px/degree against {pin['rig_px_per_deg']:.1f}): "
            f"error {ratio:.2f}x the pinhole ring's, target <= 1.5x: {verdict}"
        )
    else:
        out.append("- no fisheye size has the pinholes' angular resolution: pass --fisheye-sizes")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_realdata_argument(ap)
    ap.add_argument("--skip-ddad", action="store_true", help="only the synthetic rows")
    ap.add_argument(
        "--fisheye-sizes",
        type=int,
        nargs="+",
        default=[640, 1280, 1920],
        metavar="PX",
        help="fisheye images, px square",
    )
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE", help=MARKDOWN_HELP)
    ap.add_argument("--readme", type=Path, default=None, help="fill this file's generated block")
    args = ap.parse_args()
    with tee_markdown(args.markdown, "Lenses through the pipeline"):
        print(f"machine: {machine()}")
        os.environ.setdefault("SFM_PSEUDO_REALDATA", str(args.realdata.resolve()))
        with tempfile.TemporaryDirectory() as tmp:
            ddad = [] if args.skip_ddad else ddad_rows(Path(tmp))
            fish = fisheye_rows(Path(tmp), args.fisheye_sizes)
        text = table(ddad, fish)
        print("\n" + text)
        if args.readme:
            command = "`.venv/bin/python benchmarks/bench_lens.py --readme docs/pipeline.md`"
            replace_block(args.readme, "benchmarks/bench_lens.py", f"{command}:\n\n{text}")


if __name__ == "__main__":
    main()
