"""Atomic file writes: write to a temporary file beside the target, then rename into place.

A reader (or a rerun after kill -9) therefore sees either the old file or the complete new
one, never a half-written file under the final name.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import re
import shutil
import stat
import tempfile
from pathlib import Path
from typing import Iterator

# Every temporary file or folder this tool makes is named `.<target>.sfm-pseudo-<8 random>.tmp`,
# and each temporary file is entered in its folder's journal (TEMP_JOURNAL) as it is made: a
# rerun removes only the journal's files, so a user's `.draft.tmp`, or a file or folder of
# theirs that happens to match the pattern, is never touched.
TMP_TAG = ".sfm-pseudo-"
TMP_NAME = re.compile(r"\..+\.sfm-pseudo-[A-Za-z0-9_]{8}\.tmp")
TEMP_JOURNAL = ".sfm-pseudo-temporaries"  # one name a line, appended
JOURNAL_COMPACT_BYTES = 1 << 16  # past this, the names of finished temporaries are dropped


def is_temporary(path: str | Path) -> bool:
    """Whether `path` is named as this tool's temporaries are (see TMP_NAME)."""
    return TMP_NAME.fullmatch(Path(path).name) is not None


def _journal_fd(folder: Path, flags: int) -> int | None:
    """The journal of `folder` opened with `flags`, or None where it is not a regular file (a
    FIFO, a folder, a link: never followed, never waited on) or cannot be opened."""
    try:
        fd = os.open(folder / TEMP_JOURNAL, flags | os.O_NOFOLLOW | os.O_NONBLOCK, 0o666)
    except OSError:
        return None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        return None
    return fd


def _journal(folder: Path) -> list[str]:
    fd = _journal_fd(folder, os.O_RDONLY)
    if fd is None:
        return []
    with os.fdopen(fd, "rb") as f:
        return [ln for ln in f.read().decode("utf-8", "replace").splitlines() if ln]


def _enter(tmp: Path) -> None:
    """Append `tmp`'s name to its folder's journal (O_APPEND: writers never interleave a line).
    A journal that cannot be written only means a killed run's leftover stays."""
    fd = _journal_fd(tmp.parent, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
    if fd is None:
        return
    try:
        os.write(fd, (tmp.name + "\n").encode())
        big = os.fstat(fd).st_size > JOURNAL_COMPACT_BYTES
    except OSError:
        big = False
    finally:
        os.close(fd)
    if big:  # keep the names whose files are still there (in flight, or left by a killed run)
        _rewrite_journal(tmp.parent, [n for n in _journal(tmp.parent) if (tmp.parent / n).exists()])


def _leave(tmp: Path) -> None:
    """After `tmp` is renamed or removed: the journal goes once none of its temporaries is left,
    so a folder keeps one only where a killed write left something to sweep. (A name appended
    meanwhile goes with it: that write's leftover, if it is killed, just stays.)"""
    names = _journal(tmp.parent)
    if names and not any((tmp.parent / n).exists() for n in names if "/" not in n):
        with contextlib.suppress(OSError):
            os.unlink(tmp.parent / TEMP_JOURNAL)


def _rewrite_journal(folder: Path, names: list[str]) -> None:
    # a name appended to the old file meanwhile is lost: its leftover, if any, just stays
    with contextlib.suppress(OSError):
        fd, tmp = tempfile.mkstemp(prefix=f".journal{TMP_TAG}", suffix=".tmp", dir=folder)
        with os.fdopen(fd, "w") as f:
            f.write("".join(n + "\n" for n in dict.fromkeys(names)))
        os.replace(tmp, folder / TEMP_JOURNAL)


def remove_temporaries(*folders: str | Path) -> int:
    """Remove the temporary files that this tool's journal lists directly inside `folders`,
    left by a killed run (regular files named as its temporaries, never a folder or a link);
    call it only while holding the folder's lock. Returns how many."""
    removed = 0
    for folder in map(Path, folders):
        names = _journal(folder)
        left = []
        for name in names:
            path = folder / name
            if "/" in name or not is_temporary(path) or not path.exists():
                continue
            if path.is_file() and not path.is_symlink():
                try:
                    path.unlink()
                    removed += 1
                    continue
                except OSError:
                    pass
            left.append(name)
        if left:
            _rewrite_journal(folder, left)
        elif names:
            with contextlib.suppress(OSError):
                os.unlink(folder / TEMP_JOURNAL)
    return removed


def new_temporary(path: str | Path) -> Path:
    """A new, empty temporary file beside `path` (TMP_NAME), entered in its folder's journal:
    what a killed write leaves, and a rerun's remove_temporaries removes."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}{TMP_TAG}", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    _enter(tmp)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual permissions
    return tmp


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write; on success it is fsynced and renamed to `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = new_temporary(path)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        if exc.filename is None:  # e.g. a full disk: say which file could not be written
            raise _named(exc, path) from None
        raise
    finally:
        tmp.unlink(missing_ok=True)
        _leave(tmp)


def _named(exc: OSError, path: Path) -> OSError:
    """`exc` naming `path`. A writer's own short-write error (numpy: "61440 requested and 10208
    written") carries no errno: where the disk is full, say so as the OS would."""
    if exc.errno is None:
        try:
            full = os.statvfs(path.parent).f_bavail == 0
        except OSError:
            full = False
        if full:
            return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return OSError(errno.EIO, str(exc) or "write failed", str(path))
    return OSError(exc.errno, exc.strerror, str(path))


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
