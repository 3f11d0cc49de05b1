"""Copies of a pseudo-depth cache with a real rig's errors: matching noise, a per-camera bias as
of an uncorrected rotation, and sparser copies that keep whole tracks.

The synthetic pseudo depths are nearly exact (median abs rel 0.0007), so training on them is
close to training on the ground truth. Real ones are not (DDAD scene_02: 0.016 with the scene
calibration, 0.108 with the paper's recipe); these copies let a training recipe be judged on
pseudo depths as bad as a real rig's."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np

from sfm_pseudo.cache import PSEUDO_DEPTH_FORMAT, image_key, open_cache, pseudo_depth_path
from sfm_pseudo.manifest import load_manifest


def degraded_pseudo(
    pseudo: Path,
    train: list[Path],
    out: Path,
    *,
    noise: float,
    bias_deg: float,
    bias_per: str = "street",
    keep: float = 1.0,
    gross: float = 0.0,
    seed: int = 0,
) -> tuple[Path, dict[str, float]]:
    """A copy of the pseudo depths of the `train` manifests in `out`, with its median / p95 abs
    rel against the clean ones and the share of points kept.

    Two errors, drawn once per street from `seed`:
      noise  every point's depth times exp(N(0, noise)) (matching noise);
      bias   every camera's points get the inverse-depth offset of a rotation error
             delta ~ N(0, bias_deg) about the axis that moves them along the epipolar line:
             1/z' = 1/z + delta / b, b the distance (m) to the nearest ring neighbour (to first
             order, what an uncorrected rotation of one camera of a stereo pair does to its
             triangulated depths).
    bias_per "street" draws each street's camera errors anew (over several streets they average
    out); "rig" draws them once for all streets, scaled to an RMS of bias_deg, as of one
    miscalibrated car. The noise draws are the same either way, so the two copies differ in the
    bias only. keep < 1 then keeps that share of the points (`kept_points`): a subset of the
    copy with keep = 1. gross > 0 gives that share of each image's points a gross error, as of a
    look-alike matched on its epipolar line: its depth times a factor log-uniform in
    [1/GROSS_MAX, 1/GROSS_MIN] or [GROSS_MIN, GROSS_MAX]. Every copy carries the inlier_prob
    that triangulate would write for its depths (sfm_pseudo.inlier). Made once: an `out` that
    holds every street is reused.
    """
    streets = [load_manifest(t) for t in train]
    if not all(pseudo_depth_path(out, m.scene).is_file() for m in streets):
        _write_copy(
            pseudo,
            streets,
            out,
            noise=noise,
            bias_deg=bias_deg,
            bias_per=bias_per,
            keep=keep,
            gross=gross,
            seed=seed,
        )
    rel, n_clean = [], 0
    for i, m in enumerate(streets):
        with (
            open_cache(pseudo_depth_path(pseudo, m.scene), PSEUDO_DEPTH_FORMAT) as a,
            open_cache(pseudo_depth_path(out, m.scene), PSEUDO_DEPTH_FORMAT) as b,
        ):
            for key, _ in image_keys(m):
                clean = a[key]["depth"][()]
                kept = kept_points(a[key], keep=keep, seed=seed, street=i, image=key)
                rel.append(np.abs(b[key]["depth"][()] / clean[kept] - 1))
                n_clean += len(clean)
    rel = np.concatenate(rel)
    return out, {
        "median_abs_rel": float(np.median(rel)),
        "p95_abs_rel": float(np.percentile(rel, 95)),
        "points": len(rel) / max(n_clean, 1),
    }


def _write_copy(
    pseudo: Path,
    streets: list,
    out: Path,
    *,
    noise: float,
    bias_deg: float,
    bias_per: str,
    keep: float,
    gross: float,
    seed: int,
) -> None:
    """Write the degraded copy into out.part, then rename it to out (a stopped run leaves no
    half copy that a later one would take for made)."""
    shutil.rmtree(out, ignore_errors=True)  # one made for other streets
    part = out.with_name(out.name + ".part")
    shutil.rmtree(part, ignore_errors=True)
    shutil.copytree(pseudo, part, ignore=shutil.ignore_patterns("matches.h5", "*.lock"))
    # the rig's errors, one draw for all streets; six values are a poor sample of the spread,
    # so scaled to an RMS of bias_deg
    rig = np.random.default_rng([seed, 2**32 - 1]).normal(0, 1, len(streets[0].ring))
    rig *= bias_deg / np.sqrt(np.mean(rig**2))
    for i, m in enumerate(streets):
        rng = np.random.default_rng([seed, i])
        delta = rng.normal(0, bias_deg, len(m.ring))  # drawn either way: the same noise below
        offset = np.deg2rad(rig if bias_per == "rig" else delta) / nearest_neighbour_gap(m)
        with h5py.File(pseudo_depth_path(part, m.scene), "r+") as f:
            for key, k in image_keys(m):
                d = f[key]["depth"]
                z = d[()].astype(np.float64)
                z = z * np.exp(rng.normal(0, noise, z.shape)) if noise > 0 else z
                # past infinity: 1 km
                z = 1 / np.maximum(1 / z + offset[k], 1e-3)
                if gross > 0:  # drawn apart, so that the other errors stay the same draws
                    z = z * gross_factors(np.random.default_rng([seed, i, k, 7]), len(z), gross)
                d[...] = z.astype(np.float32)
                if keep < 1:
                    subset(f[key], kept_points(f[key], keep=keep, seed=seed, street=i, image=key))
            rewrite_inlier_prob(f, m)
    part.rename(out)


GROSS_MIN, GROSS_MAX = 1.25, 2.0  # the factor of a planted gross error (or its inverse)


def gross_factors(rng: np.random.Generator, n: int, share: float) -> np.ndarray:
    """(n,) 1, except a `share` of the points: log-uniform in [GROSS_MIN, GROSS_MAX], inverted
    for half of them."""
    out = np.ones(n)
    bad = rng.random(n) < share
    factor = np.exp(rng.uniform(np.log(GROSS_MIN), np.log(GROSS_MAX), n))
    out[bad] = np.where(rng.random(n) < 0.5, factor, 1 / factor)[bad]
    return out


def rewrite_inlier_prob(f: h5py.File, m) -> None:
    """The inlier_prob of the degraded depths (sfm_pseudo.inlier, over the street's points, as
    triangulate computes it), written over the copied one."""
    from sfm_pseudo.inlier import inlier_prob

    keys = [key for key, _ in image_keys(m)]
    parts = [(f[key]["uv"][()], f[key]["depth"][()], f[key]["sigma"][()]) for key in keys]
    image = np.concatenate([np.full(len(p[1]), j) for j, p in enumerate(parts)])
    uv, depth, sigma = (np.concatenate(x) for x in zip(*parts))
    prob = inlier_prob(image, uv.reshape(-1, 2), depth.astype(np.float64), sigma)
    bounds = np.cumsum([0] + [len(p[1]) for p in parts])
    for j, key in enumerate(keys):
        if "inlier_prob" in f[key]:
            del f[key]["inlier_prob"]
        f[key].create_dataset(
            "inlier_prob", data=prob[bounds[j] : bounds[j + 1]].astype(np.float32)
        )


def nearest_neighbour_gap(m) -> np.ndarray:
    """(N,) m: each ring camera's distance to the nearest other camera centre."""
    centres = np.stack([m.cameras[n].rig_from_cam[:3, 3] for n in m.ring])
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    return (gaps + np.diag(np.full(len(m.ring), np.inf))).min(1)


def kept_points(
    group: h5py.Group, *, keep: float, seed: int, street: int, image: str
) -> np.ndarray:
    """(N,) bool: the points of an image that a sparser copy keeps. Whole tracks, each with
    probability `keep` (a hash of its id, so that a kept point's partners at t-1 and t+1, which
    the track loss needs, are kept with it), and a point without a track (id -1) with
    probability `keep`, drawn per image."""
    n = len(group["depth"])
    if keep >= 1:
        return np.ones(n, bool)
    track = group["track"][()].astype(np.int64) if "track" in group else np.full(n, -1)
    # Fibonacci hashing: id x 2^32 / golden ratio, spread evenly over [0, 1) for consecutive ids
    # (-1 wraps to a value that `loose` replaces)
    salt = np.uint64(street * 40503 + seed)
    u = (track.astype(np.uint64) * np.uint64(2654435769) + salt) % np.uint64(2**32) / 2**32
    loose = np.random.default_rng([seed, street, *image.encode()]).random(n)
    return np.where(track >= 0, u, loose) < keep


def subset(group: h5py.Group, mask: np.ndarray) -> None:
    """Keep only the masked points in every per-point dataset of an image's group."""
    for name in list(group):
        data = group[name][()]
        del group[name]
        group.create_dataset(name, data=data[mask])


def image_keys(m) -> list[tuple[str, int]]:
    """The pseudo-depth groups of a manifest's images (triangulate writes one for each), with
    each image's camera index in the ring."""
    return [
        (image_key(frame.id, name), k)
        for frame in m.frames
        for k, name in enumerate(m.ring)
        if name in frame.images
    ]
