"""Stage `extract-matches`: region-masked SIFT, mutual ratio matching and the calibrated
epipolar filter for every ring pair of every frame, into OUT/<scene>/matches.h5
(`sfm-pseudo/matches@1`, laid out in docs/formats.md).

Every ratio-test match is stored with its distances, so later stages can re-threshold gamma
without matching again (up to the guided band, 16 px by default, when matching is guided). With
`temporal` (default, when the manifest has world poses) each camera is also matched with itself
in the next `temporal_window` frames (default 2): triangulate uses these to correct the
calibration and to extend tracks. With
`motion` as well (default) SIFT covers each camera's whole image, not only its overlaps, and
every keypoint is matched over time: the motion stereo points of triangulate.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import h5py
import numpy as np

from .cache import (
    MATCHES_FORMAT,
    chunk_path,
    cross_key,
    is_current,
    matches_path,
    pair_key,
    temporal_key,
    write_cache,
)
from .calibration.evidence import SAME_PLACE
from .camera_models import Lens
from .config import ExtractConfig, RegionConfig
from .features import Features, decode_reduction, detect
from .geometry import nearest_pixel, relative_pose
from .guided import Guide
from .images import read_image, read_mask
from .manifest import Manifest, load_manifest
from .matching import calibrated_epipolar_distances, match_descriptors, match_queries
from .regions import pair_regions

TEMPORAL_QUERY_PX = 8.0  # spatial matches this close to their epipolar line are checked over time


def extract_matches(
    manifest_path: Path,
    out_dir: Path,
    cfg: ExtractConfig = ExtractConfig(),
    *,
    overwrite: bool = False,
    chunk: tuple[int, int] | None = None,
) -> tuple[str, Path, dict]:
    """Match one scene. Returns (status 'done' | 'skipped', path of matches.h5, stats).

    chunk = (k, n): only frames [k n, (k + 1) n), into OUT/<scene>/matches.chunks/<k>.h5, for
    chunks.merge_chunks to join (the temporal matches of the chunk's last frames look up to
    temporal_window frames into the next chunk).
    """
    m = load_manifest(manifest_path, check_images=False)
    path = matches_path(out_dir, m.scene)
    config = cfg.to_dict()
    if not overwrite and is_current(
        path, fmt=MATCHES_FORMAT, config=config, manifest_sha256=m.sha256
    ):
        return "skipped", path, {}
    start, stop = (
        (0, len(m.frames)) if chunk is None else (chunk[0] * chunk[1], (chunk[0] + 1) * chunk[1])
    )
    if chunk is not None:
        path, config = chunk_path(out_dir, m.scene, chunk[0]), {**config, "frames": [start, stop]}
        if not overwrite and is_current(
            path, fmt=MATCHES_FORMAT, config=config, manifest_sha256=m.sha256
        ):
            return "skipped", path, {}
    stats = {
        "frames": 0,
        "images": 0,
        "keypoints": 0,
        "matches": 0,
        "inliers": 0,
        "temporal_matches": 0,
        "cross_matches": 0,
        "seconds": {"io": 0.0, "sift": 0.0, "matching": 0.0, "filtering": 0.0},
    }
    t0 = time.perf_counter()
    write_cache(
        path,
        fmt=MATCHES_FORMAT,
        config=config,
        manifest_sha256=m.sha256,
        scene=m.scene,
        fill=lambda f: _fill(f, m, cfg, start, stop, stats),
    )
    stats["seconds"]["total"] = time.perf_counter() - t0
    return "done", path, stats


def _fill(f, m: Manifest, cfg: ExtractConfig, start: int, stop: int, stats: dict) -> dict:
    """Frames [start, stop) of the scene into f, with the temporal matches of each into the
    next temporal_window frames."""
    t = time.perf_counter()
    regions = scene_regions(m, cfg.region)
    still = SAME_PLACE * rig_baseline(m)  # a camera that moved less stood still
    motion = still if motion_stereo(m, cfg) else None
    masks = detection_masks(m, regions, whole=motion is not None)
    stats["seconds"]["io"] += time.perf_counter() - t
    window = cfg.temporal_window if cfg.temporal else 0
    recent = []  # (index, (frame, features)) of the last `window` frames
    last = min(stop + window, len(m.frames))
    for i in range(start, last):
        frame = m.frames[i]
        if i < stop:
            # camera -> (features, matched kps)
            feats = _match_frame(f, m, frame, regions, masks, cfg, stats)
        else:  # the next chunk's first frames, matched here only as temporal partners of ours
            aside = {**stats, "seconds": stats["seconds"]}  # its time counts, its counts do not
            with h5py.File(
                f"aside-{id(aside)}", "w", driver="core", backing_store=False
            ) as scratch:
                feats = _match_frame(scratch, m, frame, regions, masks, cfg, aside)
        for j, earlier in recent:
            if j >= stop:  # both frames in the next chunk: its own matches
                continue
            _match_temporal(
                f, m, earlier, (frame, feats), cfg, stats, motion, gap=i - j, still=still
            )
            if i - j == 1 and motion is not None and cfg.cross_time:
                _match_cross(f, m, earlier, (frame, feats), cfg, stats, motion)
        if window:
            recent = [*recent, (i, (frame, feats))][-window:]
    return stats


def scene_regions(
    m: Manifest, cfg: RegionConfig
) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]:
    """Region masks of every ring pair from the static calibration: {(src, dst): (mask_src,
    mask_dst)}."""
    out = {}
    for src, dst in m.pairs():
        a, b = m.cameras[src], m.cameras[dst]
        T = relative_pose(a.rig_from_cam, b.rig_from_cam)
        out[(src, dst)] = pair_regions(
            a.K, (a.width, a.height), b.K, (b.width, b.height), T, cfg, lenses=(a.lens, b.lens)
        )
    return out


def rig_baseline(m: Manifest) -> float:
    """Median distance (m) between the centres of the ring pairs' cameras (0 without pairs)."""
    c = {n: m.cameras[n].rig_from_cam[:3, 3] for n in m.ring}
    d = [np.linalg.norm(c[a] - c[b]) for a, b in m.pairs()]
    return float(np.median(d)) if d else 0.0


def motion_stereo(m: Manifest, cfg: ExtractConfig) -> bool:
    """Whether every keypoint is matched over time (cfg.motion, temporal, and world poses)."""
    return (
        cfg.motion
        and cfg.temporal
        and len(m.frames) > 1
        and any(fr.world_from_camera(m.cameras[m.ring[0]]) is not None for fr in m.frames)
    )


def detection_masks(m: Manifest, regions: dict, *, whole: bool = False) -> dict[str, np.ndarray]:
    """Per camera: the union of the regions of its pairs (whole: the image), within its
    occlusion mask (static)."""
    out = {}
    for name in m.ring:
        cam = m.cameras[name]
        union = np.full((cam.height, cam.width), whole)
        for (src, dst), (ms, md) in regions.items():
            if name in (src, dst):
                union |= ms if src == name else md
        if cam.mask is not None:
            union &= read_mask(cam.mask, size=(cam.width, cam.height))
        out[name] = union
    return out


def _match_frame(f, m: Manifest, frame, regions, masks, cfg: ExtractConfig, stats: dict) -> dict:
    sec = stats["seconds"]
    feats, raw_uv = {}, {}
    for name in m.ring:
        if name not in frame.images:
            continue
        cam = m.cameras[name]
        t = time.perf_counter()
        reduce = decode_reduction(cfg.sift.scale)
        gray = read_image(frame.images[name], grayscale=True, reduce=reduce)
        # JPEG rounds a reduced size up, other formats may round it down.
        sizes = {
            (-(-cam.height // reduce), -(-cam.width // reduce)),
            (cam.height // reduce, cam.width // reduce),
        }
        if gray.shape not in sizes:
            raise ValueError(
                f"{frame.images[name]}: image is "
                f"{gray.shape[1] * reduce}x{gray.shape[0] * reduce}, "
                f"camera {name} declares {cam.width}x{cam.height}"
            )
        sec["io"] += time.perf_counter() - t
        t = time.perf_counter()
        # once, all regions
        raw = detect(gray, masks[name], cfg.sift, full_size=(cam.width, cam.height))
        sec["sift"] += time.perf_counter() - t
        g = f.create_group(f"{frame.id}/{name}")
        g.attrs.update(width=cam.width, height=cam.height)
        g.create_dataset("keypoints", data=raw.uv)  # raw image pixels
        # the geometry (guidance, epipolar filter) in pixels of an ideal pinhole with the same K
        feats[name] = raw if cam.lens.is_pinhole else _ideal(raw, cam.lens)
        raw_uv[name] = raw.uv  # where the region masks are
        g.create_dataset("scales", data=feats[name].scale)
        g.create_dataset("orientations", data=feats[name].orientation)
        stats["images"] += 1
        stats["keypoints"] += len(feats[name])
    matched: dict[str, list[np.ndarray]] = {name: [] for name in feats}
    for k, (src, dst) in enumerate(m.pairs()):
        if src not in feats or dst not in feats:
            continue
        a, b = _match_pair(
            f.create_group(pair_key(frame.id, k)),
            m,
            frame,
            src,
            dst,
            feats,
            raw_uv,
            regions[(src, dst)],
            cfg,
            stats,
        )
        matched[src].append(a)
        matched[dst].append(b)
    stats["frames"] += 1
    return {
        name: (
            feats[name],
            np.unique(np.concatenate(matched[name])) if matched[name] else np.zeros(0, np.int64),
            raw_uv[name],
        )
        for name in feats
    }


def _match_temporal(
    f,
    m: Manifest,
    prev,
    cur,
    cfg: ExtractConfig,
    stats: dict,
    motion: float | None,
    *,
    gap: int,
    still: float,
) -> None:
    """Each camera at frame t against itself at t+gap: /<t>/temporal/<camera> for the next frame,
    /<t>/temporal<gap>/<camera> beyond it (same datasets as a pair, attrs next = the later frame
    id and cam_next_from_cam). Needs world poses.

    motion: with motion stereo, the distance (m) a camera must have moved for it (below, its
    matches say nothing of depth: calibration.evidence.SAME_PLACE); None without.

    The keypoints that found a spatial partner (within TEMPORAL_QUERY_PX of its epipolar line)
    are the points whose depths the temporal stereo must check: `tracked` flags their matches,
    the calibration's temporal evidence. With motion stereo (motion_stereo) every keypoint of t
    is matched with every one of t+1; otherwise only those are queried, from t into all of t+1
    and from t+1 into all of t, at a fraction of the cost of matching everything (the same
    matches: mutual against all of both). Guided, as the spatial pairs are, by the F of the
    world poses. Beyond the next frame (gap > 1) a camera that moved at most `still` m is not
    matched: its matches give no depth, and the next frame's already chain its tracks.
    """
    (f0, feats0), (f1, feats1) = prev, cur
    sec = stats["seconds"]
    for name in m.ring:
        cam = m.cameras[name]
        w0, w1 = f0.world_from_camera(cam), f1.world_from_camera(cam)
        if w0 is None or w1 is None or name not in feats0 or name not in feats1:
            continue
        T = relative_pose(w0, w1)
        if gap > 1 and not np.linalg.norm(T[:3, 3]) > still:
            continue
        (a, qa, _), (b, qb, _) = feats0[name], feats1[name]
        t = time.perf_counter()
        kind = _tally(stats, "temporal" if gap == 1 else f"temporal gap {gap}")
        guide = _guidance(cam.K, cam.K, T, cfg, kind)
        # A camera that did not move has no baseline to triangulate from: all its matches
        # would give is tracks chained through the whole standing sequence.
        if motion is not None and np.linalg.norm(T[:3, 3]) > motion:
            matches, ratio = _match_subsets(
                a, b, np.flatnonzero(_matchable(a)), np.flatnonzero(_matchable(b)), guide, cfg
            )
            tracked = np.isin(matches[:, 0], qa) | np.isin(matches[:, 1], qb)
        else:
            matches, ratio = _match_both_ways(a, b, qa, qb, guide, cfg)
            tracked = np.ones(len(matches), bool)
        _count(kind, sec, t, matches)
        F, epi = calibrated_epipolar_distances(
            cam.K, cam.K, T, a.uv[matches[:, 0]], b.uv[matches[:, 1]]
        )
        g = f.create_group(temporal_key(f0.id, name, gap))
        g.attrs.update(camera=name, next=f1.id, F=F, cam_next_from_cam=T)
        _store(g, matches, ratio, epi, cfg)
        g.create_dataset("tracked", data=tracked)
        stats["temporal_matches"] += len(matches)


def _match_cross(f, m: Manifest, prev, cur, cfg: ExtractConfig, stats: dict, motion: float) -> None:
    """Each ring pair across time, both ways: src at t against dst at t+1 (/<t>/cross/<k>) and
    dst at t against src at t+1 (/<t>/cross/<k>r), datasets as for a pair, attrs src, dst, next
    and cam_dst_from_cam_src (the world poses). In the two images' overlap regions and guided
    by the F, both of the world poses. Only where the camera moved more than `motion` m: else
    it is the pair at t again."""
    (f0, feats0), (f1, feats1) = prev, cur
    sec = stats["seconds"]
    for k, (src, dst) in enumerate(m.pairs()):
        for flip, (x, y) in enumerate(((src, dst), (dst, src))):
            cx, cy = m.cameras[x], m.cameras[y]
            w0, w1 = f0.world_from_camera(cx), f1.world_from_camera(cy)
            if w0 is None or w1 is None or x not in feats0 or y not in feats1:
                continue
            if np.linalg.norm(f1.world_from_camera(cx)[:3, 3] - w0[:3, 3]) <= motion:
                continue
            (a, _, raw_a), (b, _, raw_b) = feats0[x], feats1[y]
            t = time.perf_counter()
            T = relative_pose(w0, w1)
            mask_x, mask_y = pair_regions(
                cx.K,
                (cx.width, cx.height),
                cy.K,
                (cy.width, cy.height),
                T,
                cfg.region,
                lenses=(cx.lens, cy.lens),
            )
            ia = np.flatnonzero(_inside(mask_x, raw_a) & _matchable(a))
            ib = np.flatnonzero(_inside(mask_y, raw_b) & _matchable(b))
            kind = _tally(stats, "across time")
            guide = _guidance(cx.K, cy.K, T, cfg, kind)
            matches, ratio = _match_subsets(a, b, ia, ib, guide, cfg)
            _count(kind, sec, t, matches)
            F, epi = calibrated_epipolar_distances(
                cx.K, cy.K, T, a.uv[matches[:, 0]], b.uv[matches[:, 1]]
            )
            g = f.create_group(cross_key(f0.id, k, bool(flip)))
            g.attrs.update(src=x, dst=y, next=f1.id, F=F, cam_dst_from_cam_src=T)
            _store(g, matches, ratio, epi, cfg)
            stats["cross_matches"] += len(matches)


def _match_subsets(a: Features, b: Features, ia, ib, guide: dict, cfg: ExtractConfig) -> tuple:
    """Mutual matches (M, 2) into a and b among the keypoints ia of a and ib of b, and their
    ratios (M,). guide: _guidance's."""
    local, ratio = match_descriptors(
        a.descriptors[ia], b.descriptors[ib], cfg.match, a.uv[ia], b.uv[ib], **guide
    )
    if not len(local):
        return np.zeros((0, 2), np.int64), ratio
    return np.stack([ia[local[:, 0]], ib[local[:, 1]]], 1), ratio


def _match_both_ways(a: Features, b: Features, qa, qb, guide: dict, cfg: ExtractConfig):
    """The matches of the queries qa of a into b and qb of b into a, joined: (M, 2), (M,)."""
    fwd, r_fwd = match_queries(
        a.descriptors, b.descriptors, qa, cfg.match, uv_a=a.uv, uv_b=b.uv, **guide
    )
    back = {**guide, "guide": guide["guide"].reversed()} if guide else {}
    bwd, r_bwd = match_queries(
        b.descriptors, a.descriptors, qb, cfg.match, uv_a=b.uv, uv_b=a.uv, **back
    )
    both = np.concatenate([fwd, bwd[:, ::-1]])
    matches, first = np.unique(both, axis=0, return_index=True)
    return matches, np.concatenate([r_fwd, r_bwd])[first]


def _match_pair(
    g, m: Manifest, frame, src, dst, feats, raw_uv, masks, cfg: ExtractConfig, stats
) -> tuple:
    sec = stats["seconds"]
    a, b = feats[src], feats[dst]
    t = time.perf_counter()
    T = m.cam_from_cam(frame, src=src, dst=dst, use_world_poses=cfg.use_world_poses)
    # in the pair's regions (raw pixels), with an ideal-pinhole pixel (past 80 degrees: none)
    ia = np.flatnonzero(_inside(masks[0], raw_uv[src]) & _matchable(a))
    ib = np.flatnonzero(_inside(masks[1], raw_uv[dst]) & _matchable(b))
    kind = _tally(stats, "rig pair")
    guide = _guidance(m.cameras[src].K, m.cameras[dst].K, T, cfg, kind)
    matches, ratio = _match_subsets(a, b, ia, ib, guide, cfg)
    _count(kind, sec, t, matches)
    t = time.perf_counter()
    F, epi = calibrated_epipolar_distances(
        m.cameras[src].K, m.cameras[dst].K, T, a.uv[matches[:, 0]], b.uv[matches[:, 1]]
    )
    sec["filtering"] += time.perf_counter() - t
    g.attrs.update(src=src, dst=dst, F=F, cam_dst_from_cam_src=T, candidates=[len(ia), len(ib)])
    inlier = _store(g, matches, ratio, epi, cfg)
    stats["matches"] += len(matches)
    stats["inliers"] += int(inlier.sum())
    loose = np.all(epi <= TEMPORAL_QUERY_PX / cfg.sift.scale, axis=1)
    return matches[loose, 0], matches[loose, 1]


def _store(g, matches: np.ndarray, ratio: np.ndarray, epi: np.ndarray, cfg: ExtractConfig):
    """A match group's datasets (docs/formats.md): matches (M, 2), ratio (M,), epipolar (M, 2)
    and inlier (M,), both distances within gamma. Returns inlier."""
    inlier = np.all(epi <= cfg.match.gamma, axis=1)
    g.create_dataset("matches", data=matches.astype(np.int32))
    g.create_dataset("ratio", data=ratio.astype(np.float32))
    g.create_dataset("epipolar", data=epi)
    g.create_dataset("inlier", data=inlier)
    return inlier


def _guidance(K_q, K_t, cam_t_from_cam_q, cfg: ExtractConfig, tally: dict) -> dict:
    """Guided-matching arguments in ideal-pinhole pixels (none when cfg.match.guided_band is
    0); the search adds its comparisons and times to `tally`."""
    if cfg.match.guided_band <= 0:
        return {}
    guide = Guide.from_pose(
        K_q, K_t, cam_t_from_cam_q, band=cfg.match.guided_band, near=cfg.match.guided_near
    )
    return {"guide": guide, "device": cfg.device, "tally": tally}


def _tally(stats: dict, kind: str) -> dict:
    """The running figures of one kind of pair: stats["by_kind"][kind] (docs/formats.md)."""
    zero = {"pairs": 0, "matches": 0, "seconds": 0.0, "comparisons": 0, "products_s": 0.0}
    return stats.setdefault("by_kind", {}).setdefault(kind, {**zero, "grouping_s": 0.0})


def _count(kind: dict, sec: dict, start: float, matches: np.ndarray) -> None:
    elapsed = time.perf_counter() - start
    sec["matching"] += elapsed
    kind["seconds"] += elapsed
    kind["pairs"] += 1
    kind["matches"] += len(matches)


def _matchable(feats: Features) -> np.ndarray:
    """(N,) bool: the keypoints with an ideal-pinhole pixel (past MAX_IDEAL_DEG a lens's have
    none, NaN)."""
    return np.isfinite(feats.uv).all(1)


def _inside(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    return mask[nearest_pixel(uv, mask.shape)]


def _ideal(raw: Features, lens: Lens) -> Features:
    """The keypoints in ideal-pinhole pixels of the lens (NaN past camera_models.MAX_IDEAL_DEG:
    never matched)."""
    return dataclasses.replace(raw, uv=lens.to_ideal(raw.uv).astype(np.float32))
