"""Deterministic synthetic surround scenes with exact metric ground truth.

A textured street (ground plane, building facades, parked and moving-lane cars, poles, end
walls) is ray-cast analytically for each camera of a moving rig. Every surface carries a
multi-octave procedural texture fixed to the 3D surface, so that a point looks the same from
every camera (SIFT can match it) and the dense depth is exact. Octaves finer than the pixel
footprint fade out (a cheap mip-map) to avoid aliasing that would differ between views.

A scene can be written with a calibration that is off (`Miscalibration`): the images are
rendered with the true rig, the manifest carries each camera's extrinsics rotated by a small
unknown rotation, the images get pixel noise and per-camera exposure gains, and cameras can
fire at offsets from the frame's timestamp while the manifest keeps one rig pose per frame.
The truth is written beside the manifest (`truth.json`), never into it.

Output layout under OUT:
    manifest.json                 sfm-pseudo/manifest@1
    truth.json                    true T_rig_from_cam per camera, the applied errors
    rgb/<camera>/<frame>.png      images
    depth/<camera>/<frame>.npy    float32 metres, z in the camera frame, 0 = invalid (sky, ego)
    masks/<camera>.png            255 = valid, 0 = the ego vehicle
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .atomic import atomic_path, write_json
from .camera_models import FISHEYE, Lens
from .errors import InputError
from .geometry import rotation_matrices
from .lock import output_lock
from .manifest import check_camera
from .manifest_doc import manifest_dict
from .owned import check_replaceable, record
from .street import make_world, render, with_passing_car, with_repeated_facades, world_at

# ---------------------------------------------------------------------------------------
# Rigs
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraSpec:
    name: str
    yaw_deg: float  # rotation about the rig's z (up) axis; 0 = forward, +90 = left
    hfov_deg: float
    position: tuple[float, float, float]  # rig frame (x fwd, y left, z up), metres
    pitch_deg: float = 0.0  # positive looks down


# Cameras sit 1.55 m above the ground, just above an ego body whose top is at 1.2 m.
PAIR = (  # the left side of the surround rig: 20 degrees of overlap, 0.9 m apart
    CameraSpec("CAM_FRONT_LEFT", 60.0, 82.0, (0.9, 0.7, 1.55)),
    CameraSpec("CAM_BACK_LEFT", 120.0, 82.0, (0.0, 0.75, 1.55)),
)
SURROUND = (
    CameraSpec("CAM_FRONT", 0.0, 66.0, (2.0, 0.0, 1.55)),
    CameraSpec("CAM_FRONT_LEFT", 60.0, 82.0, (0.9, 0.7, 1.55)),
    CameraSpec("CAM_BACK_LEFT", 120.0, 82.0, (0.0, 0.75, 1.55)),
    CameraSpec("CAM_BACK", 180.0, 70.0, (-1.2, 0.0, 1.55), pitch_deg=3.0),
    CameraSpec("CAM_BACK_RIGHT", -120.0, 82.0, (0.0, -0.75, 1.55)),
    CameraSpec("CAM_FRONT_RIGHT", -60.0, 82.0, (0.9, -0.7, 1.55)),
)


def ring_rig(n: int) -> tuple[CameraSpec, ...]:
    """The preset for `n` cameras: 2 = the left pair of the surround rig, 6 = DDAD-like,
    otherwise n evenly spaced cameras with 15 degrees of overlap between neighbours."""
    if n == 2:
        return PAIR
    if n == 6:
        return SURROUND
    if n < 2:
        raise ValueError("a rig needs at least 2 cameras")
    step = 360.0 / n
    hfov = min(step + 15.0, 120.0)
    return tuple(
        CameraSpec(
            f"CAM_{k:02d}",
            k * step,
            hfov,
            (1.5 * np.cos(np.radians(k * step)), 0.8 * np.sin(np.radians(k * step)), 1.55),
        )
        for k in range(n)
    )


def stereo_rig(baseline: float, *, hfov: float = 70.0) -> tuple[CameraSpec, CameraSpec]:
    """Two forward cameras side by side, `baseline` metres apart (a stereo rig)."""
    return (
        CameraSpec("LEFT", 0.0, hfov, (1.5, baseline / 2, 1.55)),
        CameraSpec("RIGHT", 0.0, hfov, (1.5, -baseline / 2, 1.55)),
    )


def intrinsics(
    spec: CameraSpec, width: int, height: int, *, fisheye: bool = False, xi: float = 0.0
) -> np.ndarray:
    """K with square pixels and the principal point at the image centre, whose image width spans
    hfov_deg: through a pinhole (tan), an equidistant fisheye (the angle) or the unified model
    of parameter xi (sin / (cos + xi)); the last two reach beyond 180 degrees."""
    half = np.radians(spec.hfov_deg) / 2
    if fisheye:
        radius = half
    elif xi:
        radius = np.sin(half) / (np.cos(half) + xi)
    else:
        radius = np.tan(half)
    if not radius > 0:
        raise ValueError(f"camera {spec.name}: hfov {spec.hfov_deg:g} deg is beyond this lens")
    f = (width / 2) / radius
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])


def rig_from_cam(spec: CameraSpec) -> np.ndarray:
    """T_rig_from_cam: the optical axis points along the yaw (and pitch) direction."""
    yaw, pitch = np.radians(spec.yaw_deg), np.radians(spec.pitch_deg)
    fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, fwd], axis=1)
    T[:3, 3] = spec.position
    return T


def world_from_rig(t: int, *, speed: float = 1.0) -> np.ndarray:
    """Rig trajectory: forward along the street, a gentle weave and yaw (metres per frame)."""
    yaw = 0.03 * np.sin(0.5 * t)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    T[:3, 3] = [speed * t, 0.2 * np.sin(0.3 * t), 0.0]
    return T


# ---------------------------------------------------------------------------------------
# World
# ---------------------------------------------------------------------------------------


# ---------------------------------------------------------------------------------------
# Miscalibration
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Miscalibration:
    """Errors of a synthetic rig's calibration and capture, drawn from `seed`.

    rotation_deg: every camera but the first (the reference) gets its T_rig_from_cam rotated
    about its own centre by this angle about a random axis, in the manifest only.
    noise: std of additive Gaussian pixel noise, grey levels (0-255).
    gain: per-camera exposure gains drawn uniformly from [1 - gain, 1 + gain].
    trigger_ms: each camera fires at a uniform random offset in [-trigger_ms, trigger_ms] ms
    from the frame's timestamp (the rig keeps moving); the manifest has one rig pose per frame.
    readout_ms: a rolling shutter: every camera reads its rows out over this many ms, top to
        bottom, the middle row at the camera's firing time (pinholes only).
    axis: the rotation's axis in each camera's frame (x right: a pitch; y down: a yaw), instead
    of a random one.
    """

    rotation_deg: float = 0.0
    noise: float = 0.0
    gain: float = 0.0
    trigger_ms: float = 0.0
    seed: int = 0
    readout_ms: float = 0.0
    axis: tuple[float, float, float] | None = None

    def __post_init__(self):
        for name in ("rotation_deg", "noise", "gain", "trigger_ms", "readout_ms"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"miscalibration {name} must be a finite value >= 0, got {value}")
        if self.gain >= 1:
            raise ValueError(f"miscalibration gain must be < 1, got {self.gain}")
        if self.axis is not None and not (
            len(self.axis) == 3 and np.all(np.isfinite(self.axis)) and np.linalg.norm(self.axis) > 0
        ):
            raise ValueError(f"miscalibration axis must be a non-zero 3-vector, got {self.axis}")

    def draw(self, names: list[str]) -> dict[str, dict]:
        """Per camera: rotvec (3,) radians (cam frame), gain, trigger offset in seconds."""
        rng = np.random.default_rng(10_000 + self.seed)
        out = {}
        for k, name in enumerate(names):
            axis = rng.standard_normal(3)  # drawn either way: the other draws stay what they were
            axis = np.asarray(self.axis if self.axis is not None else axis, float)
            axis /= np.linalg.norm(axis)
            angle = 0.0 if k == 0 else np.radians(self.rotation_deg)
            out[name] = {
                "rotvec": axis * angle,
                "gain": float(rng.uniform(1 - self.gain, 1 + self.gain)),
                "trigger_s": float(rng.uniform(-1, 1) * self.trigger_ms / 1000.0),
            }
        return out


FRAME_DT = 0.1  # seconds between frames (the rig moves `speed` metres per frame)


def _degrade(img: np.ndarray, gain: float, noise: float, rng: np.random.Generator) -> np.ndarray:
    if gain == 1.0 and noise == 0.0:
        return img
    out = img.astype(np.float32) * gain
    if noise > 0:
        out += rng.normal(0.0, noise, img.shape).astype(np.float32)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------
# Scene writer
# ---------------------------------------------------------------------------------------


def make_synthetic(
    out: str | Path,
    *,
    cameras: int = 6,
    frames: int = 3,
    size: tuple[int, int] = (640, 384),
    seed: int = 0,
    masks: bool = True,
    scene: str | None = None,
    miscalib: Miscalibration | None = None,
    overwrite: bool = False,
    rig: tuple[CameraSpec, ...] | None = None,
    ring_closed: bool | None = None,
    distortion: tuple[str, tuple[float, ...]] | None = None,
    passing_speed: float = 0.0,
    repeated_m: float = 0.0,
) -> Path:
    """Render a scene into `out` and return the path of its manifest (and OUT/truth.json).

    passing_speed: a car in the next lane, beside the rig at the first frame, drives this many m
    a frame period along the street (the rig drives 1; 0: no such car): an object that moves,
    which no static-world geometry explains. repeated_m: the facades on the left of the street
    wear one pattern that repeats every this many m along it (0: none), look-alikes along the
    epipolar lines.

    rig: the cameras (default ring_rig(cameras)); ring_closed: whether the last camera's pair
    with the first is a ring pair (default: with more than two cameras). distortion: (model,
    coefficients) of a lens (camera_models.MODELS) for every camera: the raw images and their
    ground-truth depths are rendered through it, pixel by pixel, and the manifest holds it; a
    fisheye's K spans the camera's hfov_deg by angle (equidistant), any other's by tangent.

    A file already at one of the scene's paths is replaced only when an earlier make-synthetic
    wrote it and nobody changed it since (the ledger of `out`, sfm_pseudo.owned), or with
    `overwrite`; else InputError before anything is written."""
    out = Path(out)
    width, height = size
    specs = tuple(rig) if rig is not None else ring_rig(cameras)
    cameras = len(specs)
    model, coeffs = distortion or ("PINHOLE", ())
    if miscalib is not None and miscalib.readout_ms > 0 and model != "PINHOLE":
        raise ValueError("a rolling shutter (readout_ms) is rendered for pinholes only")
    Ks = _checked_intrinsics(out, specs, size, model, coeffs)
    lenses = {
        n: Lens(K=K, width=width, height=height, model=model, coeffs=np.asarray(coeffs, float))
        for n, K in Ks.items()
    }
    files = _scene_files(out, [s.name for s in specs], frames, masks)
    # one writer at a time (two renders into one folder would mix their scenes); each file
    # enters the ledger once it is written, so an interrupted render can be run again
    with output_lock(out, "make-synthetic"):
        check_replaceable(files, out, overwrite=overwrite)
        return _render_scene(
            out,
            specs,
            Ks,
            lenses,
            frames=frames,
            seed=seed,
            masks=masks,
            scene=scene,
            miscalib=miscalib,
            ring_closed=ring_closed,
            model=model,
            coeffs=coeffs,
            passing_speed=passing_speed,
            repeated_m=repeated_m,
        )


def _checked_intrinsics(out: Path, specs, size, model: str, coeffs) -> dict[str, np.ndarray]:
    """Each camera's K, the camera as the manifest will state it checked by the manifest's own
    reader (field of view, lens over the image): make-synthetic writes only what every other
    verb loads. InputError naming the manifest and the field, before anything is written."""
    xi = float(coeffs[0]) if model == "MEI" else 0.0
    Ks = {}
    for s in specs:
        where = f"cameras.{s.name}.K"
        try:
            Ks[s.name] = intrinsics(s, *size, fisheye=model in FISHEYE, xi=xi)
        except ValueError as exc:
            raise InputError(out / "manifest.json", where, str(exc)) from None
        lens = None if model == "PINHOLE" else {"model": model, "coeffs": list(map(float, coeffs))}
        doc = {"width": size[0], "height": size[1], "K": Ks[s.name].tolist(), "distortion": lens}
        check_camera(out / "manifest.json", s.name, {**doc, "T_rig_from_cam": np.eye(4).tolist()})
    return Ks


def _render_scene(
    out: Path,
    specs,
    Ks,
    lenses,
    *,
    frames,
    seed,
    masks,
    scene,
    miscalib,
    ring_closed,
    model,
    coeffs,
    passing_speed=0.0,
    repeated_m=0.0,
) -> Path:
    """make_synthetic's render and writes, under its lock; the manifest's path."""
    width, height = next(iter(lenses.values())).width, next(iter(lenses.values())).height
    cameras = len(specs)
    rigs = {s.name: rig_from_cam(s) for s in specs}
    errors = (miscalib or Miscalibration()).draw([s.name for s in specs])
    frames_doc, ego_masks = _render_frames(
        out, specs, Ks, lenses, rigs, errors, frames=frames, seed=seed, miscalib=miscalib,
        passing_speed=passing_speed, repeated_m=repeated_m,
    )  # fmt: skip
    cams_doc = {}
    for s in specs:
        stated = rigs[s.name].copy()  # what the manifest claims: rotated about the camera centre
        stated[:3, :3] = stated[:3, :3] @ rotation_matrices(errors[s.name]["rotvec"])
        lens = None if model == "PINHOLE" else {"model": model, "coeffs": list(map(float, coeffs))}
        cams_doc[s.name] = {"width": width, "height": height, "K": Ks[s.name]}
        cams_doc[s.name].update(distortion=lens, T_rig_from_cam=stated)
        if masks:
            path = _write_png(
                out / "masks" / f"{s.name}.png",
                np.where(ego_masks[s.name], 0, 255).astype(np.uint8),
            )
            cams_doc[s.name]["mask"] = path.relative_to(out).as_posix()
            record([path], out)
    doc = manifest_dict(
        dataset="synthetic",
        scene=scene or f"synthetic_{cameras}cam_seed{seed}",
        cameras=cams_doc,
        ring=[s.name for s in specs],
        frames=frames_doc,
        ring_closed=cameras > 2 if ring_closed is None else ring_closed and cameras > 2,
    )
    doc["synthetic"] = {"seed": seed, "cameras": cameras, "frames": frames, "size": [width, height]}
    for key, value in (("passing_speed", passing_speed), ("repeated_m", repeated_m)):
        if value:
            doc["synthetic"][key] = value
    truth = {
        "T_rig_from_cam": {s.name: rigs[s.name].tolist() for s in specs},
        "miscalibration": None
        if miscalib is None
        else {
            "config": dataclasses.asdict(miscalib),
            "cameras": {
                k: {**v, "rotvec": list(map(float, v["rotvec"]))} for k, v in errors.items()
            },
        },
    }
    record([write_json(out / "truth.json", truth)], out)
    path = write_json(out / "manifest.json", doc)
    record([path], out)
    return path


def _render_frames(
    out, specs, Ks, lenses, rigs, errors, *, frames, seed, miscalib, passing_speed, repeated_m
):
    """Each frame's images and depths (written, and entered in the ledger one by one): the
    manifest's frames and each camera's ego mask. The passing car is where it is when each
    camera fires (at its trigger time; a rolling shutter's rows see it there too)."""
    street = make_world(seed)
    street = with_repeated_facades(street, repeated_m) if repeated_m else street
    street = with_passing_car(street) if passing_speed else street
    rng = np.random.default_rng(20_000 + (miscalib.seed if miscalib else 0))
    frames_doc, ego_masks = [], {}
    for t in range(frames):
        fid = f"{t:06d}"
        images, depths = {}, {}
        for s in specs:
            # the rig when this camera fired (row by row with a rolling shutter)
            fired = t + errors[s.name]["trigger_s"] / FRAME_DT
            readout = (miscalib.readout_ms if miscalib else 0.0) / 1000.0 / FRAME_DT
            world = world_at(street, fired, passing_speed)
            img, depth, ego = _render_camera(
                world, Ks[s.name], rigs[s.name], lenses[s.name], fired, readout
            )
            img = _degrade(img, errors[s.name]["gain"], miscalib.noise if miscalib else 0.0, rng)
            images[s.name] = _write_png(out / "rgb" / s.name / f"{fid}.png", img[..., ::-1])
            depths[s.name] = _write_npy(out / "depth" / s.name / f"{fid}.npy", depth)
            ego_masks.setdefault(s.name, ego)
            record([images[s.name], depths[s.name]], out)  # ours once in place
        frames_doc.append(
            {
                "id": fid,
                "timestamp": 0.1 * t,
                "images": _rel(images, out),
                "T_world_from_rig": world_from_rig(t),
                "depth": _rel(depths, out),
            }
        )
    return frames_doc, ego_masks


SHUTTER_ROWS = 4  # a rolling shutter is rendered in bands of this many rows, each at its time


def _render_camera(world, K, rig, lens, fired: float, readout: float):
    """One camera's image, depth and ego mask, fired at time `fired` (frame periods); with a
    rolling shutter (readout > 0, frame periods over the whole image) each band of rows is cast
    from where the rig was when that band was read, the middle row at `fired`."""
    if readout == 0:
        wr = world_from_rig(fired)
        return render(world, K, wr @ rig, lens.width, lens.height, world_from_rig=wr, lens=lens)
    parts = []
    for r0 in range(0, lens.height, SHUTTER_ROWS):
        r1 = min(r0 + SHUTTER_ROWS, lens.height)
        wr = world_from_rig(fired + readout * ((r0 + r1) / 2 / lens.height - 0.5))
        K_band = K.copy()
        K_band[1, 2] -= r0
        parts.append(render(world, K_band, wr @ rig, lens.width, r1 - r0, world_from_rig=wr))
    return tuple(np.concatenate(p, axis=0) for p in zip(*parts))


def _scene_files(out: Path, names: list[str], frames: int, masks: bool) -> list[Path]:
    """Every file make_synthetic writes under `out`."""
    files = [out / "manifest.json", out / "truth.json"]
    files += [
        out / kind / n / f"{t:06d}.{ext}"
        for t in range(frames)
        for n in names
        for kind, ext in (("rgb", "png"), ("depth", "npy"))
    ]
    return files + ([out / "masks" / f"{n}.png" for n in names] if masks else [])


def read_truth(manifest_path: str | Path) -> dict:
    """The truth.json beside a synthetic manifest: {camera: true T_rig_from_cam (4, 4)} and
    errors."""
    doc = json.loads((Path(manifest_path).parent / "truth.json").read_text())
    doc["T_rig_from_cam"] = {k: np.array(v) for k, v in doc["T_rig_from_cam"].items()}
    return doc


def _rel(paths: dict[str, Path], root: Path) -> dict[str, str]:
    return {k: p.relative_to(root).as_posix() for k, p in paths.items()}


def _write_png(path: Path, img: np.ndarray) -> Path:
    with atomic_path(path) as tmp:
        ok, buf = cv2.imencode(".png", img)
        if not ok:
            raise OSError(f"cannot encode {path}")
        tmp.write_bytes(buf.tobytes())
    return path


def _write_npy(path: Path, arr: np.ndarray) -> Path:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, arr)
    return path
