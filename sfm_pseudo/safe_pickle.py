"""Pickles read without running code: an unpickler that builds only the classes it is told.

A pickle names the callables that rebuild its objects (`find_class`); the standard unpickler
imports and calls whatever it names, `os.system` included. The readers here admit a fixed set
of (module, name) pairs and refuse anything else before it is called. Checkpoints are read
by torch's own weights-only unpickler (`depth_train.checkpoints.load_checkpoint`); this module
serves the pickles datasets ship: DDAD's mask-set index (plain containers) and PandaSet's LiDAR
DataFrames (the classes pandas itself pickles a frame of float columns with).
"""

from __future__ import annotations

import gzip
import pickle
from pathlib import Path
from typing import Iterable

from .errors import InputError

# What pandas 1.5-3 writes for a DataFrame of numeric columns with a RangeIndex or Index (the
# names under numpy._core are numpy 2's for numpy.core's; pandas 3 names its classes from the
# top-level package and keeps column names as a StringArray). Every name here builds data:
# none imports or calls anything the pickle chooses.
DATAFRAME_CLASSES = frozenset(
    {
        ("builtins", "slice"),
        ("numpy", "dtype"),
        ("numpy", "ndarray"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("pandas.core.frame", "DataFrame"),
        ("pandas.core.internals.managers", "BlockManager"),
        ("pandas.core.internals.blocks", "new_block"),
        ("pandas._libs.internals", "_unpickle_block"),
        ("pandas.core.indexes.base", "_new_Index"),
        ("pandas.core.indexes.base", "Index"),
        ("pandas.core.indexes.range", "RangeIndex"),
        ("pandas", "DataFrame"),
        ("pandas", "Index"),
        ("pandas", "RangeIndex"),
        ("pandas", "StringDtype"),
        ("pandas.arrays", "StringArray"),
        ("pandas.core.arrays.string_", "StringArray"),
        ("pandas.core.arrays.string_", "StringDtype"),
        ("pandas._libs.arrays", "__pyx_unpickle_NDArrayBacked"),
    }
)


class _Restricted(pickle.Unpickler):
    def __init__(self, f, allowed: frozenset):
        super().__init__(f)
        self.allowed = allowed

    def find_class(self, module, name):
        if (module, name) not in self.allowed:
            raise pickle.UnpicklingError(f"holds a {module}.{name}, which is not admitted")
        return super().find_class(module, name)


def load(path: str | Path, allowed: Iterable[tuple[str, str]] = (), *, what: str) -> object:
    """The object pickled in `path` (gzip-compressed when it ends in .gz), built only from the
    `allowed` (module, name) pairs; InputError naming the file for anything else (a callable
    outside the set, a truncated or corrupt file), before any such callable runs. `what` says
    what the file should hold, for the message."""
    path = Path(path)
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rb") as f:
            return _Restricted(f, frozenset(allowed)).load()
    except FileNotFoundError:
        raise InputError(path, "", "not found") from None
    # pickle raises UnpicklingError, EOFError, ValueError, ...; gzip BadGzipFile (OSError); the
    # admitted classes' own __setstate__ raise TypeError, AttributeError, ... on a crafted state
    except Exception as exc:
        raise InputError(
            path, "", f"not a readable pickle of {what} ({type(exc).__name__}: {exc})"
        ) from None
