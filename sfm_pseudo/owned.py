"""Which files the tool may replace: those it wrote and can still recognise.

Outside its own caches (recognised by their `format`), the tool writes files into folders that
the user also keeps files in: the manifests of `convert`, the scene of `make-synthetic`. Each
such folder keeps a ledger, `.sfm-pseudo-files` (JSON), of the files written under it (paths
relative to it) and the SHA-256 of what was written. A file at a target path may be replaced
only when the ledger has it unchanged, or claimed by a write that was interrupted (or it
already holds exactly the new content); anything else, a user's file or a hand-edited
manifest, is refused before anything is written, unless the user says `--overwrite`.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Iterable

from .atomic import write_json
from .errors import InputError

PENDING = "pending"  # claimed by a write in progress (claim)
LEDGER = ".sfm-pseudo-files"  # JSON, named without .json: OUT/*.json are the manifests


def _digest(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def _ledger(root: Path) -> dict[str, str]:
    try:
        doc = json.loads((root / LEDGER).read_text())
    except (OSError, ValueError):
        return {}
    files = doc.get("files") if isinstance(doc, dict) else None
    return {k: v for k, v in files.items() if isinstance(v, str)} if isinstance(files, dict) else {}


def _key(path: Path, root: Path) -> str:
    return path.relative_to(root).as_posix()


def check_replaceable(
    paths: Iterable[str | Path],
    root: str | Path,
    *,
    overwrite: bool = False,
    contents: dict[Path, bytes] | None = None,
) -> None:
    """InputError naming the first of `paths` (files under `root`) that exists and may not be
    replaced: not recorded unchanged in the ledger of `root`, nor holding already its new bytes
    (`contents`). A folder or other non-file in the way is refused even with `overwrite`."""
    contents = contents or {}
    ledger = None if overwrite else _ledger(Path(root))
    for p in map(Path, paths):
        if p.is_dir() or (p.exists() and not p.is_file()):
            raise InputError(
                p, "", "is in the way of a file this command writes (not a regular file)"
            )
        if not p.exists() or overwrite or ledger.get(_key(p, Path(root))) in (PENDING, _digest(p)):
            continue
        new = contents.get(p)
        if new is not None and p.read_bytes() == new:
            continue
        raise InputError(
            p,
            "",
            "exists and was not written by sfm-pseudo, or was edited since: move it away, "
            "or pass --overwrite to replace it",
        )


def claim(paths: Iterable[str | Path], root: str | Path) -> None:
    """Enter `paths` in the ledger of `root` as being written (PENDING), before a long write of
    many files: if it is interrupted, a rerun may replace what it left."""
    root = Path(root)
    _write_ledger(root, {**_ledger(root), **{_key(Path(p), root): PENDING for p in paths}})


def record(paths: Iterable[str | Path], root: str | Path) -> None:
    """Add `paths` (files under `root`, as they are now on disk) to the ledger of `root`."""
    root = Path(root)
    digests = {_key(p, root): _digest(p) for p in map(Path, paths)}
    _write_ledger(root, {**_ledger(root), **{k: d for k, d in digests.items() if d is not None}})


def _write_ledger(root: Path, files: dict[str, str]) -> None:
    write_json(
        root / LEDGER, {"format": "sfm-pseudo/ledger@1", "files": dict(sorted(files.items()))}
    )
