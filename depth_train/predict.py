"""Verb `predict`: metric depth for a user's own frames from a trained checkpoint.

For every frame of every manifest, each ring camera's depth at the image's own size:

    OUT/<scene>/<frame>/<camera>.npy        (H, W) float32, metres (z along the optical axis)
    OUT/<scene>/<frame>/<camera>_depth.png  (H, W) uint16, metres x 256, 0 = none (KITTI's
                                            convention: up to 255.99 m in 1/256 m steps)
    OUT/<scene>/<frame>/<camera>_color.png  the depth in colour (turbo, near = red), to look at
    OUT/<scene>/<frame>/surround.ply        with `ply`: every camera's points of the frame, in
                                            the rig frame, coloured by their pixels (MeshLab,
                                            Open3D, CloudCompare)
    OUT/predict_report.json                 per scene: frames, images, median depth

The depths are `evaluate`'s (the same forward pass, `predict_frames`), in batches of frames.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
import torch
from tqdm import tqdm

from sfm_pseudo.atomic import atomic_path, write_json
from sfm_pseudo.errors import InputError
from sfm_pseudo.geometry import scale_intrinsics
from sfm_pseudo.images import read_image
from sfm_pseudo.lock import output_lock
from sfm_pseudo.manifest import Frame, Manifest
from sfm_pseudo.owned import check_apart, check_replaceable, record, remove

from .data import network_input, require_pinhole

KITTI_SCALE = 256.0  # depth PNG units per metre
COLOR_MAX_DEPTH = 80.0  # m: the far end of the colour scale


def predict_frames(
    model, manifest: Manifest, frames: list[Frame], *, device: str = "cpu"
) -> np.ndarray:
    """Metric depth (F, N, H, W) float32 of every ring camera of `frames` (one forward pass of
    the batch), resized to the original image size."""
    require_pinhole(manifest)
    cfg = model.cfg
    cams = [manifest.cameras[c] for c in manifest.ring]
    x = torch.stack(
        [
            torch.stack([network_input(fr.images[c.name], cfg.width, cfg.height) for c in cams])
            for fr in frames
        ]
    ).to(device)
    K = torch.tensor(
        np.stack([scale_intrinsics(c.K, cfg.width / c.width, cfg.height / c.height) for c in cams]),
        dtype=torch.float32,
        device=device,
    ).expand(len(frames), -1, -1, -1)
    with torch.no_grad():
        depth = model.depth(model(x)[0], K)[:, :, 0].cpu().numpy()
    return np.stack(
        [
            np.stack(
                [
                    cv2.resize(d, (c.width, c.height), interpolation=cv2.INTER_LINEAR)
                    for d, c in zip(frame, cams)
                ]
            )
            for frame in depth
        ]
    )


def batches(m: Manifest, size: int) -> Iterator[list[Frame]]:
    for k in range(0, len(m.frames), size):
        yield list(m.frames[k : k + size])


def outputs(out: Path, m: Manifest, frame: Frame, *, ply: bool) -> list[Path]:
    """The files predict writes for one frame."""
    folder = Path(out) / m.scene / frame.id
    files = [
        folder / f"{c}{suffix}" for c in m.ring for suffix in (".npy", "_depth.png", "_color.png")
    ]
    return files + ([_ply_path(out, m, frame)] if ply else [])


def _ply_path(out: Path, m: Manifest, frame: Frame) -> Path:
    return Path(out) / m.scene / frame.id / "surround.ply"


def write_frame(
    out: Path, m: Manifest, frame: Frame, depth: np.ndarray, *, ply: bool, max_depth: float
) -> list[Path]:
    """Write one frame's depth maps (N, H, W), pictures and (ply) point cloud; their paths."""
    folder = Path(out) / m.scene / frame.id
    written = []
    for name, d in zip(m.ring, depth):
        written.append(
            _write(folder / f"{name}.npy", lambda f, d=d: np.save(f, d.astype(np.float32)))
        )
        png = np.clip(np.rint(d * KITTI_SCALE), 0, 65535).astype(np.uint16)
        written.append(
            _write(folder / f"{name}_depth.png", lambda f, png=png: f.write(_encode(png)))
        )
        written.append(
            _write(folder / f"{name}_color.png", lambda f, d=d: f.write(_encode(colorize(d))))
        )
    if ply:
        points, colors = surround_points(m, frame, depth, max_depth=max_depth)
        written.append(_write(folder / "surround.ply", lambda f: write_ply(f, points, colors)))
    return written


def colorize(depth: np.ndarray, max_depth: float = COLOR_MAX_DEPTH) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) BGR uint8, turbo from red (near) to blue (max_depth and
    beyond)."""
    level = np.clip(255.0 * (1.0 - depth / max_depth), 0, 255).astype(np.uint8)
    return cv2.applyColorMap(level, cv2.COLORMAP_TURBO)


def surround_points(
    m: Manifest,
    frame: Frame,
    depth: np.ndarray,
    *,
    stride: int = 4,
    max_depth: float = COLOR_MAX_DEPTH,
) -> tuple[np.ndarray, np.ndarray]:
    """Every `stride`-th pixel of each camera lifted by its depth into the rig frame (the
    manifest's T_rig_from_cam): points (P, 3) float32 metres and colours (P, 3) uint8 RGB."""
    points, colors = [], []
    for name, d in zip(m.ring, depth):
        cam = m.cameras[name]
        v, u = np.mgrid[0 : cam.height : stride, 0 : cam.width : stride].reshape(2, -1)
        z = d[v, u].astype(np.float64)
        ok = (z > 0) & (z < max_depth)
        # (3, P) at z = 1
        rays = np.linalg.solve(cam.K, np.stack([u[ok], v[ok], np.ones(ok.sum())]))
        X = cam.rig_from_cam[:3, :3] @ (rays * z[ok]) + cam.rig_from_cam[:3, 3:]
        points.append(X.T.astype(np.float32))
        colors.append(read_image(frame.images[name])[v[ok], u[ok]])
    return np.concatenate(points), np.concatenate(colors)


def write_ply(f, points: np.ndarray, colors: np.ndarray) -> None:
    """A binary little-endian PLY of (P, 3) float32 points with (P, 3) uint8 RGB colours."""
    vertex = np.empty(
        len(points),
        dtype=[
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
        ],
    )
    for k, axis in enumerate("xyz"):
        vertex[axis] = points[:, k]
    for k, channel in enumerate(("red", "green", "blue")):
        vertex[channel] = colors[:, k]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment sfm-pseudo predict: rig frame, metres\n"
        f"element vertex {len(vertex)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    f.write(header.encode("ascii"))
    f.write(vertex.tobytes())


def _encode(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError("PNG encoding failed")
    return buf.tobytes()


def _write(path: Path, fill) -> Path:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        fill(f)
    return path


def predict_checkpoint(
    checkpoint: Path,
    manifests: list[Path],
    out: Path,
    *,
    batch_size: int = 4,
    ply: bool = False,
    device: str = "cpu",
    overwrite: bool = False,
    progress: bool | None = None,
) -> dict:
    """The `predict` verb: every input checked first (InputError, nothing written), then the
    depth of every frame of the manifests under OUT's lock, and OUT/predict_report.json."""
    from sfm_pseudo.run import check_writable, load_manifests

    from .checkpoints import model_from_checkpoint
    from .checks import check_views
    from .distributed import check_device

    loaded = load_manifests([Path(p) for p in manifests])
    check_writable(out, "out")
    check_apart([out], [*manifests, checkpoint], option="out")
    check_device(device)
    model = model_from_checkpoint(checkpoint).to(device)
    check_views(model, loaded, checkpoint, "MANIFESTS")
    for m in loaded:
        require_pinhole(m)
    report_path = Path(out) / "predict_report.json"
    files = [p for m in loaded for fr in m.frames for p in outputs(out, m, fr, ply=ply)]
    t0, scenes = time.perf_counter(), {}
    with output_lock(out, "predict"):
        # under the lock: nothing changes the folder between the check and the writes
        check_replaceable([*files, report_path], out, overwrite=overwrite)
        bar = tqdm(
            total=sum(len(m.frames) for m in loaded),
            desc="predict",
            unit="frame",
            disable=None if progress is None else not progress,
        )
        for m in loaded:
            medians = []
            for frames in batches(m, batch_size):
                depths = predict_frames(model, m, frames, device=device)
                if not np.isfinite(depths).all():
                    raise InputError(
                        checkpoint, "model", "gives NaN or infinite depth: its weights overflow"
                    )
                for frame, depth in zip(frames, depths):
                    written = write_frame(
                        out,
                        m,
                        frame,
                        depth,
                        ply=ply,
                        max_depth=min(model.cfg.max_depth, COLOR_MAX_DEPTH),
                    )
                    record(written, out)  # each frame's files once they are in place
                    if not ply:  # an earlier run's cloud would sit beside this run's depths
                        remove([_ply_path(out, m, frame)], out)
                    medians.append(float(np.median(depth)))
                bar.update(len(frames))
            scenes[m.scene] = {
                "frames": len(m.frames),
                "images": len(m.frames) * len(m.ring),
                "median_depth_m": float(np.median(medians)) if medians else None,
            }
        bar.close()
        report = {
            "checkpoint": str(checkpoint),
            "out": str(out),
            "ply": ply,
            "seconds": round(time.perf_counter() - t0, 3),
            "scenes": scenes,
        }
        record([write_json(report_path, report)], out)
    return report
