"""The caches of a run: where they live, how they are written, when they are reused, and how
they are read.

Layout of an output folder (one stage per file, docs/formats.md):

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
import re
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
OPTIONAL_FIELDS = ("inlier_prob",)  # optional: written since sfm_pseudo.inlier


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


# the frame-level groups of the temporal matches: "temporal" (the next frame), "temporal<gap>"
TEMPORAL_GROUP = re.compile(r"temporal([2-9]|[1-9][0-9]+)?")


def temporal_key(frame_id: str, camera: str, gap: int = 1) -> str:
    """Group of the matches of a camera at one frame with itself `gap` frames later:
    <frame>/temporal/<camera> for the next frame, <frame>/temporal<gap>/<camera> beyond it."""
    return f"{frame_id}/{temporal_group(gap)}/{camera}"


def temporal_group(gap: int) -> str:
    """Name of the frame-level group of the temporal matches `gap` frames ahead."""
    return "temporal" if gap == 1 else f"temporal{gap}"


def temporal_gap(group: str) -> int | None:
    """The gap of a frame-level group named by temporal_group, None for any other group."""
    found = TEMPORAL_GROUP.fullmatch(group)
    return None if found is None else int(found.group(1) or 1)


def cross_key(frame_id: str, k: int, flip: bool) -> str:
    """Group of the matches of ring pair k across time: its src at this frame against its dst at
    the next (flip: its dst here against its src there)."""
    return f"{frame_id}/cross/{k}{'r' if flip else ''}"


def same_release(version) -> bool:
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
    return (
        a is not None
        and a.get("format") == fmt
        and a.get("config") == canonical(config)
        and a.get("manifest_sha256") == manifest_sha256
        and same_release(a.get("version"))
    )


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


def write_cache(
    path: Path,
    *,
    fmt: str,
    config: dict,
    manifest_sha256: str,
    scene: str,
    fill: Callable[[h5py.File], dict],
) -> Path:
    """Create the cache atomically: `fill(file)` writes the groups and returns stats (JSON).

    The file is built in memory and only its finished image is written to disk: HDF5 that
    meets a full disk mid-write crashes its process (SIGSEGV while freeing its objects), where
    a plain write raises OSError "No space left on device", leaves no temporary file and keeps
    the old cache. A scene killed while it computes (timeout, kill -9) leaves nothing on disk.
    """
    with h5py.File(f"{scene}-{id(fill)}.h5", "w", driver="core", backing_store=False) as f:
        f.attrs.update(
            {
                "format": fmt,
                "version": __version__,
                "manifest_sha256": manifest_sha256,
                "config": canonical(config),
                "scene": scene,
                "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            }
        )
        stats = fill(f)
        f.attrs["stats"] = json.dumps(stats)
        f.flush()
        image = f.id.get_file_image()
    check_ours(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(image)
    return path


def check_ours(path: Path) -> None:
    """CacheError unless `path` is absent or a cache this tool wrote (an HDF5 or JSON file whose
    `format` starts with "sfm-pseudo/", of any version): nothing else is ever replaced."""
    header = _header(Path(path)) if Path(path).exists() else {"format": "sfm-pseudo/"}
    if not (
        header
        and isinstance(header.get("format"), str)
        and header["format"].startswith("sfm-pseudo/")
    ):
        raise CacheError(
            path, "", "exists and is not a file sfm-pseudo wrote: move it away (it is not replaced)"
        )


def open_cache(path: Path, fmt: str, *, manifest=None) -> h5py.File:
    """Open a cache for reading: the one way every stage and `depth_train` read one. CacheError
    naming the file and the field when it is missing, of another format, written by another
    release, or (given its `manifest`) made for another scene or another version of it."""
    if not Path(path).is_file():
        raise CacheError(path, "", "cache not found (run the stage that writes it first)")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise CacheError(path, "", f"not a readable HDF5 file ({exc})") from None
    try:
        _check_header(path, dict(f.attrs), fmt, manifest)
    except CacheError:
        f.close()
        raise
    return f


def _check_header(path: Path, attrs: dict, fmt: str, manifest) -> None:
    got = attrs.get("format")
    if got != fmt:
        raise CacheError(path, "format", f"expected '{fmt}', found '{got}'")
    version = attrs.get("version")
    if not same_release(version):
        raise CacheError(
            path,
            "version",
            f"written by sfm-pseudo {version}, this is {__version__} (results may "
            "differ): rerun the stage that writes it",
        )
    if manifest is not None:
        check_made_for(path, attrs, manifest)


def check_made_for(path: Path, header: dict, manifest) -> None:
    """CacheError unless a cache's (or calibration.json's) header names this manifest's scene
    and its SHA-256."""
    if header.get("scene") != manifest.scene:
        raise CacheError(
            path,
            "scene",
            f"made for scene '{header.get('scene')}', not '{manifest.scene}' of {manifest.file}",
        )
    if header.get("manifest_sha256") != manifest.sha256:
        raise CacheError(
            path,
            "manifest_sha256",
            f"made from another version of the manifest ({manifest.file}); rerun the "
            "stages from extract-matches",
        )


def read_pair_matches(
    f: h5py.File, frame_id: str, k: int, *, gamma_px: float | None = None
) -> dict:
    """One pair's matches from an open matches.h5: uv_src, uv_dst (M, 2), ratio, epipolar, names.

    gamma_px re-thresholds the stored epipolar distances (original pixels); None keeps the
    cache's own inlier flags.
    """
    g = f[pair_key(frame_id, k)]
    src, dst = g.attrs["src"], g.attrs["dst"]
    idx = g["matches"][()]
    epi = g["epipolar"][()]
    keep = g["inlier"][()] if gamma_px is None else np.all(epi <= gamma_px, axis=1)
    return {
        "src": src,
        "dst": dst,
        "T": g.attrs["cam_dst_from_cam_src"],
        "uv_src": f[image_key(frame_id, src) + "/keypoints"][()][idx[keep, 0]],
        "uv_dst": f[image_key(frame_id, dst) + "/keypoints"][()][idx[keep, 1]],
        "ratio": g["ratio"][()][keep],
        "epipolar": epi[keep],
    }


def read_pseudo_depth(
    f: h5py.File, frame_id: str, camera: str, *, size: tuple[int, int]
) -> dict[str, np.ndarray]:
    """One image's points from an open pseudo_depth.h5: the required fields, and the track
    fields when present, each checked (CacheError naming the file and the dataset): numeric, of
    one length N, uv (N, 2) inside the image of `size` (width, height), depth finite and
    positive, sigma, angle and reproj finite and >= 0, partner and track integers, inlier_prob
    (where present) in [0, 1]."""
    key = image_key(frame_id, camera)
    out = _pseudo_fields(f, key)
    _check_points(f, key, out, size)
    return out


def _pseudo_fields(f: h5py.File, key: str) -> dict[str, np.ndarray]:
    """The point fields of one image group, each a real numeric dataset of N rows."""
    grp, out = f[key], {}
    for field in PSEUDO_DEPTH_FIELDS + TRACK_FIELDS + OPTIONAL_FIELDS:
        if field in grp:
            out[field] = _dataset(f, grp, key, field)
        elif field in PSEUDO_DEPTH_FIELDS:
            raise CacheError(f.filename, f"{key}/{field}", "missing")
    uv = out["uv"]
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise CacheError(f.filename, f"{key}/uv", f"expected shape (N, 2), found {uv.shape}")
    for field, a in out.items():
        if a.shape[:1] != (len(uv),):
            raise CacheError(
                f.filename,
                f"{key}/{field}",
                f"{a.shape[0] if a.ndim else 'no'} rows for {len(uv)} points of uv",
            )
        if field in ("partner", "track", "views") and not np.issubdtype(a.dtype, np.integer):
            raise CacheError(f.filename, f"{key}/{field}", f"expected integers, found {a.dtype}")
    return out


def _check_points(
    f: h5py.File, key: str, out: dict[str, np.ndarray], size: tuple[int, int]
) -> None:
    """The values' ranges: uv inside the image (OpenCV pixel centres), depth finite and > 0,
    sigma, angle and reproj finite and >= 0."""
    (w, h), uv = size, out["uv"]
    with np.errstate(invalid="ignore"):  # NaN compares False: counted below
        inside = (
            (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
        )
    _all(f, f"{key}/uv", inside, f"pixels outside the {w}x{h} image")
    _all(
        f,
        f"{key}/depth",
        np.isfinite(out["depth"]) & (out["depth"] > 0),
        "depths that are not finite and positive",
    )
    for field in ("sigma", "angle", "reproj"):
        _all(
            f,
            f"{key}/{field}",
            np.isfinite(out[field]) & (out[field] >= 0),
            "values that are not finite and >= 0",
        )
    if "inlier_prob" in out:
        p = out["inlier_prob"]
        _all(f, f"{key}/inlier_prob", (p >= 0) & (p <= 1), "values outside [0, 1]")


def check_pseudo_depth(f: h5py.File, manifest) -> None:
    """read_pseudo_depth of every image of an open pseudo_depth.h5 (CacheError at the first bad
    one): for commands that must refuse a damaged cache before they write anything."""
    for frame in manifest.frames:
        for name in manifest.ring:
            if image_key(frame.id, name) in f:
                cam = manifest.cameras[name]
                read_pseudo_depth(f, frame.id, name, size=(cam.width, cam.height))


def _dataset(f: h5py.File, grp, key: str, field: str) -> np.ndarray:
    ds = grp[field]
    if not isinstance(ds, h5py.Dataset) or not (
        np.issubdtype(ds.dtype, np.number) and ds.dtype.kind != "c"
    ):
        raise CacheError(
            f.filename,
            f"{key}/{field}",
            f"expected a real numeric dataset, found {getattr(ds, 'dtype', type(ds).__name__)}",
        )
    return ds[()]


def _all(f: h5py.File, where: str, ok: np.ndarray, what: str) -> None:
    if not np.all(ok):
        bad = int(np.count_nonzero(~ok))
        raise CacheError(
            f.filename,
            where,
            f"{bad} {what} (the cache is damaged or not sfm-pseudo's: rerun triangulate)",
        )
