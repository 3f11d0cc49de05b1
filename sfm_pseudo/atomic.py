"""Atomic file writes: write to a temporary file beside the target, then rename into place.

A reader (or a rerun after kill -9) therefore sees either the old file or the complete new
one, never a half-written file under the final name.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

# Every temporary file or folder this tool makes is named `.<target>.sfm-pseudo-<8 random>.tmp`:
# the only temporaries a rerun may remove (a user's `.draft.tmp` beside them is not ours).
TMP_TAG = ".sfm-pseudo-"
TMP_NAME = re.compile(r"\..+\.sfm-pseudo-[A-Za-z0-9_]{8}\.tmp")


def is_temporary(path: str | Path) -> bool:
    """Whether `path` is named as this tool's temporaries are (see TMP_NAME)."""
    return TMP_NAME.fullmatch(Path(path).name) is not None


def remove_temporaries(*folders: str | Path) -> int:
    """Remove this tool's temporary files and folders (TMP_NAME) directly inside `folders`,
    left by a killed run; call it only while holding the folder's lock. Returns how many."""
    removed = 0
    for folder in folders:
        for path in Path(folder).glob(f".*{TMP_TAG}*.tmp"):
            if not is_temporary(path):
                continue
            with contextlib.suppress(OSError):
                shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
                removed += 1
    return removed


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write; on success it is fsynced and renamed to `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}{TMP_TAG}", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual permissions
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        if exc.filename is None:  # e.g. a full disk: say which file could not be written
            raise OSError(exc.errno, exc.strerror, str(path)) from None
        raise
    finally:
        tmp.unlink(missing_ok=True)


def atomic_copy(src: str | Path, dst: str | Path) -> Path:
    """Put the bytes of `src` at `dst` atomically and return `dst`: a hard link where the
    filesystem has them (a checkpoint's second name costs no second write of hundreds of MB),
    else a copy. Either way `dst` is replaced by rename, so it is never half there; and since
    every writer here replaces files rather than writing into them, a linked pair never changes
    together."""
    with atomic_path(dst) as tmp:
        tmp.unlink()
        try:
            os.link(src, tmp)
        except OSError:  # no hard links here (some network and FAT filesystems)
            shutil.copyfile(src, tmp)
    return Path(dst)


def json_text(obj, *, indent: int = 2) -> str:
    """Strict JSON text: NaN and infinities become null (bare NaN is not JSON, and other
    readers refuse it)."""
    return json.dumps(_strict(obj), indent=indent, allow_nan=False) + "\n"


def write_json(path: str | Path, obj, *, indent: int = 2) -> Path:
    """Write json_text(obj) atomically and return the path."""
    with atomic_path(path) as tmp:
        tmp.write_text(json_text(obj, indent=indent))
    return Path(path)


def _strict(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    return obj


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
