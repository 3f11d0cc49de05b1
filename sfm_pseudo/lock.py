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
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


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
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = _read(path)
            if owner.get("host") not in (None, me["host"]) or (owner.get("pid") and _alive(int(owner["pid"]))):
                raise InputError(out_dir, "", f"another sfm-pseudo run holds this output folder (pid "
                                 f"{owner.get('pid')} on {owner.get('host')}, {owner.get('stage')} since "
                                 f"{owner.get('started')}); wait for it or remove {path} if it is gone") from None
            path.unlink(missing_ok=True)  # stale: its owner died without cleaning up
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        break
    try:
        yield path
    finally:
        if _read(path).get("pid") == me["pid"]:
            path.unlink(missing_ok=True)
