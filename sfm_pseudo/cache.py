"""HDF5 caches: versioned, atomic, and skipped on a rerun only when config and manifest match.

Every cache has root attributes `format` (e.g. sfm-pseudo/matches@1), `version` (software),
`manifest_sha256`, `config` (canonical JSON), `scene` and `created` (ISO 8601). A cache is
written to a temporary file in the same folder and renamed into place, so a file under the
final name is always complete.
"""

from __future__ import annotations

import datetime as _dt
import json
from pathlib import Path
from typing import Callable

import h5py

from . import __version__
from .atomic import atomic_path
from .errors import CacheError

MATCHES_FORMAT = "sfm-pseudo/matches@1"
PSEUDO_DEPTH_FORMAT = "sfm-pseudo/pseudo-depth@1"


def canonical(config: dict) -> str:
    return json.dumps(config, sort_keys=True, separators=(",", ":"))


def is_current(path: Path, *, fmt: str, config: dict, manifest_sha256: str) -> bool:
    """True when `path` is a complete cache of this format made with this config and manifest."""
    if not path.is_file():
        return False
    try:
        with h5py.File(path, "r") as f:
            a = f.attrs
            return (a.get("format") == fmt and a.get("config") == canonical(config)
                    and a.get("manifest_sha256") == manifest_sha256)
    except OSError:
        return False  # unreadable: redo it


def write_cache(path: Path, *, fmt: str, config: dict, manifest_sha256: str, scene: str,
                fill: Callable[[h5py.File], dict]) -> Path:
    """Create the cache atomically: `fill(file)` writes the groups and returns stats (JSON)."""
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs.update({"format": fmt, "version": __version__, "manifest_sha256": manifest_sha256,
                            "config": canonical(config), "scene": scene,
                            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")})
            stats = fill(f)
            f.attrs["stats"] = json.dumps(stats)
    return path


def open_cache(path: Path, fmt: str) -> h5py.File:
    """Open a cache for reading; CacheError when it is missing or of another format."""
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
    return f

