"""Joining the chunks of a scene that extract-matches ran in parts (`--chunk-frames N`):
OUT/<scene>/matches.chunks/<k>.h5 into the same matches.h5 an unchunked run writes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py

from .cache import MATCHES_FORMAT, chunk_path, is_current, matches_path, write_cache
from .config import ExtractConfig
from .errors import CacheError
from .manifest import load_manifest


def merge_chunks(
    manifest_path: Path, out_dir: Path, cfg: ExtractConfig, chunk_frames: int
) -> tuple[str, Path, dict]:
    """Join a scene's chunk files into OUT/<scene>/matches.h5 (atomically; the same cache as an
    unchunked run) and remove them. Returns (status, path, summed stats)."""
    m = load_manifest(manifest_path, check_images=False)
    path = matches_path(out_dir, m.scene)
    parts = [chunk_path(out_dir, m.scene, k) for k in range(-(-len(m.frames) // chunk_frames))]
    stats: dict = {}
    for k, part in enumerate(parts):
        config = {**cfg.to_dict(), "frames": [k * chunk_frames, (k + 1) * chunk_frames]}
        if not is_current(part, fmt=MATCHES_FORMAT, config=config, manifest_sha256=m.sha256):
            raise CacheError(
                part, "config", "chunk missing or made with another config; rerun extract-matches"
            )
        with h5py.File(part, "r") as src:
            stats = _add(stats, json.loads(src.attrs["stats"]))

    def fill(f):
        for part in parts:
            with h5py.File(part, "r") as src:
                for name in src:
                    src.copy(src[name], f, name=name)
        return stats

    write_cache(
        path,
        fmt=MATCHES_FORMAT,
        config=cfg.to_dict(),
        manifest_sha256=m.sha256,
        scene=m.scene,
        fill=fill,
    )
    shutil.rmtree(parts[0].parent)
    return "done", path, stats


def _add(a: dict, b: dict) -> dict:
    """Sum of two stats dicts (numbers added, nested dicts recursively)."""
    nested = lambda k: isinstance(a.get(k), dict) or isinstance(b.get(k), dict)  # noqa: E731
    return {
        k: _add(a.get(k, {}), b.get(k, {})) if nested(k) else a.get(k, 0) + b.get(k, 0)
        for k in set(a) | set(b)
    }
