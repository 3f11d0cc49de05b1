"""One rig, one calibration: the scenes of one rig pooled into one fit, whose rotations any scene
of that rig may then use (`triangulate --calibration FILE`; issue 52).

A fleet records many scenes with one rig, and a scene that cannot check its own calibration (one
frame, a car standing still) can use what the rig's moving scenes measured. The rig's
calibration belongs to the rig, not to the scene.

A rig is the ring's camera names in order and, per camera, its image size, intrinsics, lens and
given rotation (`describe`). A correction is a rotation of each camera relative to its given
calibration, so scenes whose given rotations agree to RIG_ROTATION_TOL_DEG, well under any
correction the fit resolves, share it. The camera centres are not compared: a rotation about the
centre does not depend on where the centre is, and adapters that derive a rig from per-frame
poses (PandaSet) state centres that move with the car's speed; their spread is reported.

The pooled fit is calibrate's own (`solve`) on one graph of all the scenes (`merge_graphs`):
each scene keeps its own world poses, no track spans two scenes, and the held-out tracks of
every scene judge the correction by the same no-harm rule.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np

from ..cache import MATCHES_FORMAT, is_current, matches_path, open_cache
from ..config import CalibrateConfig
from ..errors import InputError
from ..manifest import Manifest, load_manifest
from ..tracks import SceneGraph, load_graph, matches_config
from .file import (
    RIG_CALIBRATION_FORMAT,
    describe,
    difference,
    rig_calibration_path,
    write_rig_calibration,
)


def check_one_rig(manifests: list[Manifest]) -> dict:
    """The rig of the first manifest; InputError naming the manifest, camera and field of the
    first scene whose rig differs from it."""
    rig = describe(manifests[0])
    for m in manifests[1:]:
        found = difference(rig, describe(m))
        if found is not None:
            field, why = found
            raise InputError(
                m.file, field, f"{why} in {manifests[0].file}: not one rig, not pooled"
            )
    return rig


def centre_spread_m(manifests: list[Manifest]) -> dict[str, float]:
    """Per camera, the largest distance (m) of its given centre from the first scene's."""
    first = manifests[0]
    return {
        name: float(
            max(
                np.linalg.norm(
                    m.cameras[name].rig_from_cam[:3, 3] - first.cameras[name].rig_from_cam[:3, 3]
                )
                for m in manifests
            )
        )
        for name in first.ring
    }


def merge_graphs(graphs: list[SceneGraph]) -> SceneGraph:
    """One graph of the scenes of one rig: images, nodes and edges concatenated, each image's
    scene in `scene`, frames numbered on with one empty frame between scenes (so that no image
    has a frame t + 1 in another scene: the trigger model looks there). Frame ids are
    '<scene index>:<frame id>', the gaps ''."""
    if any(g.ring != graphs[0].ring for g in graphs):
        raise ValueError("the scenes' rings differ")
    first_frame = np.cumsum([0] + [len(g.frame_ids) + 1 for g in graphs])
    first_image = np.cumsum([0] + [g.n_images for g in graphs])
    first_node = np.cumsum([0] + [len(g.uv) for g in graphs])

    def joined(part) -> np.ndarray:
        return np.concatenate([part(s, g) for s, g in enumerate(graphs)])

    frame_ids = [i for s, g in enumerate(graphs) for i in (*(f"{s}:{f}" for f in g.frame_ids), "")]
    return SceneGraph(
        frame=joined(lambda s, g: g.frame + first_frame[s]),
        camera=joined(lambda s, g: g.camera),
        K=joined(lambda s, g: g.K),
        world_from_cam=joined(lambda s, g: g.world_from_cam),
        image=joined(lambda s, g: g.image + first_image[s]),
        uv=joined(lambda s, g: g.uv),
        edges=joined(lambda s, g: g.edges.reshape(-1, 2) + first_node[s]),
        kind=joined(lambda s, g: g.kind),
        group=joined(lambda s, g: g.group),
        frame_ids=tuple(frame_ids[:-1]),
        ring=graphs[0].ring,
        uv_raw=joined(lambda s, g: g.raw_uv) if any(g.uv_raw is not None for g in graphs) else None,
        scene=joined(lambda s, g: np.full(g.n_images, s)),
    )


def calibrate_rig(
    manifest_paths: list[Path],
    out_dir: Path,
    cfg: CalibrateConfig = CalibrateConfig(),
    *,
    name: str,
    overwrite: bool = False,
) -> tuple[str, Path, dict]:
    """Fit one set of rotations from every scene's OUT/<scene>/matches.h5, verify it on all of
    their held-out tracks, and write OUT/<name>.calibration.json. Returns (status, path,
    summary). InputError before any work when the scenes are not one rig."""
    from ..calibrate import solve  # the stage module imports this package

    ms = [load_manifest(p, check_images=False) for p in manifest_paths]
    rig = check_one_rig(ms)
    for m in ms:
        cfg.check_manifest(m, "")
    path = rig_calibration_path(out_dir, name)
    graphs, scenes, bands = [], {}, []
    for m in ms:
        with open_cache(matches_path(out_dir, m.scene), MATCHES_FORMAT, manifest=m) as mf:
            match_cfg = matches_config(mf)
            use_world = match_cfg.get("use_world_poses", True)
            graphs.append(load_graph(mf, m, use_world_poses=use_world, motion=False))
        scenes[m.scene] = {"manifest_sha256": m.sha256, "matches_config": match_cfg}
        bands.append(float(match_cfg["match"].get("guided_band", 0.0)))
    config = {"calibrate": cfg.to_dict(), "scenes": scenes}
    key = hashlib.sha256(json.dumps(sorted(scenes), sort_keys=True).encode()).hexdigest()
    if not overwrite and is_current(
        path, fmt=RIG_CALIBRATION_FORMAT, config=config, manifest_sha256=key
    ):
        return "skipped", path, json.loads(path.read_text())["summary"]
    t0 = time.perf_counter()
    # the widest band of the scenes: a match outside it is not in any cache
    # a rig's file carries rotations: each scene's trigger offsets act on its own motion
    doc = solve(merge_graphs(graphs), ms[0], cfg, band=max(bands) or None, timing=False)
    doc["seconds"] = time.perf_counter() - t0
    doc["rig"] = {
        "name": name,
        "scenes": [m.scene for m in ms],
        "manifests": [str(m.file) for m in ms],
        "cameras": rig,
        "centre_spread_m": centre_spread_m(ms),
    }
    doc["summary"] = {**doc["summary"], "rig": name, "scenes": len(ms)}
    write_rig_calibration(path, config=config, key=key, doc=doc)
    return "done", path, doc["summary"]


def rig_summary(status: str, path: Path, summary: dict) -> str:
    """One line: the rig, its scenes, whether the correction was applied and how large."""
    what = (
        f"applied ({summary.get('part')}), largest correction "
        f"{summary['max_correction_deg']:.2f} deg"
        if summary.get("applied")
        else "not applied: the given calibration stands (the file says why)"
    )
    n, scenes = summary.get("warnings", 0), summary.get("scenes", 0)
    return (
        f"calibrate --rig {summary.get('rig')}: {status}, {scenes} scene{'s' * (scenes != 1)}, "
        f"{what}; "
        f"{path}" + (f"; {n} warning{'s' * (n > 1)} (in the file)" if n else "")
    )
