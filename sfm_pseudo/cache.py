"""The caches of a run: where they live, how they are written, when they are reused, and how
they are read.

Layout of an output folder (one stage per file, see DESIGN.md):

    OUT/<scene>/matches.h5            sfm-pseudo/matches@1       (extract-matches)
    OUT/<scene>/matches.chunks/K.h5   the same, frames of chunk K (merged into matches.h5)
    OUT/<scene>/calibration.json      sfm-pseudo/calibration@1   (calibrate)
    OUT/<scene>/pseudo_depth.h5       sfm-pseudo/pseudo-depth@1  (triangulate)

Every HDF5 cache has root attributes `format`, `version` (software), `manifest_sha256`,
`config` (canonical JSON, holding the stage's `algorithm` number), `scene` and `created`
(ISO 8601). A cache is written to a temporary file in the same folder and renamed into place,
so a file under the final name is always complete. It is reused only when format, config
(algorithm included), manifest and the software's major.minor version all match.
"""

from __future__ import annotations

import datetime as _dt
import json
from pathlib import Path
from typing import Callable

import h5py
import numpy as np

from . import __version__
from .atomic import atomic_path
from .errors import CacheError

MATCHES_FORMAT = "sfm-pseudo/matches@1"
PSEUDO_DEPTH_FORMAT = "sfm-pseudo/pseudo-depth@1"
PSEUDO_DEPTH_FIELDS = ("uv", "depth", "sigma", "angle", "reproj", "partner")  # required per image
TRACK_FIELDS = ("track", "views")  # optional: points of multi-view tracks


def matches_path(out_dir: Path, scene: str) -> Path:
    return Path(out_dir) / scene / "matches.h5"


def chunk_path(out_dir: Path, scene: str, k: int) -> Path:
    return Path(out_dir) / scene / "matches.chunks" / f"{k:04d}.h5"


def calibration_path(out_dir: Path, scene: str) -> Path:
    return Path(out_dir) / scene / "calibration.json"


def pseudo_depth_path(out_dir: Path, scene: str) -> Path:
    return Path(out_dir) / scene / "pseudo_depth.h5"


def image_key(frame_id: str, camera: str) -> str:
    """Group of one image: keypoints in matches.h5, points in pseudo_depth.h5."""
    return f"{frame_id}/{camera}"


def pair_key(frame_id: str, k: int) -> str:
    """Group of the matches of ring pair k (index in Manifest.pairs()) at one frame."""
    return f"{frame_id}/pairs/{k}"


def temporal_key(frame_id: str, camera: str) -> str:
    """Group of the matches of a camera at one frame with itself at the next."""
    return f"{frame_id}/temporal/{camera}"


def _same_release(version) -> bool:
    """Caches are reused across patch releases only: a new minor version may change results."""
    if not isinstance(version, str):
        return False
    return version.split(".")[:2] == __version__.split(".")[:2]


def canonical(config: dict) -> str:
    return json.dumps(config, sort_keys=True, separators=(",", ":"))


def is_current(path: Path, *, fmt: str, config: dict, manifest_sha256: str) -> bool:
    """True when `path` (an HDF5 cache, or a JSON one such as calibration.json) is complete, of
    this format and release, and made with this config and manifest."""
    a = _header(Path(path))
    return (a is not None and a.get("format") == fmt and a.get("config") == canonical(config)
            and a.get("manifest_sha256") == manifest_sha256 and _same_release(a.get("version")))


def _header(path: Path) -> dict | None:
    """The root attributes of a cache (the top-level fields of a JSON one); None if unreadable."""
    if not path.is_file():
        return None
    try:
        if path.suffix == ".json":
            doc = json.loads(path.read_text())
            return doc if isinstance(doc, dict) else None
        with h5py.File(path, "r") as f:
            return dict(f.attrs)
    except (OSError, ValueError):
        return None  # unreadable: redo it


def write_cache(path: Path, *, fmt: str, config: dict, manifest_sha256: str, scene: str,
                fill: Callable[[h5py.File], dict]) -> Path:
    """Create the cache atomically: `fill(file)` writes the groups and returns stats (JSON).

    The file is built in memory and only its finished image is written to disk: HDF5 that
    meets a full disk mid-write crashes its process (SIGSEGV while freeing its objects), where
    a plain write raises OSError "No space left on device", leaves no temporary file and keeps
    the old cache. A scene killed while it computes (timeout, kill -9) leaves nothing on disk.
    """
    with h5py.File(f"{scene}-{id(fill)}.h5", "w", driver="core", backing_store=False) as f:
        f.attrs.update({"format": fmt, "version": __version__, "manifest_sha256": manifest_sha256,
                        "config": canonical(config), "scene": scene,
                        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")})
        stats = fill(f)
        f.attrs["stats"] = json.dumps(stats)
        f.flush()
        image = f.id.get_file_image()
    with atomic_path(path) as tmp:
        tmp.write_bytes(image)
    return path


def open_cache(path: Path, fmt: str) -> h5py.File:
    """Open a cache for reading; CacheError when it is missing, of another format or written by
    another release."""
    if not Path(path).is_file():
        raise CacheError(path, "", "cache not found (run the stage that writes it first)")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise CacheError(path, "", f"not a readable HDF5 file ({exc})") from None
    got = f.attrs.get("format")
    if got != fmt:
        f.close()
        raise CacheError(path, "format", f"expected '{fmt}', found '{got}'")
    version = f.attrs.get("version")
    if not _same_release(version):
        f.close()
        raise CacheError(path, "version", f"written by sfm-pseudo {version}, this is {__version__} (results may "
                         "differ): rerun the stage that writes it")
    return f



def read_pair_matches(f: h5py.File, frame_id: str, k: int, *, gamma_px: float | None = None) -> dict:
    """One pair's matches from an open matches.h5: uv_src, uv_dst (M, 2), ratio, epipolar, names.

    gamma_px re-thresholds the stored epipolar distances (original pixels); None keeps the
    cache's own inlier flags.
    """
    g = f[pair_key(frame_id, k)]
    src, dst = g.attrs["src"], g.attrs["dst"]
    idx = g["matches"][()]
    epi = g["epipolar"][()]
    keep = g["inlier"][()] if gamma_px is None else np.all(epi <= gamma_px, axis=1)
    return {"src": src, "dst": dst, "T": g.attrs["cam_dst_from_cam_src"],
            "uv_src": f[image_key(frame_id, src) + "/keypoints"][()][idx[keep, 0]],
            "uv_dst": f[image_key(frame_id, dst) + "/keypoints"][()][idx[keep, 1]],
            "ratio": g["ratio"][()][keep], "epipolar": epi[keep]}


def read_pseudo_depth(f: h5py.File, frame_id: str, camera: str) -> dict[str, np.ndarray]:
    """One image's points from an open pseudo_depth.h5: the required fields, and the track
    fields when present."""
    grp = f[image_key(frame_id, camera)]
    return {field: grp[field][()] for field in PSEUDO_DEPTH_FIELDS + TRACK_FIELDS if field in grp}
