"""What a user waits for on a small scene, against what they would run instead: COLMAP through
pycolmap with the poses known, timed in the same run as whole commands (start-up included).

    .venv/bin/python benchmarks/bench_fixed_costs.py [--frames 3] [--size 640x384] [--repeats 3]
                                                     [--markdown benchmarks/results/fixed_costs.md]

Scene: a synthetic six-camera street (`make-synthetic --frames 3`: 18 images). Rows, each the
median wall time of --repeats runs in fresh processes:
- `sfm-pseudo --help`;
- `sfm-pseudo extract-matches` + `triangulate` (defaults: overlap regions, scene calibration,
  multi-view tracks), and each alone;
- COLMAP with known poses (pycolmap): SIFT of every image (a PINHOLE camera per ring camera,
  the manifest's K), exhaustive matching with its geometric verification, the manifest's
  world poses as the frames' rig_from_world, `triangulate_points`; one Python process.
The points are ours (pseudo-depth points, one per image that sees a track) and COLMAP's
(3D points, and their observations). --markdown writes the table with the commit, the date
and the machine.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import REPO


def timed(cmd: list[str], repeats: int, *, before=None) -> float:
    """Median wall seconds of `cmd` (fresh process each run); `before()` runs untimed first."""
    times = []
    for _ in range(repeats):
        if before is not None:
            before()
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True, cwd=REPO)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def colmap_known_poses(manifest: Path, work: Path) -> dict:
    """SIFT, exhaustive matching and triangulate_points with the manifest's poses and K."""
    import numpy as np
    import pycolmap

    from sfm_pseudo.manifest import load_manifest

    m = load_manifest(manifest)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    db = work / "database.db"
    root = m.image_root
    rel = {(fr.id, c): fr.images[c].relative_to(root).as_posix() for fr in m.frames for c in m.ring}
    # one PINHOLE camera per ring camera, with its K (COLMAP's pixel centres: +0.5)
    for c in m.ring:
        K = m.cameras[c].K
        reader = pycolmap.ImageReaderOptions(
            camera_model="PINHOLE",
            camera_params=f"{K[0, 0]},{K[1, 1]},{K[0, 2] + 0.5},{K[1, 2] + 0.5}",
        )
        pycolmap.extract_features(
            db,
            root,
            image_names=[rel[(fr.id, c)] for fr in m.frames],
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            device=pycolmap.Device.cpu,
        )
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    pose = {name: (fr, c) for (fid, c), name in rel.items() for fr in m.frames if fr.id == fid}
    rec = pycolmap.Reconstruction()
    database = pycolmap.Database.open(str(db))
    for camera in database.read_all_cameras():
        rec.add_camera(camera)
    for rig in database.read_all_rigs():
        rec.add_rig(rig)
    images = {im.image_id: im for im in database.read_all_images()}
    for frame in database.read_all_frames():
        image = images[next(d.id for d in frame.data_ids)]
        fr, c = pose[image.name]
        # the trivial rig's frame is its camera
        T = np.linalg.inv(fr.world_from_camera(m.cameras[c]))
        frame.rig_from_world = pycolmap.Rigid3d(
            pycolmap.Rotation3d(np.ascontiguousarray(T[:3, :3])), np.ascontiguousarray(T[:3, 3])
        )
        rec.add_frame(frame)
    for image in images.values():
        keypoints = database.read_keypoints(image.image_id)[:, :2].astype(np.float64)
        image.points2D = pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in keypoints])
        rec.add_image(image)
    database.close()
    out = work / "sparse"
    out.mkdir()
    result = pycolmap.triangulate_points(rec, db, root, out)
    return {
        "points": result.num_points3D(),
        "observations": sum(p.track.length() for p in result.points3D.values()),
    }


def our_points(out: Path) -> int:
    return sum(
        s["stats"].get("points", 0)
        for s in json.loads((out / "triangulate_report.json").read_text())["scenes"]
    )


def table(rows: list[tuple[str, float, str]], machine: str) -> str:
    base = next(t for name, t, _ in rows if name.startswith("COLMAP"))
    lines = [
        f"machine: {machine}",
        "",
        "| command | wall s (median) | / COLMAP | points |",
        "|---|---|---|---|",
    ]
    lines += [f"| {name} | {t:.2f} | {t / base:.2f}x | {points} |" for name, t, points in rows]
    return "\n".join(lines)


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--size", default="640x384")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--markdown", type=Path, default=None, help="also write the table here")
    ap.add_argument(
        "--colmap-only", nargs=2, type=Path, metavar=("MANIFEST", "WORK"), help=argparse.SUPPRESS
    )
    return ap.parse_args()


def main() -> None:
    args = _args()
    if args.colmap_only:  # the COLMAP row's own process (timed from outside, import included)
        print(json.dumps(colmap_known_poses(*args.colmap_only)))
        return
    exe = str(REPO / ".venv" / "bin" / "sfm-pseudo")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        subprocess.run(
            [
                exe,
                "make-synthetic",
                str(tmp / "scene"),
                "--frames",
                str(args.frames),
                "--size",
                args.size,
                "--seed",
                "7",
            ],
            check=True,
            capture_output=True,
        )
        manifest, out = tmp / "scene" / "manifest.json", tmp / "out"
        fresh = lambda: shutil.rmtree(out, ignore_errors=True)  # noqa: E731
        extract = [exe, "extract-matches", str(manifest), "--out", str(out)]
        triangulate = [exe, "triangulate", str(manifest), "--out", str(out)]
        rows = [("sfm-pseudo --help", timed([exe, "--help"], args.repeats), "")]
        t_extract = timed(extract, args.repeats, before=fresh)
        t_tri = timed(
            triangulate,
            args.repeats,
            before=lambda: (fresh(), subprocess.run(extract, check=True, capture_output=True)),
        )
        points = our_points(out)
        rows += [
            ("extract-matches", t_extract, ""),
            ("triangulate", t_tri, str(points)),
            ("extract-matches + triangulate", t_extract + t_tri, f"{points} (pseudo-depth points)"),
        ]
        colmap = [
            sys.executable,
            str(Path(__file__).resolve()),
            "--colmap-only",
            str(manifest),
            str(tmp / "colmap"),
        ]
        t_colmap = timed(colmap, args.repeats)
        got = json.loads(
            subprocess.run(colmap, check=True, capture_output=True, text=True).stdout.splitlines()[
                -1
            ]
        )
        rows.append(
            (
                "COLMAP known poses (pycolmap SIFT, exhaustive matching, triangulate_points)",
                t_colmap,
                f"{got['points']} 3D points, {got['observations']} observations",
            )
        )
    machine = f"{_cpu_name()}, {_cores()} cores, Python {platform.python_version()}"
    text = table(rows, machine)
    print(text)
    if args.markdown:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO
        ).stdout
        head = (
            f"# Fixed costs on a {args.frames * 6}-image {args.size} street\n\nWritten by "
            f"`benchmarks/bench_fixed_costs.py --frames {args.frames} --size {args.size} --repeats "
            f"{args.repeats}` "
            f"at commit {commit.strip()} on {_dt.date.today().isoformat()}.\n\n"
        )
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(head + text + "\n")


def _cpu_name() -> str:
    try:
        return next(
            ln.split(":", 1)[1].strip()
            for ln in Path("/proc/cpuinfo").read_text().splitlines()
            if ln.startswith("model name")
        )
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


if __name__ == "__main__":
    main()
