"""The `sfm-pseudo/manifest@1` scene manifest: typed objects and a validating loader.

A manifest describes one scene: the cameras of the rig (intrinsics, extrinsics, masks), the
ring order in which neighbouring cameras overlap, and the frames (one image per camera, with
optional world poses, LiDAR and dense ground truth). See docs/formats.md for the contract and
`data_manifests/manifest.schema.json` for its JSON Schema.

Every fault is reported as a ManifestError naming the file, the JSON path and the reason, e.g.
``scene.json: cameras.CAMERA_05.K: not upper triangular``.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import geometry as geo
from .camera_models import MODELS, Lens, check_lens
from .errors import InputError, ManifestError
from .gt import check_depth_file
from .images import image_size, mask_problem
from .manifest_doc import (
    FORMAT,
    DuplicateKey,
    as_tuple,
    expand_root,
    name_problem,
    scene_name_problem,
    type_name,
    unique_keys,
)

LIDAR_FORMATS = ("dgp-npz", "nuscenes-bin", "npy")
# COLMAP's model names (camera_models.MODELS); PINHOLE is a null distortion
DISTORTION_MODELS = tuple(name for name in MODELS if name != "PINHOLE")
ROTATION_TOL = 1e-4


@dataclass(frozen=True)
class Distortion:
    model: str
    coeffs: np.ndarray  # (K,) float64


@dataclass(frozen=True, eq=False)
class Camera:
    name: str
    width: int
    height: int
    K: np.ndarray  # (3, 3) float64
    rig_from_cam: np.ndarray  # (4, 4) float64
    distortion: Distortion | None = None
    mask: Path | None = None  # absolute path of the occlusion mask PNG (255 = valid)

    @functools.cached_property
    def lens(self) -> Lens:
        """K and the lens model (camera_models.Lens): raw pixels <-> rays. Made once per camera
        (the hot paths ask for it per image)."""
        d = self.distortion
        return Lens(
            K=self.K,
            width=self.width,
            height=self.height,
            model=d.model if d else "PINHOLE",
            coeffs=d.coeffs if d else np.zeros(0),
        )


@dataclass(frozen=True, eq=False)
class Lidar:
    path: Path
    format: str
    world_from_lidar: np.ndarray | None = None  # (4, 4)
    rig_from_lidar: np.ndarray | None = None  # (4, 4)


@dataclass(frozen=True, eq=False)
class Frame:
    id: str
    images: dict[str, Path]  # camera -> absolute image path
    timestamp: float | None = None
    world_from_rig: np.ndarray | None = None  # (4, 4)
    world_from_cam: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (4, 4)
    lidar: Lidar | None = None
    depth: dict[str, Path] = field(default_factory=dict)  # camera -> dense GT .npy

    def world_from_camera(self, camera: Camera) -> np.ndarray | None:
        """This camera's world pose at this frame: its own pose if given, else rig pose x calib."""
        if camera.name in self.world_from_cam:
            return self.world_from_cam[camera.name]
        if self.world_from_rig is not None:
            return self.world_from_rig @ camera.rig_from_cam
        return None


@dataclass(frozen=True, eq=False)
class Manifest:
    file: Path
    dataset: str
    scene: str
    image_root: Path
    cameras: dict[str, Camera]
    ring: tuple[str, ...]
    frames: tuple[Frame, ...]
    sha256: str
    ring_closed: bool = True

    def pairs(self) -> list[tuple[str, str]]:
        """Spatial pairs (ring[i], ring[i+1]); the closing pair only for a closed ring of > 2."""
        n = len(self.ring)
        last = n if (self.ring_closed and n > 2) else n - 1
        return [(self.ring[i], self.ring[(i + 1) % n]) for i in range(last)]

    def cam_from_cam(
        self, frame: Frame, *, src: str, dst: str, use_world_poses: bool = True
    ) -> np.ndarray:
        """T_dst_from_src (4, 4): per-frame world poses when both exist, else static calibration."""
        a, b = self.cameras[src], self.cameras[dst]
        if use_world_poses:
            wa, wb = frame.world_from_camera(a), frame.world_from_camera(b)
            if wa is not None and wb is not None:
                return geo.relative_pose(wa, wb)
        return geo.relative_pose(a.rig_from_cam, b.rig_from_cam)


# --------------------------------------------------------------------------------------
# Loading and validation
# --------------------------------------------------------------------------------------


def load_manifest(
    path: str | Path, *, check_images: bool = True, strict_paths: bool = False
) -> Manifest:
    """Read and validate a manifest.

    check_images: also require every image to exist with the declared size (header only).
    strict_paths: refuse paths that resolve outside `image_root` (for example through '..').
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ManifestError(path, "", f"cannot read manifest ({exc.strerror})") from None
    try:
        doc = json.loads(raw, object_pairs_hook=unique_keys)
    except DuplicateKey as exc:
        raise ManifestError(
            path,
            "",
            f"key '{exc.args[0]}' appears twice in one object (JSON keeps only the "
            "last: a camera or frame would silently vanish)",
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ManifestError(path, "", f"invalid JSON ({exc})") from None
    except RecursionError:
        raise ManifestError(path, "", "invalid JSON (nested too deeply)") from None
    reader = _Reader(path, strict_paths=strict_paths)
    manifest = reader.manifest(doc, hashlib.sha256(raw).hexdigest())
    if check_images:
        reader.check_images(manifest)
    return manifest


def check_camera(file: str | Path, name: str, doc: dict) -> None:
    """ManifestError naming `file` and the field unless `doc` is a camera the loader takes (a
    writer's check before it writes a manifest: its files need not exist yet)."""
    _Reader(Path(file), strict_paths=False).camera(name, doc)


class _Reader:
    """Walks the JSON document, keeping the JSON path of every value for error messages."""

    def __init__(self, file: Path, *, strict_paths: bool):
        self.file = file
        self.strict_paths = strict_paths
        self.root = Path(".")

    def fail(self, where: str, reason: str):
        raise ManifestError(self.file, where, reason)

    # -- primitive values ----------------------------------------------------------------

    def get(
        self,
        obj: dict,
        key: str,
        where: str,
        types,
        *,
        required: bool = True,
        nullable: bool = False,
    ):
        here = f"{where}.{key}" if where else key
        if key not in obj:
            if required:
                self.fail(here, "missing field")
            return None
        value = obj[key]
        if value is None:
            if nullable or not required:
                return None
            self.fail(here, "must not be null")
        if isinstance(value, bool) and bool not in as_tuple(types):
            self.fail(here, f"expected {type_name(types)}, got a boolean")
        if not isinstance(value, types):
            self.fail(here, f"expected {type_name(types)}, got {type(value).__name__}")
        if isinstance(value, float) and not math.isfinite(value):
            self.fail(here, "not a finite number")
        return value

    def matrix(self, value: Any, where: str, shape: tuple[int, int]) -> np.ndarray:
        if not (
            isinstance(value, list)
            and len(value) == shape[0]
            and all(isinstance(r, list) and len(r) == shape[1] for r in value)
        ):
            self.fail(where, f"expected a {shape[0]}x{shape[1]} matrix (list of rows)")
        if not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for r in value for x in r
        ):
            self.fail(where, "matrix entries must be numbers")
        m = np.asarray(value, dtype=np.float64)
        if not np.all(np.isfinite(m)):
            self.fail(where, "contains NaN or infinity")
        return m

    def rigid(self, value: Any, where: str) -> np.ndarray:
        T = self.matrix(value, where, (4, 4))
        if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
            self.fail(where, "last row must be [0, 0, 0, 1]")
        R = T[:3, :3]
        err = np.abs(R.T @ R - np.eye(3)).max()
        if err > ROTATION_TOL:
            self.fail(
                where, f"rotation not orthonormal (|R^T R - I| = {err:.2e} > {ROTATION_TOL:g})"
            )
        if np.linalg.det(R) < 0:
            self.fail(where, "rotation has determinant -1 (a reflection)")
        return T

    def intrinsics(self, value: Any, where: str, size: tuple[int, int]) -> np.ndarray:
        K = self.matrix(value, where, (3, 3))
        if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0:
            self.fail(where, "not upper triangular")
        if K[2, 2] != 1:
            self.fail(where, "K[2][2] must be 1")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            self.fail(where, "focal lengths must be positive")
        for f, extent, axis in ((K[0, 0], size[0], "horizontal"), (K[1, 1], size[1], "vertical")):
            fov = np.degrees(2 * np.arctan(extent / (2 * f)))
            if not MIN_FOV_DEG <= fov <= MAX_FOV_DEG:
                self.fail(
                    where,
                    f"focal length {f:g} px gives a {axis} field of view of {fov:.3g} deg over "
                    f"{extent} px (a pinhole camera has {MIN_FOV_DEG:g}-{MAX_FOV_DEG:g})",
                )
        if np.abs(K[:2, :2]).max() > 1e12 or np.abs(K[:2, 2]).max() > 1e12:
            self.fail(where, "entries beyond 1e12 px")
        return K

    def file_path(self, value: Any, where: str) -> Path:
        if not isinstance(value, str) or not value:
            self.fail(where, "expected a non-empty path string")
        try:
            p = (self.root / value).resolve()
        except (RuntimeError, OSError) as exc:  # a symlink loop
            self.fail(where, f"path '{value}' cannot be resolved ({exc})")
        if self.strict_paths and not p.is_relative_to(self.root.resolve()):
            self.fail(where, f"path '{value}' leaves image_root (strict paths)")
        return p

    # -- document structure --------------------------------------------------------------

    def manifest(self, doc: Any, sha256: str) -> Manifest:
        if not isinstance(doc, dict):
            self.fail("", "top level must be a JSON object")
        fmt = self.get(doc, "format", "", str)
        if fmt != FORMAT:
            self.fail("format", f"expected '{FORMAT}', got '{fmt}'")
        root = expand_root(self.get(doc, "image_root", "", str, required=False) or ".", self.fail)
        self.root = (self.file.parent / root).resolve()
        cams_doc = self.get(doc, "cameras", "", dict)
        if not cams_doc:
            self.fail("cameras", "no cameras")
        cameras = {name: self.camera(name, c) for name, c in cams_doc.items()}
        ring = self.ring(self.get(doc, "ring", "", list), cameras)
        closed = self.get(doc, "ring_closed", "", bool, required=False)
        frames_doc = self.get(doc, "frames", "", list)
        frames = tuple(self.frame(i, f, cameras) for i, f in enumerate(frames_doc))
        seen: dict[str, int] = {}
        for i, fr in enumerate(frames):
            if fr.id in seen:
                self.fail(
                    f"frames[{i}].id", f"duplicate frame id '{fr.id}' (also frames[{seen[fr.id]}])"
                )
            seen[fr.id] = i
            missing = [c for c in ring if c not in fr.images]
            if missing:  # the networks take every view of a frame; a pair needs both images
                self.fail(
                    f"frames[{i}].images.{missing[0]}", "missing: every ring camera has an image"
                )
        return Manifest(
            file=self.file.resolve(),
            dataset=self.get(doc, "dataset", "", str),
            scene=self.scene(self.get(doc, "scene", "", str)),
            image_root=self.root,
            cameras=cameras,
            ring=ring,
            frames=frames,
            sha256=sha256,
            ring_closed=True if closed is None else closed,
        )

    def scene(self, name: str) -> str:
        problem = scene_name_problem(name)
        if problem:
            self.fail("scene", problem)
        return name

    def camera(self, name: str, c: Any) -> Camera:
        w = f"cameras.{name}"
        if name_problem(name, "camera name"):
            self.fail(w, name_problem(name, "camera name"))
        if not isinstance(c, dict):
            self.fail(w, "expected an object")
        width, height = self.get(c, "width", w, int), self.get(c, "height", w, int)
        for key, v in (("width", width), ("height", height)):
            if v <= 0:
                self.fail(f"{w}.{key}", "must be positive")
        dist = self.get(c, "distortion", w, dict, required=False)
        mask = self.get(c, "mask", w, str, required=False)
        K = self.intrinsics(self.get(c, "K", w, list), f"{w}.K", (width, height))
        return Camera(
            name=name,
            width=width,
            height=height,
            K=K,
            rig_from_cam=self.rigid(self.get(c, "T_rig_from_cam", w, list), f"{w}.T_rig_from_cam"),
            distortion=None
            if dist is None
            else self.distortion(dist, f"{w}.distortion", K, (width, height)),
            mask=None if mask is None else self.file_path(mask, f"{w}.mask"),
        )

    def distortion(self, d: dict, where: str, K: np.ndarray, size: tuple[int, int]) -> Distortion:
        """A lens model: a known name, its number of finite coefficients, and a mapping that
        stays monotonic out to the image's corners (camera_models.check_lens)."""
        extra = sorted(set(d) - {"model", "coeffs"})
        if extra:  # a k3 beside the list would be ignored: the model names every coefficient
            self.fail(f"{where}.{extra[0]}", "unknown key: a lens is its model and its coeffs")
        model = self.get(d, "model", where, str)
        if model not in DISTORTION_MODELS:
            self.fail(
                f"{where}.model", f"unknown model '{model}' (one of {', '.join(DISTORTION_MODELS)})"
            )
        coeffs = self.get(d, "coeffs", where, list)
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in coeffs) or (
            not all(abs(x) < 1e300 and math.isfinite(x) for x in coeffs)  # a big int: no float
        ):
            self.fail(f"{where}.coeffs", "coefficients must be finite numbers")
        coeffs = np.asarray(coeffs, dtype=np.float64)
        problem = check_lens(model, coeffs, K, *size)
        if problem:
            self.fail(f"{where}.coeffs", problem)
        return Distortion(model, coeffs)

    def ring(self, ring: list, cameras: dict) -> tuple[str, ...]:
        if len(ring) < 2:
            self.fail("ring", f"needs at least 2 cameras, got {len(ring)}")
        for i, name in enumerate(ring):
            if not isinstance(name, str):
                self.fail(f"ring[{i}]", f"expected a camera name, got {type(name).__name__}")
            if name not in cameras:
                self.fail(f"ring[{i}]", f"unknown camera '{name}'")
        if len(set(ring)) != len(ring):
            self.fail("ring", "names a camera twice")
        return tuple(ring)

    def frame(self, i: int, f: Any, cameras: dict) -> Frame:
        w = f"frames[{i}]"
        if not isinstance(f, dict):
            self.fail(w, "expected an object")
        fid = self.get(f, "id", w, (str, int))
        if name_problem(str(fid), "frame id"):
            self.fail(f"{w}.id", name_problem(str(fid), "frame id"))
        images_doc = self.get(f, "images", w, dict)
        if not images_doc:
            self.fail(f"{w}.images", "no images")
        images = {}
        for cam, p in images_doc.items():
            if cam not in cameras:
                self.fail(f"{w}.images.{cam}", f"unknown camera '{cam}'")
            images[cam] = self.file_path(p, f"{w}.images.{cam}")
        rig = self.get(f, "T_world_from_rig", w, list, required=False)
        per_cam = self.get(f, "T_world_from_cam", w, dict, required=False) or {}
        for cam in per_cam:
            if cam not in cameras:
                self.fail(f"{w}.T_world_from_cam.{cam}", f"unknown camera '{cam}'")
        lidar = self.get(f, "lidar", w, dict, required=False)
        depth = self.get(f, "depth", w, dict, required=False) or {}
        for cam in depth:
            if cam not in cameras:
                self.fail(f"{w}.depth.{cam}", f"unknown camera '{cam}'")
        return Frame(
            id=str(fid),
            images=images,
            timestamp=self.get(f, "timestamp", w, (int, float), required=False),
            world_from_rig=None if rig is None else self.rigid(rig, f"{w}.T_world_from_rig"),
            world_from_cam={
                c: self.rigid(m, f"{w}.T_world_from_cam.{c}") for c, m in per_cam.items()
            },
            lidar=None if lidar is None else self.lidar(lidar, f"{w}.lidar"),
            depth={c: self.file_path(p, f"{w}.depth.{c}") for c, p in depth.items()},
        )

    def lidar(self, d: dict, where: str) -> Lidar:
        fmt = self.get(d, "format", where, str)
        if fmt not in LIDAR_FORMATS:
            self.fail(
                f"{where}.format",
                f"unknown LiDAR format '{fmt}' (one of {', '.join(LIDAR_FORMATS)})",
            )
        wl = self.get(d, "T_world_from_lidar", where, list, required=False)
        rl = self.get(d, "T_rig_from_lidar", where, list, required=False)
        return Lidar(
            path=self.file_path(self.get(d, "path", where, str), f"{where}.path"),
            format=fmt,
            world_from_lidar=None if wl is None else self.rigid(wl, f"{where}.T_world_from_lidar"),
            rig_from_lidar=None if rl is None else self.rigid(rl, f"{where}.T_rig_from_lidar"),
        )

    # -- files on disk -------------------------------------------------------------------

    def check_images(self, m: Manifest) -> None:
        """Every image exists and has its camera's size, and so has every mask; dense GT files
        are float arrays of that size and LiDAR .npy files (N, 3+) (headers only)."""
        for i, fr in enumerate(m.frames):
            for cam, p in fr.images.items():
                where = f"frames[{i}].images.{cam}"
                self.check_size(p, where, m.cameras[cam])
        for i, fr in enumerate(m.frames):
            for cam, p in fr.depth.items():
                try:
                    check_depth_file(p, m.cameras[cam])
                except InputError as exc:
                    self.fail(f"frames[{i}].depth.{cam}", f"{exc.reason} ({p})")
            if fr.lidar is not None and fr.lidar.format == "npy":
                self.check_points(fr.lidar.path, f"frames[{i}].lidar.path")
        for name, cam in m.cameras.items():
            if cam.mask is not None:
                self.check_size(cam.mask, f"cameras.{name}.mask", cam)
                problem = mask_problem(cam.mask, (cam.width, cam.height))
                if problem:
                    self.fail(f"cameras.{name}.mask", f"{problem} ({cam.mask})")

    def check_size(self, p: Path, where: str, c: Camera) -> None:
        """An image (or mask) file that exists, decodes its header, and has camera c's size."""
        try:
            if p.is_dir():
                self.fail(where, f"a folder, not an image ({p})")
            if not p.is_file():
                self.fail(where, f"file not found ({p})")
            w, h = image_size(p)
        except InputError as exc:
            self.fail(where, f"{exc.reason} ({p})")
        except OSError as exc:  # a symlink loop, a name too long, ...
            self.fail(where, f"cannot be read ({exc.strerror or exc}: {p})")
        if (w, h) != (c.width, c.height):
            self.fail(where, f"image is {w}x{h}, camera {c.name} declares {c.width}x{c.height}")

    def check_points(self, p: Path, where: str) -> None:
        try:
            pts = np.load(p, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as exc:
            self.fail(where, f"not a readable .npy point cloud ({exc})")
        if pts.ndim != 2 or pts.shape[1] < 3 or not np.issubdtype(pts.dtype, np.floating):
            self.fail(
                where,
                f"expected (N, 3+) floating-point points, found {pts.shape} {pts.dtype} ({p})",
            )


MIN_FOV_DEG, MAX_FOV_DEG = 0.01, 179.0  # a focal length outside this field of view is no camera
