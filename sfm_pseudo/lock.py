"""One run per output folder: a lock file that names its owner, taken over when stale."""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import os
import socket
import stat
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


def _read(path: Path) -> dict | None:
    """The lock's owner, or None when the file is not a lock this tool wrote (not JSON, not an
    object with a positive integer pid and a host name): such a file is never taken over."""
    try:
        if not stat.S_ISREG(os.lstat(path).st_mode):  # a FIFO would block the read
            return None
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    ok = (
        isinstance(doc, dict)
        and isinstance(doc.get("pid"), int)
        and not isinstance(doc["pid"], bool)
        and doc["pid"] > 0
        and isinstance(doc.get("host"), str)
    )
    return doc if ok else None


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

    A lock whose owner is dead (same host, pid gone) is taken over; a lock from another host is
    respected (the folder may be on a shared file system), and a file at the lock's name that
    is not a lock this tool wrote is refused, never deleted.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / LOCK_NAME
    me = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "stage": stage,
        "started": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    # one process at a time between reading a stale lock and replacing it
    with _folder_guard(out_dir):
        _acquire(path, me, out_dir)
    try:
        yield path
    finally:
        owner = _read(path) or {}
        if owner.get("pid") == me["pid"] and owner.get("host") == me["host"]:
            path.unlink(missing_ok=True)


def _acquire(path: Path, me: dict, out_dir: Path) -> None:
    """Create the lock, or take it over from a dead owner on this host; InputError otherwise."""
    while True:
        try:
            _create_with(path, me)
            return
        except FileExistsError:
            pass
        if path.is_dir():
            raise InputError(
                out_dir, LOCK_NAME, f"{path} is a folder, not a lock file: remove it"
            ) from None
        owner = _read(path)
        if owner is None:
            raise InputError(
                path,
                "",
                "not a lock file that sfm-pseudo wrote (it is left as it is): remove it "
                "if no run uses this folder",
            )
        if owner["host"] != me["host"] or _alive(owner["pid"]):
            raise InputError(
                out_dir,
                "",
                f"another sfm-pseudo run holds this output folder (pid "
                f"{owner['pid']} on {owner['host']}, {owner.get('stage')} since "
                f"{owner.get('started')}); wait for it or remove {path} if it is gone",
            )
        path.unlink(missing_ok=True)  # stale: its owner died without cleaning up


@contextlib.contextmanager
def _folder_guard(folder: Path) -> Iterator[None]:
    """An exclusive flock on the folder itself while a lock is read and replaced: without it two
    runs that both find a dead owner's lock could each remove it and the other's new one."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        # a file system without flock: the hard link alone guards
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the flock
