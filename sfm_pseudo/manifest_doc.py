"""The manifest document: what its names may be (scenes, cameras, frames name folders and
cache groups), image_root's ${NAME} expansion, the JSON rule that no key appears twice, and
`manifest_dict`, which the writers (convert's adapters, make-synthetic) assemble one with.
`manifest.py` reads and checks a document into a Manifest."""

from __future__ import annotations

import os
import re
from typing import TYPE_CHECKING, Any

import numpy as np

from .cache import temporal_gap

if TYPE_CHECKING:  # types only: manifest imports this module
    from .manifest import Manifest

FORMAT = "sfm-pseudo/manifest@1"


class DuplicateKey(ValueError):
    """A key twice in one JSON object (json keeps only the last: a field would silently go)."""


def unique_keys(pairs: list[tuple[str, Any]]) -> dict:
    """json's object_pairs_hook that refuses a key met twice in one object (DuplicateKey)."""
    out = {}
    for key, value in pairs:
        if key in out:
            raise DuplicateKey(key)
        out[key] = value
    return out


_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


SCENE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]{0,199}")


# Camera names and frame ids name HDF5 groups (OUT/<scene>/*.h5: "<frame>/<camera>",
# "<frame>/pairs/<k>", "<frame>/temporal/<camera>", "<frame>/temporal2/<camera>"): one plain name
# each, and no camera named as the groups beside it.
PLAIN_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.:+-]{0,199}")


RESERVED_CAMERAS = ("pairs", "temporal", "cross")


def name_problem(name: str, what: str) -> str | None:
    """Why `name` cannot be a camera name or frame id (`what`), or None."""
    if not PLAIN_NAME.fullmatch(name):
        return (
            f"{what} '{name}' is not a plain name (letters, digits, '_', '.', ':', '+', '-'; not "
            "starting "
            "with '.', ':' or '-'; 1-200 characters): it names a group in the caches"
        )
    if what == "camera name" and (name in RESERVED_CAMERAS or temporal_gap(name)):
        return (
            f"camera name '{name}' is reserved (the caches hold a group of that name beside the "
            "cameras)"
        )
    return None


def scene_name_problem(name: str) -> str | None:
    """Why `name` cannot be a scene name, or None. The scene names its output folder
    (OUT/<scene>/), so it must be one plain folder name: letters, digits, '_', '.', '+', '-',
    not starting with '.' or '-', at most 200 characters (no '/', '..', '' or absolute paths)."""
    if not SCENE_NAME.fullmatch(name):
        return (
            f"'{name}' is not a plain folder name (letters, digits, '_', '.', '+', '-'; not "
            "starting "
            "with '.' or '-'; 1-200 characters): it names the scene's output folder"
        )
    if name.endswith("_report.json"):
        return f"'{name}' is the name of a stage's report in the output folder"
    return None


def expand_root(root: str, fail=None) -> str:
    """Expand ${NAME} and ${NAME:-default} in image_root from the environment.

    This lets a shipped manifest point at a dataset wherever a user keeps it, e.g.
    "${SFM_PSEUDO_REALDATA:-../../../shared/realdata}/ddad_dgp_testscene/scene_02"; a relative
    result is relative to the manifest file, like any image_root.
    """

    def sub(match):
        value = os.environ.get(match.group(1))
        if value is None:
            if match.group(2) is None:
                if fail is not None:
                    fail("image_root", f"environment variable {match.group(1)} is not set")
                raise KeyError(match.group(1))
            value = match.group(2)
        return value

    return _VAR.sub(sub, root)


def as_tuple(types) -> tuple:
    return types if isinstance(types, tuple) else (types,)


def type_name(types) -> str:
    names = {
        dict: "an object",
        list: "a list",
        str: "a string",
        int: "an integer",
        float: "a number",
        bool: "a boolean",
    }
    return " or ".join(names.get(t, t.__name__) for t in as_tuple(types))


def manifest_dict(
    *,
    dataset: str,
    scene: str,
    cameras: dict[str, dict],
    ring: list[str],
    frames: list[dict],
    image_root: str = ".",
    ring_closed: bool | None = None,
) -> dict:
    """Assemble a manifest document (numpy arrays become nested lists)."""
    doc = {
        "format": FORMAT,
        "dataset": dataset,
        "scene": scene,
        "image_root": image_root,
        "cameras": cameras,
        "ring": list(ring),
        "frames": frames,
    }
    if ring_closed is not None:
        doc["ring_closed"] = ring_closed
    return _jsonable(doc)


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def manifest_warnings(m: Manifest) -> list[str]:
    """What makes a valid manifest give nothing, for the run's report and summary: no frames,
    or ring neighbours at one position (a pair without a baseline triangulates nothing)."""
    warnings = [] if m.frames else ["no frames: nothing to match or triangulate"]
    for a, b in m.pairs():
        baseline = np.linalg.norm(
            m.cameras[a].rig_from_cam[:3, 3] - m.cameras[b].rig_from_cam[:3, 3]
        )
        if baseline < MIN_BASELINE_M:
            warnings.append(
                f"cameras {a} and {b} are {baseline:.2g} m apart: their pair has no baseline to "
                "triangulate from"
            )
    return warnings


MIN_BASELINE_M = 1e-3  # m: ring neighbours closer than this have no baseline
