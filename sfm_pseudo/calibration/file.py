"""calibration.json and a rig's NAME.calibration.json: their formats and their one reader,
which every consumer imports (triangulate, export-colmap, evaluate-pseudo, the diagnosis,
depth_train's data).

The file (`sfm-pseudo/calibration@1`, docs/formats.md): per camera the rotation (rotvec,
radians, camera frame: T_rig_from_cam' = T_rig_from_cam [R | 0]) and its angle in degrees, the
refined T_rig_from_cam, per pair the epipolar residual before/after, the held-out check,
warnings and notes. `calibrate` (sfm_pseudo/calibrate.py) writes it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import __version__
from ..atomic import write_json
from ..cache import (
    PSEUDO_DEPTH_FORMAT,
    calibration_path,
    canonical,
    check_made_for,
    check_ours,
    open_cache,
    pseudo_depth_path,
    same_release,
)
from ..config import MAX_ROTATION_DEG
from ..errors import CacheError
from ..geometry import rotation_matrices
from ..manifest import Manifest

CALIBRATION_FORMAT = "sfm-pseudo/calibration@1"
RIG_CALIBRATION_FORMAT = "sfm-pseudo/rig-calibration@1"

# given rotations of one camera in two scenes closer than this (degrees) are one rig's
RIG_ROTATION_TOL_DEG = 0.05


def describe(m: Manifest) -> dict:
    """The rig of a manifest, as JSON: the ring and, per camera, size, K, lens and the given
    rotation R_rig_from_cam (the centre is kept apart: not part of the rig's identity)."""
    cameras = {}
    for name in m.ring:
        c = m.cameras[name]
        lens = None if c.distortion is None else [c.distortion.model, list(c.distortion.coeffs)]
        cameras[name] = {
            "size": [c.width, c.height],
            "K": np.asarray(c.K, float).tolist(),
            "distortion": lens,
            "R_rig_from_cam": np.asarray(c.rig_from_cam[:3, :3], float).tolist(),
            "centre_m": np.asarray(c.rig_from_cam[:3, 3], float).tolist(),
        }
    return {"ring": list(m.ring), "cameras": cameras}


def difference(rig: dict, other: dict) -> tuple[str, str] | None:
    """(field, why) of the first way `other` is not the rig `rig` (both from `describe`), or
    None when they are one rig."""
    if other["ring"] != rig["ring"]:
        return "ring", f"cameras {', '.join(other['ring'])}, not {', '.join(rig['ring'])}"
    for name in rig["ring"]:
        a, b = rig["cameras"][name], other["cameras"][name]
        where = f"cameras.{name}"
        if a["size"] != b["size"]:
            return (
                f"{where}.width",
                f"{b['size'][0]}x{b['size'][1]}, not {a['size'][0]}x{a['size'][1]}",
            )
        if not np.allclose(a["K"], b["K"], rtol=1e-9, atol=1e-9):
            return (
                f"{where}.K",
                f"{np.round(b['K'], 3).tolist()}, not {np.round(a['K'], 3).tolist()}",
            )
        if not _same_lens(a["distortion"], b["distortion"]):
            return f"{where}.distortion", f"{b['distortion']}, not {a['distortion']}"
        angle = rotation_angle_deg(np.array(a["R_rig_from_cam"]), np.array(b["R_rig_from_cam"]))
        if angle > RIG_ROTATION_TOL_DEG:
            return (
                f"{where}.T_rig_from_cam",
                f"its rotation is {angle:.3f} deg from the rig's (one rig within "
                f"{RIG_ROTATION_TOL_DEG:g} deg)",
            )
    return None


def _same_lens(a: list | None, b: list | None) -> bool:
    """Two lenses of `describe` ([model, coefficients] or None, a pinhole) are the same."""
    if a is None or b is None:
        return a is b
    return a[0] == b[0] and np.allclose(a[1], b[1], rtol=1e-9, atol=1e-12)


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """The angle (degrees) of the rotation between two (3, 3) rotations."""
    cos = (np.trace(Ra.T @ Rb) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def write_calibration(path: Path, m: Manifest, config: dict, doc: dict) -> Path:
    """Write calibration.json (atomically, over a file of this tool's only): the header that
    keys the cache (format, release, manifest, config, scene), then the solver's `doc`."""
    check_ours(path)
    header = {
        "format": CALIBRATION_FORMAT,
        "version": __version__,
        "manifest_sha256": m.sha256,
        "config": canonical(config),
        "scene": m.scene,
    }
    return write_json(path, {**header, **doc})


def load_rotations(path: Path, m: Manifest) -> np.ndarray:
    """The applied corrections of a calibration.json as (C, 3, 3) in ring order (identity where
    the correction was refused), for training and the COLMAP export (see load_calibration)."""
    return load_calibration(path, m)[0]


def used_rotations(out_dir: Path, m: Manifest) -> np.ndarray:
    """(C, 3, 3) the rotations that OUT/<scene>/pseudo_depth.h5 was triangulated with (its
    config's `calibration`: the scene's own or a rig's, whichever triangulate used; identity
    when it ran without calibration), else the applied ones of OUT/<scene>/calibration.json,
    else identity: what reads the pseudo depths together with the cameras (training, the
    COLMAP export) sees the cameras the depths were made with. A calibration.json there is
    checked either way (load_calibration's CacheError)."""
    identity = np.repeat(np.eye(3)[None], len(m.ring), 0)
    cal = calibration_path(out_dir, m.scene)
    # a calibration.json beside the depths is checked either way: another scene's, or one
    # over its bound, says the folder is not what it claims
    own = load_rotations(cal, m) if cal.is_file() else identity
    path = pseudo_depth_path(out_dir, m.scene)
    if not path.is_file():
        return own
    with open_cache(path, PSEUDO_DEPTH_FORMAT, manifest=m) as f:
        try:
            config = json.loads(f.attrs["config"])
            R = np.asarray(config.get("calibration", identity), np.float64)
        except (KeyError, ValueError, TypeError, AttributeError) as exc:
            raise CacheError(path, "config.calibration", f"not readable ({exc})") from None
    orthonormal = R.shape == identity.shape and np.all(np.isfinite(R))
    if not orthonormal or not np.allclose(np.einsum("cji,cjk->cik", R, R), identity, atol=1e-6):
        raise CacheError(path, "config.calibration", "not a rotation per camera of the ring")
    return R


def load_calibration(path: Path, m: Manifest) -> tuple[np.ndarray, list[int]]:
    """(the applied corrections (C, 3, 3) in ring order, the ring pairs that fit worse under
    them and are not triangulated): the one reader of calibration.json. CacheError naming the
    file and the field unless it is of this format and release, made for this scene and
    manifest version, and every correction finite and within the bound it was fitted under (at
    most MAX_ROTATION_DEG)."""
    doc = _read(path, CALIBRATION_FORMAT)
    check_made_for(path, doc, m)
    return _corrections(path, doc, m)


def load_timing(path: Path, m: Manifest) -> np.ndarray | None:
    """(C,) the applied trigger offsets of a calibration.json in frame periods, ring order
    (`timing`, verify.decide_timing), or None where it applied none (a file of an earlier
    release has no `timing`). CacheError naming the file and the field unless they are finite
    and within half a frame period."""
    doc = _read(path, CALIBRATION_FORMAT)
    check_made_for(path, doc, m)
    timing = doc.get("timing") or {}
    if timing.get("applied") is not True:
        return None
    try:
        dt = np.asarray(timing["dt_frames"], np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise CacheError(path, "timing.dt_frames", f"missing or malformed ({exc})") from None
    if dt.shape != (len(m.ring),) or not np.all(np.isfinite(dt)) or np.abs(dt).max() > 0.5:
        raise CacheError(
            path, "timing.dt_frames", "not a finite offset within half a frame per camera"
        )
    return dt


def _read(path: Path, fmt: str) -> dict:
    """A calibration file's document: CacheError naming the file and the field unless it is
    JSON of format `fmt` and of this release."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise CacheError(path, "", f"not a readable calibration ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise CacheError(path, "format", f"expected '{fmt}', found '{found}'")
    if not same_release(doc.get("version")):
        raise CacheError(
            path,
            "version",
            f"written by sfm-pseudo {doc.get('version')}, this is {__version__}: rerun calibrate",
        )
    return doc


def _corrections(path: Path, doc: dict, m: Manifest) -> tuple[np.ndarray, list[int]]:
    """The applied corrections and the pairs that fit worse of a calibration document, checked
    (finite, within their fit's bound, pairs of m's ring)."""
    try:
        bound = json.loads(doc["config"])["calibrate"]["max_rotation_deg"]
        rotvec = np.array(
            [
                doc["cameras"][name]["rotvec"] if doc["applied"] else [0.0, 0.0, 0.0]
                for name in m.ring
            ],
            np.float64,
        )
        worse = sorted(
            int(k)
            for k, p in doc["pairs"].items()
            if k.isdigit() and isinstance(p, dict) and p.get("worse") is True
        )
    except ValueError as exc:
        raise CacheError(path, "", f"not a readable calibration ({exc})") from None
    except (KeyError, TypeError) as exc:
        raise CacheError(path, f"{exc}", "missing or malformed") from None
    if rotvec.shape != (len(m.ring), 3) or not np.all(np.isfinite(rotvec)):
        raise CacheError(path, "cameras.*.rotvec", "not a finite 3-vector per camera")
    if not isinstance(bound, (int, float)) or not 0 < bound <= MAX_ROTATION_DEG:
        raise CacheError(
            path,
            "config.calibrate.max_rotation_deg",
            f"{bound!r} is not in (0, {MAX_ROTATION_DEG:g}]",
        )
    angles = np.degrees(np.linalg.norm(rotvec, axis=1))
    if np.any(angles > bound + 1e-6):
        worst = int(np.argmax(angles))
        raise CacheError(
            path,
            f"cameras.{m.ring[worst]}.rotvec",
            f"a correction of {angles[worst]:.2f} deg, over the {bound:g} deg bound of its own fit",
        )
    if any(k >= len(m.pairs()) for k in worse):
        raise CacheError(
            path, "pairs", f"names pair {max(worse)}; the manifest has {len(m.pairs())} ring pairs"
        )
    return rotation_matrices(rotvec), (worse if doc["applied"] else [])


def rig_calibration_path(out_dir: Path, name: str) -> Path:
    return Path(out_dir) / f"{name}.calibration.json"


def write_rig_calibration(path: Path, *, config: dict, key: str, doc: dict) -> Path:
    """Write a rig's calibration (atomically, over a file of this tool's only): the header that
    keys it (format, release, the scenes' manifests as `key`, config), then the solver's doc
    with its `rig` (name, scenes, cameras)."""
    check_ours(path)
    header = {
        "format": RIG_CALIBRATION_FORMAT,
        "version": __version__,
        "manifest_sha256": key,
        "config": canonical(config),
    }
    return write_json(path, {**header, **doc})


def load_rig_calibration(path: Path, m: Manifest) -> tuple[np.ndarray, list[int], dict]:
    """(the rig's applied corrections (C, 3, 3) in m's ring order, the ring pairs that fit worse
    under them, what the file says: rig name, scenes, applied, its largest correction in
    degrees): CacheError naming the file and
    the field unless it is a rig calibration of this release whose rig is m's."""
    doc = _read(path, RIG_CALIBRATION_FORMAT)
    try:
        found = difference(doc["rig"]["cameras"], describe(m))
        info = {
            "rig": doc["rig"]["name"],
            "scenes": doc["rig"]["scenes"],
            "applied": bool(doc["applied"]),
            "max_correction_deg": float(doc["summary"]["max_correction_deg"]),
        }
    except (KeyError, TypeError, ValueError) as exc:
        raise CacheError(path, f"{exc}", "missing or malformed") from None
    if found is not None:
        raise CacheError(path, f"rig.{found[0]}", f"{m.file}: {found[1]}: another rig")
    return (*_corrections(path, doc, m), info)
