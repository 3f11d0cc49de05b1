"""Stage `undistort`: pinhole views of a scene whose cameras have lenses, for depth_train.

The pipeline matches and triangulates on the raw images (camera_models); the networks and
their photometric losses take pinhole images. Rather than warping through every lens model in
the losses at every step, this stage pays once: each lens camera is re-rendered as an ideal
pinhole with the same centre and orientation and the same image size (horizontal field of view
`hfov_deg`: by default the lens's own, at most 120 degrees). It writes into VIEWS/<scene>/:

    manifest.json                 the scene with pinhole views (a pinhole camera is kept)
    views/<frame>_<camera>.png    each lens image, bilinear
    masks/<camera>.png            the pixels the lens sees (and its occlusion mask)
    views/<frame>_<camera>.npy    dense ground truth, nearest (z is the same: the same
                                  orientation)
    pseudo_depth.h5               the pseudo depths at their view pixels (uv of the same rays;
                                  z unchanged; points outside a view dropped)
    calibration.json              the scene calibration, made for the new manifest

Train, evaluate and predict on VIEWS/<scene>/manifest.json with `--pseudo VIEWS`; LiDAR ground
truth is projected into the views as into any pinhole camera.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import h5py
import numpy as np

from .atomic import atomic_path, write_json
from .cache import (
    PSEUDO_DEPTH_FORMAT,
    calibration_path,
    open_cache,
    pseudo_depth_path,
    write_cache,
)
from .camera_models import Lens
from .errors import InputError
from .images import read_image, read_mask
from .lock import output_lock
from .manifest import Camera, Manifest, load_manifest
from .owned import check_apart, check_replaceable, record

MAX_VIEW_HFOV_DEG = 120.0  # beyond, a pinhole's pixels stretch too far towards its edges


def view_lens(cam: Camera, hfov_deg: float | None = None) -> Lens:
    """The pinhole view of a camera: its size and principal point, square pixels, a focal
    length that spans hfov_deg across the width (default: the lens's own horizontal field, at
    most MAX_VIEW_HFOV_DEG)."""
    if hfov_deg is None:
        cy = cam.K[1, 2]
        ends = cam.lens.unproject(np.array([[-0.5, cy], [cam.width - 0.5, cy]]))
        hfov_deg = math.degrees(sum(math.atan2(abs(r[0]), r[2]) for r in ends))
        hfov_deg = min(hfov_deg, MAX_VIEW_HFOV_DEG)
    if not 1.0 <= hfov_deg <= MAX_VIEW_HFOV_DEG:
        raise ValueError(f"hfov_deg must be in [1, {MAX_VIEW_HFOV_DEG:g}], got {hfov_deg}")
    f = (cam.width / 2) / math.tan(math.radians(hfov_deg) / 2)
    K = np.array([[f, 0.0, cam.K[0, 2]], [0.0, f, cam.K[1, 2]], [0.0, 0.0, 1.0]])
    return Lens(K=K, width=cam.width, height=cam.height)


def view_map(src: Lens, dst: Lens) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """cv2.remap maps (H, W) float32 from dst's pixels into src's image, and whether src sees
    each dst pixel's ray (H, W) bool."""
    v, u = np.mgrid[: dst.height, : dst.width].astype(np.float64)
    rays = dst.unproject(np.stack([u.ravel(), v.ravel()], 1))
    uv, seen = src.project(rays)
    inside = seen & np.all((uv >= -0.5) & (uv <= [src.width - 0.5, src.height - 0.5]), axis=1)
    uv = np.where(inside[:, None], uv, -1000.0).astype(np.float32)
    shape = (dst.height, dst.width)
    return uv[:, 0].reshape(shape), uv[:, 1].reshape(shape), inside.reshape(shape)


def undistort(
    manifest_path: Path,
    pseudo_dir: Path | None,
    views_dir: Path,
    *,
    hfov_deg: float | None = None,
    overwrite: bool = False,
) -> Path:
    """Write the pinhole views of a scene into views_dir/<scene>/ (see the module docstring);
    return the path of their manifest. pseudo_dir: the pipeline's output folder whose pseudo depths
    and calibration are mapped into the views (None: only the images).

    Everything is checked before the first write (InputError): the inputs exist, the views'
    folder neither is nor holds an input (the lens manifest, the pipeline's scene folder), and
    every file there that this stage writes is one an earlier undistort wrote (the folder's
    ledger, sfm_pseudo.owned) unless `overwrite`. The folder is locked for the run."""
    m = load_manifest(manifest_path)
    root = Path(views_dir) / m.scene
    inputs = [Path(manifest_path)]
    if pseudo_dir is not None:
        src = pseudo_depth_path(Path(pseudo_dir), m.scene)
        if not src.is_file():
            raise InputError(src, "", "no pseudo depths to map: run triangulate first")
        inputs.append(src.parent)
    check_apart([root], inputs, option="views_dir")
    lenses = {
        name: cam.lens if cam.lens.is_pinhole else view_lens(cam, hfov_deg)
        for name, cam in m.cameras.items()
        if name in m.ring
    }
    with output_lock(root, "undistort"):
        files = scene_files(m, root, lambda cam: lenses[cam.name])
        if pseudo_dir is not None:
            files += [pseudo_depth_path(Path(views_dir), m.scene)]
            files += [calibration_path(Path(views_dir), m.scene)]
        check_replaceable(files, root, overwrite=overwrite)
        path = remap_scene(manifest_path, root, lambda cam: lenses[cam.name])
        if pseudo_dir is not None:
            views = load_manifest(path)
            _map_pseudo_depth(m, views, lenses, Path(pseudo_dir), Path(views_dir))
            _copy_calibration(m, views, Path(pseudo_dir), Path(views_dir))
            record(files[-2:], root)
    return path


def scene_files(m: Manifest, root: Path, lens_for) -> list[Path]:
    """Every file remap_scene writes under root for the views lens_for(camera) gives."""
    files = [root / "manifest.json"]
    for name in m.ring:
        cam = m.cameras[name]
        if lens_for(cam) is cam.lens:
            continue
        files.append(root / "masks" / f"{name}.png")
        for frame in m.frames:
            if name in frame.images:
                files.append(root / "views" / f"{frame.id}_{name}.png")
            if name in frame.depth:
                files.append(root / "views" / f"{frame.id}_{name}.npy")
    return files


def remap_scene(manifest_path: Path, root: Path, lens_for) -> Path:
    """The scene seen through other cameras at the same poses, written to root/manifest.json,
    root/views/ and root/masks/: lens_for(camera) -> the Lens of its new view (the camera's own
    lens: kept as it is). Images bilinear, masks (with the pixels the old lens sees) and dense
    depths nearest; every file not remapped stays where it is, by absolute path. Each file is
    written atomically and entered in root's ledger once in place."""
    m = load_manifest(manifest_path)
    doc = json.loads(Path(manifest_path).read_text())
    doc["image_root"] = str(Path(root).resolve())
    _absolute_paths(m, doc)
    for name in m.ring:
        cam = m.cameras[name]
        view = lens_for(cam)
        if view is not cam.lens:
            record(_camera_files(m, cam, view, root, doc), root)
    path = write_json(root / "manifest.json", doc)
    record([path], root)
    return path


def _camera_files(m: Manifest, cam: Camera, view: Lens, root: Path, doc: dict) -> list[Path]:
    """A camera's view images, mask and dense depths, and its entry in doc; their paths."""
    mx, my, seen = view_map(cam.lens, view)
    entry = doc["cameras"][cam.name]
    entry.update(
        K=view.K.tolist(),
        width=view.width,
        height=view.height,
        distortion=None
        if view.model == "PINHOLE"
        else {"model": view.model, "coeffs": [float(c) for c in view.coeffs]},
    )
    mask = np.where(seen, 255, 0).astype(np.uint8)
    if cam.mask is not None:
        old = read_mask(cam.mask, size=(cam.width, cam.height)).astype(np.uint8) * 255
        mask &= cv2.remap(old, mx, my, cv2.INTER_NEAREST, borderValue=0)
    # masks apart from the views: no frame id can name a view as a camera's mask
    written = [_write_png(root / "masks" / f"{cam.name}.png", mask)]
    entry["mask"] = f"masks/{cam.name}.png"
    for i, frame in enumerate(m.frames):
        if cam.name not in frame.images:
            continue
        img = read_image(frame.images[cam.name])[..., ::-1]
        name = f"views/{frame.id}_{cam.name}"
        written.append(_write_png(root / f"{name}.png", cv2.remap(img, mx, my, cv2.INTER_LINEAR)))
        doc["frames"][i]["images"][cam.name] = f"{name}.png"
        if cam.name in frame.depth:
            depth = cv2.remap(np.load(frame.depth[cam.name]), mx, my, cv2.INTER_NEAREST)
            with atomic_path(root / f"{name}.npy") as tmp, open(tmp, "wb") as f:
                np.save(f, depth)
            written.append(root / f"{name}.npy")
            doc["frames"][i]["depth"][cam.name] = f"{name}.npy"
    return written


def _write_png(path: Path, img: np.ndarray) -> Path:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"PNG encoding failed for {path}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())
    return path


def _absolute_paths(m: Manifest, doc: dict) -> None:
    """Every file of the scene by absolute path (masks, images, dense depths, LiDAR): the new
    manifest's image_root is another folder."""
    for name, cam in m.cameras.items():
        if cam.mask is not None:
            doc["cameras"][name]["mask"] = str(cam.mask)
    for i, frame in enumerate(m.frames):
        fdoc = doc["frames"][i]
        for key, files in (("images", frame.images), ("depth", frame.depth)):
            for name, p in files.items():
                fdoc[key][name] = str(p)
        if frame.lidar is not None:
            fdoc["lidar"]["path"] = str(frame.lidar.path)


def _map_pseudo_depth(
    m: Manifest, views: Manifest, lenses: dict[str, Lens], pseudo_dir: Path, views_dir: Path
) -> None:
    """pseudo_depth.h5 of the views: each point's ray into its view's pixels, z unchanged."""
    src = pseudo_depth_path(pseudo_dir, m.scene)
    with open_cache(src, PSEUDO_DEPTH_FORMAT, manifest=m) as f:
        config = json.loads(f.attrs["config"]) if "config" in f.attrs else {}
        kept = {"points": 0, "dropped": 0}

        def fill(out: h5py.File) -> dict:
            for frame in m.frames:
                for name in m.ring:
                    key = f"{frame.id}/{name}"
                    if key in f:
                        _map_image(
                            f[key], out.create_group(key), m.cameras[name], lenses[name], kept
                        )
            return kept

        write_cache(
            pseudo_depth_path(views_dir, views.scene),
            fmt=PSEUDO_DEPTH_FORMAT,
            config={**config, "undistorted_from": m.sha256},
            manifest_sha256=views.sha256,
            scene=views.scene,
            fill=fill,
        )


def _map_image(src: h5py.Group, dst: h5py.Group, cam: Camera, view: Lens, kept: dict) -> None:
    uv = src["uv"][()].astype(np.float64)
    if cam.lens.is_pinhole:
        keep, new_uv = np.ones(len(uv), bool), uv
    else:  # the same ray, in the view's pixels
        new_uv, keep = view.project(cam.lens.unproject(uv))
        keep &= np.all((new_uv >= -0.5) & (new_uv <= [view.width - 0.5, view.height - 0.5]), 1)
    dst.attrs.update(dict(src.attrs))
    dst.attrs.update(K=view.K, model=view.model, coeffs=np.asarray(view.coeffs, np.float64))
    for name in src:
        data = new_uv if name == "uv" else src[name][()]
        dst.create_dataset(name, data=np.asarray(data)[keep].astype(src[name].dtype))
    kept["points"] += int(keep.sum())
    kept["dropped"] += int((~keep).sum())


def _copy_calibration(m: Manifest, views: Manifest, pseudo_dir: Path, views_dir: Path) -> None:
    """The scene calibration for the views: the same rotations (the views keep each camera's
    orientation), made for their manifest."""
    src = calibration_path(pseudo_dir, m.scene)
    if not src.is_file():
        return
    doc = json.loads(src.read_text())
    doc.update(scene=views.scene, manifest_sha256=views.sha256)
    write_json(calibration_path(views_dir, views.scene), doc)
