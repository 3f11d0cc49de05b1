"""Helpers shared by the dataset adapters."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..atomic import json_text, write_json
from ..errors import InputError, ManifestError
from ..manifest import load_manifest
from ..manifest_doc import scene_name_problem
from ..owned import check_replaceable, record


def write_manifests(
    out: Path, docs: list[dict], source: Path, *, overwrite: bool = False, before=None
) -> tuple[list[Path], list[str]]:
    """Write OUT/<scene>.json for every manifest document, all or nothing.

    A manifest already at OUT/<scene>.json is replaced only when this tool wrote it and nobody
    edited it since (the ledger of OUT, sfm_pseudo.owned), or with `overwrite`; else
    InputError before anything is written.

    Each is written to a hidden file beside its final name (so that its relative image_root
    resolves as it will) and read back with the loader; only when every one passes are they
    renamed into place. A bad one leaves OUT as it was. `before()`, when given, runs once they
    all pass and before any is renamed (the files a manifest points to: PandaSet's LiDAR).
    Returns (paths, notes): a note names a scene whose image files are absent (tables copied
    without the images)."""
    names = [d.get("scene", "") for d in docs]
    for name in names:
        if scene_name_problem(name):
            raise InputError(source, "scene", scene_name_problem(name))
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(source, "scene", f"scene names used twice: {', '.join(dup)}")
    finals = {out / f"{doc['scene']}.json": json_text(doc).encode() for doc in docs}
    check_replaceable(finals, out, overwrite=overwrite, contents=finals)
    out.mkdir(parents=True, exist_ok=True)
    staged, notes = [], []
    try:
        for doc in docs:
            final = out / f"{doc['scene']}.json"
            tmp = write_json(out / f".{doc['scene']}.json.convert.tmp", doc)
            staged.append((tmp, final))
            try:
                m = load_manifest(tmp, check_images=False)  # what we write must pass our own loader
            except ManifestError as exc:
                raise ManifestError(final, exc.field, exc.reason) from None
            images = [p for fr in m.frames for p in fr.images.values()]
            absent = sum(not p.is_file() for p in images)
            if absent:
                notes.append(
                    f"{final.name}: {absent} of {len(images)} image files are absent under "
                    f"{m.image_root} "
                    "(extract-matches needs them)"
                )
        if before is not None:
            before()
        for tmp, final in staged:
            os.replace(tmp, final)
        record(finals, out)
    finally:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
    return [final for _, final in staged], notes


def pose_matrix(qw: float, qx: float, qy: float, qz: float, t) -> np.ndarray:
    """4x4 from a scalar-first Hamilton quaternion and a translation (normalising the quaternion).
    ValueError for a quaternion or translation that is not finite numbers or a zero quaternion."""
    q = _numbers([qx, qy, qz, qw], 4, "quaternion")
    if np.linalg.norm(q) < 1e-9:
        raise ValueError("quaternion is zero")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q).as_matrix()  # scipy is scalar-last
    T[:3, 3] = _numbers(t, 3, "translation")
    return T


def _numbers(values, n: int, what: str) -> np.ndarray:
    if isinstance(values, (str, bytes)) or any(
        isinstance(v, (bool, str)) for v in np.atleast_1d(values)
    ):
        raise ValueError(f"{what} must be {n} numbers")
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be {n} numbers") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be {n} finite numbers, got {values!r}")
    return a


def positive_int(value, file, field: str) -> int:
    """An image width or height: a JSON integer > 0 (not a string, not a float)."""
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise InputError(file, field, f"expected a positive integer, got {value!r}")
    return value


def at(obj, path: str, file, where: str = ""):
    """obj[k1][k2]... for path 'k1.k2'; InputError naming the file and where.path when a key is
    missing or a level is not an object."""
    for key in path.split("."):
        if not isinstance(obj, dict) or key not in obj:
            raise InputError(file, f"{where}.{path}" if where else path, "missing")
        obj = obj[key]
    return obj


def guarded(file, build, *args, **kw):
    """build(*args, **kw), with any structural fault left in a dataset file (a value of the wrong
    type, a missing key the adapter does not name itself) as one InputError naming the file."""
    try:
        return build(*args, **kw)
    except InputError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        detail = f"missing key {exc}" if isinstance(exc, KeyError) else str(exc)
        raise InputError(file, "", f"unexpected content ({type(exc).__name__}: {detail})") from None


def ring_chain(order: list[str], present: set[str]) -> tuple[list[str], bool]:
    """The ring of the cameras a rig has, in the dataset's cyclic order.

    With every camera present the ring is closed. Otherwise the cameras are split where one is
    missing (two cameras either side of a gap do not overlap) and the longest chain that
    follows the cyclic order is returned, not closed: DDAD's 01, 05, 06 becomes 06 -> 01 -> 05.
    """
    have = [c for c in order if c in present]
    if len(have) == len(order):
        return have, True
    n = len(order)
    start = next((i for i in range(n) if order[i] in present and order[i - 1] not in present), None)
    if start is None:
        return have, False
    chains, cur = [], []
    for k in range(n):
        cam = order[(start + k) % n]
        if cam in present:
            cur.append(cam)
        elif cur:
            chains.append(cur)
            cur = []
    if cur:
        chains.append(cur)
    return max(chains, key=len), False


def image_root_for(
    scene_dir: Path, out_dir: Path, *, dataset_root: Path, root_var: str | None
) -> str:
    """image_root of a manifest written to out_dir for a scene in scene_dir.

    Relative to the manifest folder; with root_var "NAME" (or "NAME=DIR"),
    "${NAME:-<DIR relative to out_dir>}/<scene relative to DIR>" so that the environment
    variable NAME can move the data without rewriting the manifests. DIR defaults to the
    dataset root and must contain the scene.
    """
    rel_scene = os.path.relpath(scene_dir, out_dir)
    if not root_var:
        return Path(rel_scene).as_posix()
    if "=" in root_var:
        root_var, var_dir = root_var.split("=", 1)
        dataset_root = Path(var_dir).resolve()
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", root_var):
        raise InputError(
            root_var,
            "root_var",
            "not an environment variable name (letters, digits, '_'; not starting with a digit)",
        )
    default = Path(os.path.relpath(dataset_root, Path(out_dir).resolve())).as_posix()
    inside = Path(os.path.relpath(scene_dir, dataset_root)).as_posix()
    return f"${{{root_var}:-{default}}}/{inside}"
