"""One run per output folder: a lock file that names its owner, taken over when stale."""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import socket
from pathlib import Path
from typing import Iterator

from .errors import InputError

LOCK_NAME = ".sfm-pseudo.lock"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _read(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):  # a folder, garbage, not JSON: unreadable, so stale
        return {}
    return doc if isinstance(doc, dict) else {}


def _create_with(path: Path, content: dict) -> None:
    """Create `path` holding `content`, atomically: the lock appears complete or not at all, so
    a second run never reads a just-created, still empty lock as a stale one. FileExistsError
    when it exists (a hard link does not replace its target)."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.{socket.gethostname()}.tmp")
    tmp.write_text(json.dumps(content))
    try:
        os.link(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def output_lock(out_dir: Path, stage: str) -> Iterator[Path]:
    """Hold OUT/.sfm-pseudo.lock for the duration; InputError if a live process holds it.

    A lock whose owner is dead (same host, pid gone) or unreadable is taken over. A lock from
    another host is respected: the folder may be on a shared file system.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / LOCK_NAME
    me = {"pid": os.getpid(), "host": socket.gethostname(), "stage": stage,
          "started": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    while True:
        try:
            _create_with(path, me)
        except FileExistsError:
            owner = _read(path)
            pid = owner.get("pid")
            if owner.get("host") not in (None, me["host"]) or (isinstance(pid, int) and pid > 0 and _alive(pid)):
                raise InputError(out_dir, "", f"another sfm-pseudo run holds this output folder (pid "
                                 f"{owner.get('pid')} on {owner.get('host')}, {owner.get('stage')} since "
                                 f"{owner.get('started')}); wait for it or remove {path} if it is gone") from None
            if path.is_dir():
                raise InputError(out_dir, LOCK_NAME, f"{path} is a folder, not a lock file: remove it") from None
            path.unlink(missing_ok=True)  # stale: its owner died without cleaning up
            continue
        break
    try:
        yield path
    finally:
        if _read(path).get("pid") == me["pid"] and _read(path).get("host") == me["host"]:
            path.unlink(missing_ok=True)
