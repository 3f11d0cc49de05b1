"""calibration.json: its format and its one reader, which every consumer imports
(triangulate, export-colmap, evaluate-pseudo, the diagnosis, depth_train's data).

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
    canonical,
    check_made_for,
    check_ours,
    same_release,
)
from ..config import MAX_ROTATION_DEG
from ..errors import CacheError
from ..geometry import rotation_matrices
from ..manifest import Manifest

CALIBRATION_FORMAT = "sfm-pseudo/calibration@1"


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


def load_calibration(path: Path, m: Manifest) -> tuple[np.ndarray, list[int]]:
    """(the applied corrections (C, 3, 3) in ring order, the ring pairs that fit worse under
    them and are not triangulated): the one reader of calibration.json. CacheError naming the
    file and the field unless it is of this format and release, made for this scene and
    manifest version, and every correction finite and within the bound it was fitted under (at
    most MAX_ROTATION_DEG)."""
    try:
        doc = json.loads(Path(path).read_text())
        if not isinstance(doc, dict) or doc.get("format") != CALIBRATION_FORMAT:
            found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
            raise CacheError(path, "format", f"expected '{CALIBRATION_FORMAT}', found '{found}'")
        if not same_release(doc.get("version")):
            raise CacheError(
                path,
                "version",
                f"written by sfm-pseudo {doc.get('version')}, this is {__version__}: "
                "rerun calibrate",
            )
        check_made_for(path, doc, m)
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
    except (OSError, ValueError) as exc:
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
