"""Which files the tool may replace or remove: those it wrote and can still recognise.

Outside its own caches (recognised by their `format`), the tool writes files into folders that
the user also keeps files in: the manifests of `convert`, the scene of `make-synthetic`, the
depths of `predict`, the views of `undistort`, the report of `evaluate`, the checkpoints of
`train`. Each such folder keeps a ledger, `.sfm-pseudo-files` (JSON), of the files written
under it (paths relative to it) and the SHA-256 of what was written. The one rule, for every
verb:

- a file at a target path may be replaced only when the ledger has it unchanged (or it already
  holds exactly the new bytes); anything else, a user's file or a hand-edited manifest, is
  refused before anything is written, unless the user says `--overwrite`;
- a file is removed (`remove`) only when the ledger has it unchanged, never a folder;
- an entry is written after its file is in place (atomic rename), never as a claim before, so
  a refused or failed run leaves no entry that would let a later run replace a user's file;
- a run's outputs may not be its inputs (`check_apart`).
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
from pathlib import Path
from typing import Iterable

from .atomic import atomic_path
from .errors import InputError

LEDGER = ".sfm-pseudo-files"  # named without .json: OUT/*.json are the manifests
# one JSON line a file written (its path and SHA-256) or removed (null), after a header line:
# recording a file appends one line, whatever the ledger holds (@1, one JSON object, is read)
LEDGER_FORMAT = "sfm-pseudo/ledger@2"
OLD_FORMAT = "sfm-pseudo/ledger@1"


def _digest(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def _ledger_text(path: Path) -> str | None:
    """The ledger's text (None when there is none); InputError naming it when it is not a
    regular file (a folder, a FIFO: never opened) or cannot be read."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise InputError(path, "", f"cannot be read ({exc.strerror})") from None
    if not stat.S_ISREG(mode):
        raise InputError(path, "", "is not a regular file: the tool's ledger of its files here")
    try:
        return path.read_text()
    except (OSError, ValueError) as exc:
        raise InputError(path, "", f"not a readable ledger ({exc}): move it away") from None


def read_ledger(root: str | Path) -> dict[str, str]:
    """{path relative to root: SHA-256} of the files the tool wrote under `root` and has not
    removed ({} when it has no ledger); InputError naming the ledger when it is not a regular
    file or not one this tool wrote."""
    path = Path(root) / LEDGER
    text = _ledger_text(path)
    if text is None:
        return {}
    try:
        lines = [json.loads(ln) for ln in text.splitlines() if ln.strip()]
    except ValueError as exc:
        raise InputError(path, "", f"not a readable ledger ({exc}): move it away") from None
    head = lines[0] if lines and isinstance(lines[0], dict) else {}
    if head.get("format") == OLD_FORMAT and isinstance(head.get("files"), dict) and len(lines) == 1:
        return {k: v for k, v in head["files"].items() if isinstance(v, str)}
    if head.get("format") != LEDGER_FORMAT or not all(
        isinstance(e, dict) and isinstance(e.get("path"), str) for e in lines[1:]
    ):
        raise InputError(path, "format", f"not {LEDGER_FORMAT}: not a ledger this tool wrote")
    files: dict[str, str] = {}
    for e in lines[1:]:
        if isinstance(e.get("sha256"), str):
            files[e["path"]] = e["sha256"]
        else:
            files.pop(e["path"], None)
    return files


def _key(path: Path, root: Path) -> str:
    return path.relative_to(root).as_posix()


def _owned(path: Path, root: Path, ledger: dict[str, str]) -> bool:
    """Whether `path` is a regular file that the ledger has with its present bytes."""
    return (
        path.is_file() and not path.is_symlink() and ledger.get(_key(path, root)) == _digest(path)
    )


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
    contents, root = contents or {}, Path(root)
    ledger = read_ledger(root)  # read even with overwrite: the record after the write needs it
    folders: set[Path] = set()
    for p in map(Path, paths):
        _check_folders(p.parent, root, folders)
        if p.is_dir() or (p.exists() and not p.is_file()):
            raise InputError(
                p, "", "is in the way of a file this command writes (not a regular file)"
            )
        if not p.exists() or overwrite or _owned(p, root, ledger):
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


def _check_folders(folder: Path, root: Path, seen: set[Path]) -> None:
    """InputError naming the first of `folder` and its parents up to `root` that exists and is
    not a folder (a file where the command makes a folder)."""
    while folder not in seen and folder != root and root in folder.parents:
        seen.add(folder)
        if folder.exists() and not folder.is_dir():
            raise InputError(folder, "", "is a file where this command writes a folder")
        folder = folder.parent


def record(paths: Iterable[str | Path], root: str | Path) -> None:
    """Add `paths` (files under `root`, as they are now on disk: call it after each write's
    rename) to the ledger of `root`: one appended line each."""
    root = Path(root)
    digests = {_key(p, root): _digest(p) for p in map(Path, paths)}
    _append(root, {k: d for k, d in digests.items() if d is not None})


def owned(paths: Iterable[str | Path], root: str | Path) -> list[Path]:
    """Those of `paths` that the ledger of `root` has unchanged: what the tool may remove."""
    root, ledger = Path(root), read_ledger(root)
    return [p for p in map(Path, paths) if _owned(p, root, ledger)]


def remove(paths: Iterable[str | Path], root: str | Path) -> list[Path]:
    """Unlink those of `paths` that the ledger of `root` has unchanged (never a folder, never a
    file it does not know) and note their removal; returns the removed paths."""
    root = Path(root)
    present = [p for p in map(Path, paths) if p.exists()]
    gone = owned(present, root) if present else []  # nothing there: the ledger is not read
    for p in gone:
        p.unlink(missing_ok=True)
    _append(root, {_key(p, root): None for p in gone})
    return gone


def check_apart(
    outputs: Iterable[str | Path], inputs: Iterable[str | Path], *, option: str
) -> None:
    """InputError naming `option` when an output (file or folder) is one of the run's inputs or
    holds one: the run would replace what it reads, or write beside it under a name it owns."""
    ins = [Path(p).resolve() for p in inputs]
    for out in map(lambda p: Path(p).resolve(), outputs):
        for src in ins:
            if src == out or out in src.parents:
                raise InputError(
                    option,
                    str(out),
                    f"holds this run's input {src}: write the output somewhere else",
                )


def _append(root: Path, entries: dict[str, str | None]) -> None:
    """Append `entries` (path: SHA-256, or None for a removal) to the ledger of `root`; a
    ledger of the old format (one JSON object) is rewritten in this one first."""
    if not entries:
        return
    path = root / LEDGER
    text = _ledger_text(path)
    if text is None or not text.startswith(json.dumps({"format": LEDGER_FORMAT})):
        files = read_ledger(root)  # {} when absent; InputError when it is not ours
        head = json.dumps({"format": LEDGER_FORMAT})
        body = "".join(_line(k, v) for k, v in sorted(files.items()))
        with atomic_path(path) as tmp:
            tmp.write_text(head + "\n" + body)
    with open(path, "a") as f:  # appended: what a line records stays, whatever follows
        f.write("".join(_line(k, v) for k, v in entries.items()))


def _line(key: str, digest: str | None) -> str:
    return json.dumps({"path": key, "sha256": digest}) + "\n"
