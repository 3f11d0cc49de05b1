"""Does the training recipe keep and improve the SfM-learned metric scale? (the paper's Table 4)

Synthetic training streets (--train-streets, six cameras, FRAMES frames each, rendered at
640x384) and held-out streets of other seeds (--held-out, 4 frames each); the recipe's defaults
(depth_train.config) trained at 160x96. Rows, each scored on the held-out frames:

    pretrain                 P steps of SfM pretraining (the recipe's stage 1)
    pretrain + finetune      + F steps of the recipe's finetuning (stage 2)
    continued pretraining    + F more steps of pretraining (the fair comparator: same steps)
    finetune from scratch    P + F steps of finetuning only
    temporal-only finetune   + F steps of finetuning without the spatial loss
    GT-pose finetune         + F steps of finetuning with the true motion (an oracle)

With --velocity-weight W > 0 the first three rows run again with the velocity departure in both
stages (PackNet-SfM's supervision of the predicted travel by the world poses, weight W), and
with --track-weight W > 0 with the track departure (the motion supervised by the pseudo
points' temporal tracks): "velocity: ..." and "track: ..." rows, side by side with the
recipe's in the same run. --warmup-steps W adds a twin of every "+ finetune" row whose
learning rate ramps up over its first W steps, --valid-norm one with the spatial loss averaged
over the overlap's valid pixels, --finetune-pseudo-weight W one that keeps W x the pseudo-depth
term (warmed up too when --warmup-steps is given; with --pseudo-term-sigma each point weighted by
1 / its triangulation sigma, with --pseudo-term-shape comparing only the shape, log depth up to
each image's scale); --twins-only runs of the main rows only the
pretraining and those twins (training on the CPU is deterministic at a given thread count, so
the rows of an earlier run with the same seeds and threads stand; another thread count moves
them in the third digit); --skip-plain-finetune
keeps the pretraining, the twins and continued pretraining (the rows a preset is judged by);
--departures-only skips the recipe's own rows. --main-only skips the three
single-seed rows, --single-seed-only runs only them (and the pretraining they start from). The
single-seed rows run for the recipe and for each departure asked for.

The synthetic pseudo depths are nearly exact (median abs rel 0.0007), real ones are not (DDAD
scene_02: 0.016 with the scene calibration, 0.108 with the paper's recipe). --pseudo-noise SIGMA
and --pseudo-bias DEG train every row on a copy of them with a real rig's errors (matching
noise; a per-camera bias as of an uncorrected rotation: see degraded_pseudo) and print its abs
rel against the clean copy; the rows are then named with the tag "[noiseSIGMA_biasDEG]" and
their runs kept apart in --work. "--pseudo-noise 0.024 --pseudo-bias 1.5" gives a median abs rel
of 0.117, the paper's DDAD level (0.024 alone: 0.016, ours on DDAD). The bias is drawn per street
(it averages out over the training streets) or, with --pseudo-bias-per rig, once for the rig (a
systematic error, as of one miscalibrated car; rows tagged "..._rig"). Our pipeline gives about
740 points an image on these streets and 1100 on DDAD scene_02; the paper's recipe gives 127 there.
--pseudo-keep SHARE trains on a sparser copy that keeps that share of the tracks, whole (of the
same degraded points when combined with the two above; rows tagged "..._keepSHARE"): whether
the photometric losses gain more where the pseudo depths are as sparse as the paper's.

The main rows run for every seed (--seeds 0 1 2); the others once, with the first seed. Seeds
can run apart (a seed a run, each with its own --out) and be merged: --table A.json B.json
prints the table of their rows, with the seed-to-seed spread, and under it every row's gain
over continued pretraining paired by seed (both start from the same pretraining, so the spread
they share cancels): mean +- sd, the seeds it wins, the paired t and its p, and the mean gain over the
larger of the two rows' seed-to-seed spreads (the issue's target: above 1); and under that,
where the gain is: the same paired gain in the pixels' abs rel inside and outside the overlaps
and by range of true depth (0-5, 5-10, 10-20, 20-40, 40-80 m). Columns: scale-aware abs
rel and delta < 1.25 without median scaling, the median pred/GT scale inside and outside the
camera overlaps, the multi-view consistency abs rel, and the median predicted / true camera
travel (translation ratio) and the median cosine between the predicted and the true
translation (t cos: its direction) on the held-out frames.

    .venv/bin/python benchmarks/bench_training_recipe.py [--pre-epochs 10] [--ft-epochs 10]
        [--seeds 0 1 2] [--frames 10] [--train-streets 11 12 14 15] [--held-out 13 16]
        [--encoder-weights resnet34.pth] [--out results.json] [--work DIR]
        [--velocity-weight 0.1] [--track-weight 10] [--warmup-steps 12] [--valid-norm]
        [--init-depth-from-pseudo] [--pseudo-noise 0.024] [--pseudo-bias 1.5] [--pseudo-bias-per rig]
        [--pseudo-keep 0.15]
        [--finetune-pseudo-weight 0.1] [--pseudo-term-sigma] [--pseudo-term-shape] [--twins-only] [--skip-plain-finetune]
        [--departures-only] [--main-only]
        [--single-seed-only] [--table A.json B.json]

Rows are written to --out as they finish, so a long run that is stopped keeps what it has; with
--work DIR the streets, their pseudo depths and the training runs stay in DIR, and a later run
(another row, another seed) renders nothing again and reuses the runs it shares. Columns "ovl"
and "out": the held-out pixels' abs rel inside and outside the camera overlaps; "train": abs
rel on the training frames.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import sys
import tempfile
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import scipy.stats  # noqa: E402
import torch  # noqa: E402

from depth_train.config import ModelConfig, TrainConfig  # noqa: E402
from depth_train.data import DataConfig, SurroundDataset  # noqa: E402
from depth_train.evaluate import evaluate, predict  # noqa: E402
from depth_train.losses import translation_ratio  # noqa: E402
from depth_train.train import Trainer, model_from_checkpoint  # noqa: E402
from sfm_pseudo.cache import PSEUDO_DEPTH_FORMAT, image_key, open_cache, pseudo_depth_path  # noqa: E402
from sfm_pseudo.extract_matches import PRESETS as EXTRACT, scene_regions  # noqa: E402
from sfm_pseudo.gt import gt_depth_image  # noqa: E402
from sfm_pseudo.manifest import load_manifest  # noqa: E402
from sfm_pseudo.regions import RegionConfig  # noqa: E402
from sfm_pseudo.run import RunOptions, run_stage  # noqa: E402
from sfm_pseudo.synthetic import make_synthetic  # noqa: E402
from sfm_pseudo.triangulate import PRESETS as TRIANGULATE  # noqa: E402

# Four streets: at the same number of steps, two streets of 8 frames generalise to a third at
# held-out scale 1.10-1.25 (pretraining, track loss, seed 0), four of 5 frames at 1.04-1.12.
TRAIN_STREETS, HELD_OUT_STREETS = (11, 12, 14, 15), (13, 16)


def scenes(tmp: Path, frames: int, train_streets: list[int], held_out: list[int]) -> tuple[list[Path], Path, list[Path]]:
    """Training manifests with their pseudo depths, and the held-out manifests."""
    def street(folder: Path, frames: int, seed: int) -> Path:  # rendered once per --work folder
        done = folder / "manifest.json"
        return done if done.is_file() else make_synthetic(folder, cameras=6, frames=frames, seed=seed)

    train = [street(tmp / f"train{s}_f{frames}", frames, s) for s in train_streets]
    held = [street(tmp / f"held{s}", 4, s) for s in held_out]
    # made once per --work; skipped when made, so that seeds started side by side on one --work do
    # not meet at the stages' folder lock
    if not all(pseudo_depth_path(tmp / "pseudo", load_manifest(t).scene).is_file() for t in train):
        for stage, cfg in (("extract-matches", EXTRACT["overlap"]), ("triangulate", TRIANGULATE["default"])):
            outcome = run_stage(stage, train, tmp / "pseudo", cfg, RunOptions(progress=False))
            assert not outcome.failed, [r.error for r in outcome.failed]
    return train, tmp / "pseudo", held


def degraded_pseudo(pseudo: Path, train: list[Path], out: Path, *, noise: float, bias_deg: float,
                    bias_per: str = "street", keep: float = 1.0, seed: int = 0) -> tuple[Path, dict[str, float]]:
    """A copy of the pseudo depths with a real rig's errors (--pseudo-noise, --pseudo-bias),
    and its median / p95 abs rel against the clean ones (themselves within 0.1% of the truth).

    The synthetic pseudo depths are nearly exact (median abs rel 0.0007), so continued pretraining
    on them is close to training on the ground truth. Real ones are not: DDAD scene_02 scores
    0.016 with the scene calibration, 0.046 with the given one, 0.108 with the paper's recipe.
    Two errors, drawn once per street from `seed`:
      noise  every point's depth times exp(N(0, noise)) (matching noise);
      bias   every camera's points get the inverse-depth offset of a rotation error
             delta ~ N(0, bias_deg) about the axis that moves them along the epipolar line:
             1/z' = 1/z + delta / b, b the distance to the nearest ring neighbour (to first
             order, what an uncorrected rotation of one camera of a stereo pair does to its
             triangulated depths). Training itself keeps the true extrinsics.
    bias_per "street" draws each street's camera errors anew, so that over several streets they
    average out; "rig" draws them once for all streets (scaled to an RMS of bias_deg), as of one
    miscalibrated car: a systematic error that more pseudo-depth supervision cannot average
    away. The noise is the same draw either way, so the two copies differ in the bias only.
    keep < 1 then keeps that share of the points (see kept_points): a sparser cache with the same
    errors, a subset of the copy with keep = 1. The stats are those of the kept points, with
    "points": the share kept.
    """
    streets = [load_manifest(t) for t in train]
    if not all(pseudo_depth_path(out, m.scene).is_file() for m in streets):  # made once per --work
        shutil.rmtree(out, ignore_errors=True)  # one of other streets
        part = out.with_name(out.name + ".part")
        shutil.rmtree(part, ignore_errors=True)
        shutil.copytree(pseudo, part, ignore=shutil.ignore_patterns("matches.h5", "*.lock"))
        # the rig's errors, one draw for all streets; six values are a poor sample of the spread,
        # so scaled to an RMS of bias_deg
        rig = np.random.default_rng([seed, 2 ** 32 - 1]).normal(0, 1, len(streets[0].ring))
        rig *= bias_deg / np.sqrt(np.mean(rig ** 2))
        for i, m in enumerate(streets):
            rng = np.random.default_rng([seed, i])
            centres = np.stack([m.cameras[n].rig_from_cam[:3, 3] for n in m.ring])
            gaps = np.linalg.norm(centres[:, None] - centres[None], axis=-1) + np.diag(np.full(len(m.ring), np.inf))
            delta = rng.normal(0, bias_deg, len(m.ring))  # drawn either way: the same noise draws below
            offset = np.deg2rad(rig if bias_per == "rig" else delta) / gaps.min(1)  # (N,) 1/m
            with h5py.File(pseudo_depth_path(part, m.scene), "r+") as f:
                for key, k in _image_keys(m):
                    d = f[key]["depth"]
                    z = d[()].astype(np.float64)
                    z = z * np.exp(rng.normal(0, noise, z.shape)) if noise > 0 else z
                    d[...] = (1 / np.maximum(1 / z + offset[k], 1e-3)).astype(np.float32)  # past infinity: 1 km
                    if keep < 1:
                        _subset(f[key], kept_points(f[key], keep=keep, seed=seed, street=i, image=key))
        part.rename(out)
    rel, n_clean = [], 0
    for i, m in enumerate(streets):
        with (open_cache(pseudo_depth_path(pseudo, m.scene), PSEUDO_DEPTH_FORMAT) as a,
              open_cache(pseudo_depth_path(out, m.scene), PSEUDO_DEPTH_FORMAT) as b):
            for key, _ in _image_keys(m):
                clean = a[key]["depth"][()]
                rel.append(np.abs(b[key]["depth"][()] / clean[kept_points(a[key], keep=keep, seed=seed, street=i,
                                                                          image=key)] - 1))
                n_clean += len(clean)
    rel = np.concatenate(rel)
    return out, {"median_abs_rel": float(np.median(rel)), "p95_abs_rel": float(np.percentile(rel, 95)),
                 "points": len(rel) / max(n_clean, 1)}


def kept_points(group: h5py.Group, *, keep: float, seed: int, street: int, image: str) -> np.ndarray:
    """(N,) bool: the points of an image that a --pseudo-keep copy keeps. Whole tracks, each with
    probability `keep` (a hash of its id, so that a kept point's partners at t-1 and t+1, which the
    track loss needs, are kept with it), and a point without a track (id -1) with probability
    `keep`, drawn per image."""
    n = len(group["depth"])
    if keep >= 1:
        return np.ones(n, bool)
    track = group["track"][()].astype(np.int64) if "track" in group else np.full(n, -1)
    # Fibonacci hashing: the fractional part of id / golden ratio, spread evenly over [0, 1) for
    # consecutive ids (-1 wraps to a value that `loose` replaces)
    u = (track.astype(np.uint64) * np.uint64(2654435769) + np.uint64(street * 40503 + seed)) % np.uint64(2 ** 32) / 2 ** 32
    loose = np.random.default_rng([seed, street, *image.encode()]).random(n)
    return np.where(track >= 0, u, loose) < keep


def _subset(group: h5py.Group, mask: np.ndarray) -> None:
    """Keep only the masked points in every per-point dataset of an image's group."""
    for name in list(group):
        data = group[name][()]
        del group[name]
        group.create_dataset(name, data=data[mask])


def _image_keys(m) -> list[tuple[str, int]]:
    """The pseudo-depth groups of a manifest's images (triangulate writes one for each), with
    each image's camera index in the ring."""
    return [(image_key(frame.id, name), k) for frame in m.frames for k, name in enumerate(m.ring)
            if name in frame.images]


def pixel_ratios(model, manifests: list[Path]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M,) pred/GT, GT depth and whether in a camera overlap (calibrated frusta), for every
    pixel of the manifests' frames with ground truth in (0.1, 80) m."""
    ratio, depth, inside = [], [], []
    for m in map(load_manifest, manifests):
        regions = scene_regions(m, RegionConfig())
        for frame in m.frames:
            pred = predict(model, m, frame)
            for k, name in enumerate(m.ring):
                gt, _ = gt_depth_image(frame, m.cameras[name])
                ok = (gt > 0.1) & (gt < 80)
                overlap = np.zeros_like(ok)
                for (src, dst), (a, b) in regions.items():
                    overlap |= a if src == name else b if dst == name else False
                ratio.append(pred[k][ok] / gt[ok])
                depth.append(gt[ok])
                inside.append(overlap[ok])
    return np.concatenate(ratio), np.concatenate(depth), np.concatenate(inside)


DEPTH_BINS = (0, 5, 10, 20, 40, 80)  # m: ranges of true depth


def by_depth_range(values: np.ndarray, depth: np.ndarray, reduce=np.mean) -> list[float | None]:
    """reduce(values) of the pixels in each DEPTH_BINS range of true depth (M,), None where a range
    has no pixel."""
    which = np.digitize(depth, DEPTH_BINS) - 1
    return [float(reduce(values[which == b])) if (which == b).any() else None for b in range(len(DEPTH_BINS) - 1)]


def overlap_scores(model, manifests: list[Path]) -> dict:
    """Median pred/GT and the pixels' mean abs rel, inside and outside the cameras' overlap
    regions (where the pseudo depths and the spatial loss are, and where neither reaches), and the
    pixels' mean abs rel by range of true depth (DEPTH_BINS; None: no pixel in the range)."""
    ratio, depth, inside = pixel_ratios(model, manifests)
    err = np.abs(ratio - 1)
    return {"scale_overlap": float(np.median(ratio[inside])), "scale_outside": float(np.median(ratio[~inside])),
            "abs_rel_overlap": float(err[inside].mean()), "abs_rel_outside": float(err[~inside].mean()),
            "abs_rel_by_depth": by_depth_range(err, depth)}


@torch.no_grad()
def held_out_motion(model, manifests: list[Path]) -> tuple[float, float]:
    """Median predicted / true travel and median cosine between the predicted and the true
    translation (the direction: a travel of the right length can point anywhere)."""
    cfg = model.cfg
    data = SurroundDataset(manifests, cfg=DataConfig(height=cfg.height, width=cfg.width))
    ratios, cosines = [], []
    for i in range(len(data)):
        b = {k: v[None] for k, v in data[i].items()}
        poses = model.temporal_poses(b["images"], b["prev"], b["next"], b["rig_from_cam"])
        pred = torch.stack([poses["prev"], poses["next"]], 1)
        true = torch.stack([b["prev_from_cam"], b["next_from_cam"]], 1)
        ratios.append(float(translation_ratio(pred, b["travel"])))
        cosines.append(torch.nn.functional.cosine_similarity(pred[..., :3, 3], true[..., :3, 3], dim=-1).flatten())
    return float(np.median(ratios)), float(torch.cat(cosines).median())


def score(checkpoint: Path, held: list[Path], train: list[Path]) -> dict:
    """The columns of a row: on the held-out frames, and abs rel on the training frames (the
    gap between the two is what the training streets do not teach about unseen ones)."""
    model = model_from_checkpoint(checkpoint)
    report = evaluate(model, held, max_depth=80)
    return {"abs_rel": report["mean"]["abs_rel"], "a1": report["mean"]["a1"], "scale": report["scale_ratio_median"],
            **overlap_scores(model, held), "train_abs_rel": evaluate(model, train, max_depth=80)["mean"]["abs_rel"],
            "consistency": report["consistency"]["mean"].get("abs_rel"),
            **dict(zip(("translation_ratio", "translation_cosine"), held_out_motion(model, held)))}


def _label(row: dict) -> str:
    """A row's name in the tables, with the tag of its pseudo-depth copy."""
    return row["row"] + (f" [{row['pseudo']}]" if row.get("pseudo") else "")


def print_table(rows: list[dict]) -> None:
    """One line per row name: the mean over its seeds, and the seed-to-seed spread of abs rel."""
    label = {id(r): _label(r) for r in rows}
    width = max([32] + [len(n) for n in label.values()])
    print(f"\n{'row':<{width}} | {'seeds':>5} | {'abs rel':>15} | {'ovl':>5} | {'out':>5} | {'train':>5} | {'d<1.25':>6} | "
          f"{'scale':>15} | {'in ovl':>6} | {'outside':>7} | {'consist':>7} | {'transl':>6} | {'t cos':>6}")
    for name in dict.fromkeys(label.values()):
        sel = [r for r in rows if label[id(r)] == name]
        # None: no pixel in range; absent: a column added after that row's run
        with warnings.catch_warnings():  # a column no seed has: NaN, quietly
            warnings.simplefilter("ignore", RuntimeWarning)
            m = {k: np.nanmean([np.nan if r.get(k) is None else r[k] for r in sel])
                 for k in ("abs_rel", "abs_rel_overlap", "abs_rel_outside", "train_abs_rel", "a1", "scale",
                           "scale_overlap", "scale_outside", "consistency", "translation_ratio", "translation_cosine")}
        sd = {k: np.std([r[k] for r in sel]) if len(sel) > 1 else np.nan for k in ("abs_rel", "scale")}
        print(f"{name:<{width}} | {len(sel):5d} | {m['abs_rel']:.3f} +- {sd['abs_rel']:.3f} | {m['abs_rel_overlap']:5.3f} | "
              f"{m['abs_rel_outside']:5.3f} | {m['train_abs_rel']:5.3f} | {m['a1']:6.3f} | "
              f"{m['scale']:.3f} +- {sd['scale']:.3f} | "
              f"{m['scale_overlap']:6.3f} | {m['scale_outside']:7.3f} | {m['consistency']:7.3f} | "
              f"{m['translation_ratio']:6.3f} | {m['translation_cosine']:6.3f}")


def comparator(name: str) -> str:
    """The fair comparator of a row: continued pretraining of the same departure ("track: ...")."""
    prefix = name.split(": ", 1)[0] + ": " if ": " in name else ""
    return prefix + ("continued" if prefix else "continued pretraining")


def paired_gains(rows: list[dict], value=lambda r: r["abs_rel"]) -> list[dict]:
    """Every row against its comparator, paired by seed (both start from the same pretraining, so
    the seed-to-seed spread they share cancels): per row with 2+ seeds in common, the mean and sd
    of comparator abs rel - row abs rel (> 0: the row is better), the seeds it wins, the paired t
    with its two-sided p, and the mean gain over the seed-to-seed spread (the issue's target: > 1). The spread is the
    larger of the two rows' sds: an sd of 3 seeds is itself noisy, and one row's can be near 0 by
    chance (continued pretraining, 12 more epochs, seeds 3-5: 0.0009 where the finetuning's is 0.012).
    `value` picks another error of a row (None: the row lacks it, and its seed is left out)."""
    by = {(r.get("pseudo"), r["row"], r["seed"]): v for r in rows if (v := value(r)) is not None}
    out = []
    for pseudo, name in dict.fromkeys((p, n) for p, n, _ in by):
        ref = comparator(name)
        seeds = sorted(s for p, n, s in by if (p, n) == (pseudo, name) and (pseudo, ref, s) in by)
        if name == ref or len(seeds) < 2:
            continue
        theirs, ours = (np.array([by[pseudo, n, s] for s in seeds]) for n in (ref, name))
        gain, spread = theirs - ours, max(theirs.std(), ours.std())
        test = scipy.stats.ttest_rel(theirs, ours)
        out.append({"row": name, "pseudo": pseudo, "against": ref, "seeds": seeds, "gain": float(gain.mean()),
                    "gain_sd": float(gain.std(ddof=1)), "wins": int((gain > 0).sum()),
                    "t": float(test.statistic), "p": float(test.pvalue),
                    "gain_over_spread": float(gain.mean() / spread) if spread > 0 else float("nan")})
    return out


def print_paired(rows: list[dict]) -> None:
    """The table of paired_gains, one line per row it compares."""
    gains = paired_gains(rows)
    if not gains:
        return
    label = [_label(g) for g in gains]
    width = max([32] + [len(n) for n in label])
    print("\npaired by seed against continued pretraining (gain = its abs rel - the row's; > 0: the row is better)")
    print(f"{'row':<{width}} | {'seeds':>5} | {'gain':>15} | {'wins':>5} | {'t':>6} | {'p':>5} | {'gain/spread':>11}")
    for name, g in zip(label, gains):
        print(f"{name:<{width}} | {len(g['seeds']):5d} | {g['gain']:+.3f} +- {g['gain_sd']:.3f} | "
              f"{g['wins']:>2d}/{len(g['seeds']):<2d} | {g['t']:6.2f} | {g['p']:5.2f} | {g['gain_over_spread']:11.2f}")
    print_where(rows, width)


def _where(key: str, b: int | None = None):
    """A row's error `key` (its DEPTH_BINS range b), None where the row lacks it (an older run)."""
    def value(r: dict):
        v = r.get(key)
        return v if b is None or v is None else v[b]
    return value


def print_where(rows: list[dict], width: int) -> None:
    """Where on the held-out pixels the paired gains come from: inside / outside the overlaps and
    by range of true depth (mean gain over the seeds, and the seeds it wins)."""
    columns = {"ovl": _where("abs_rel_overlap"), "outside": _where("abs_rel_outside"),
               **{f"{a}-{b} m": _where("abs_rel_by_depth", i) for i, (a, b) in enumerate(zip(DEPTH_BINS, DEPTH_BINS[1:]))}}
    gains = {c: {(g["pseudo"], g["row"]): g for g in paired_gains(rows, value)} for c, value in columns.items()}
    keys = list(dict.fromkeys(k for by in gains.values() for k in by))
    if not keys:
        return
    print("\nwhere the gain is (mean gain in the pixels' abs rel, wins / seeds)")
    print(f"{'row':<{width}} | " + " | ".join(f"{c:>13}" for c in columns))
    for key in keys:
        cells = [f"{g['gain']:+.3f} {g['wins']:>2d}/{len(g['seeds']):<2d}" if (g := gains[c].get(key)) else "-"
                 for c in columns]
        print(f"{_label({'row': key[1], 'pseudo': key[0]}):<{width}} | " + " | ".join(f"{c:>13}" for c in cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pre-epochs", type=int, default=10)
    ap.add_argument("--ft-epochs", type=int, default=10)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2],
                    help="training seeds of the main rows (the single-seed rows run with the first)")
    ap.add_argument("--frames", type=int, default=10, help="frames of each training street")
    ap.add_argument("--train-streets", type=int, nargs="+", default=list(TRAIN_STREETS), metavar="SEED",
                    help="the synthetic streets (world seeds) to train on")
    ap.add_argument("--held-out", type=int, nargs="+", default=list(HELD_OUT_STREETS), metavar="SEED",
                    help="the streets every row is scored on (4 frames each; not among --train-streets)")
    ap.add_argument("--size", default="160x96")
    ap.add_argument("--encoder-weights", default=None, help="torchvision ResNet-34 file (the recipe's init)")
    ap.add_argument("--encoder-depth", type=int, default=34)
    ap.add_argument("--cvt-depth", type=int, default=1, help="transformer blocks per level (the paper: 8)")
    ap.add_argument("--out", type=Path, default=None, help="JSON of the rows, written as they finish")
    ap.add_argument("--work", type=Path, default=None,
                    help="keep the streets, pseudo depths and training runs in this folder (default: a temporary "
                         "one): a later run with it renders nothing again and resumes or reuses every training run "
                         "of the same config (a row of the same name with another config is refused)")
    ap.add_argument("--velocity-weight", type=float, default=0.0,
                    help="> 0: also the three main rows with the velocity departure at this weight")
    ap.add_argument("--track-weight", type=float, default=0.0,
                    help="> 0: also the three main rows with the track departure (pose supervised by the pseudo "
                         "tracks) at this weight")
    ap.add_argument("--init-depth-from-pseudo", action="store_true",
                    help="every row trained from scratch starts at the median pseudo depth (the metric preset's "
                         "start), not at the recipe's disparity 0.5")
    ap.add_argument("--pseudo-noise", type=float, default=0.0, metavar="SIGMA",
                    help="train on pseudo depths with this log-normal matching noise per point (0.024 gives "
                         "DDAD's median abs rel of 0.016)")
    ap.add_argument("--pseudo-bias", type=float, default=0.0, metavar="DEG",
                    help="train on pseudo depths biased per camera as by an uncorrected rotation error of this "
                         "standard deviation (degrees) of each camera")
    ap.add_argument("--pseudo-bias-per", choices=("street", "rig"), default="street",
                    help="draw the --pseudo-bias camera errors anew for every street (they average out over "
                         "streets) or once for the rig (one miscalibrated car: systematic; rows tagged '_rig')")
    ap.add_argument("--pseudo-keep", type=float, default=1.0, metavar="SHARE",
                    help="< 1: train on a sparser copy of the pseudo depths that keeps this share of the tracks (with "
                         "--pseudo-noise / --pseudo-bias, of the same degraded points; rows tagged '_keepSHARE'). "
                         "0.15 gives the paper's density on DDAD scene_02: about 110 points an image against 740")
    ap.add_argument("--warmup-steps", type=int, default=0,
                    help="> 0: every '+ finetune' row also runs with this learning-rate warm-up")
    ap.add_argument("--valid-norm", action="store_true",
                    help="every '+ finetune' row also runs with --spatial-norm valid")
    ap.add_argument("--finetune-pseudo-weight", type=float, default=0.0,
                    help="> 0: every '+ finetune' row also runs keeping the pseudo-depth term at this weight (with "
                         "the warm-up of --warmup-steps, if given)")
    ap.add_argument("--pseudo-term-sigma", action="store_true",
                    help="with --finetune-pseudo-weight: the kept term weights each point by 1 / its sigma (the "
                         "triangulation's depth uncertainty), so that it holds the near points, where the "
                         "triangulation is sharpest, and leaves the far ones to the photometric losses; "
                         "rows '... + pseudo term 1/sigma'")
    ap.add_argument("--pseudo-term-shape", action="store_true",
                    help="with --finetune-pseudo-weight: the kept term compares only the shape (log depth up to "
                         "each image's scale), so that it holds the structure and leaves the scale to the "
                         "photometric losses; rows '... + pseudo term shape'")
    ap.add_argument("--twins-only", action="store_true",
                    help="of the main rows, only the pretraining and the '+ finetune' twins (warm-up, valid norm, "
                         "pseudo term): the others are deterministic at a thread count, so an earlier run's rows stand")
    ap.add_argument("--skip-plain-finetune", action="store_true",
                    help="of the '+ finetune' rows, only the twins asked for (warm-up, valid norm, pseudo term): "
                         "the pretraining, the twins and continued pretraining")
    ap.add_argument("--departures-only", action="store_true", help="skip the recipe's own rows")
    ap.add_argument("--main-only", action="store_true", help="skip the single-seed rows (scratch, temporal-only, "
                    "GT-pose)")
    ap.add_argument("--single-seed-only", action="store_true",
                    help="only the pretraining and the single-seed rows (scratch, temporal-only, GT-pose), with the "
                         "first seed")
    ap.add_argument("--table", type=Path, nargs="+", default=None, metavar="JSON",
                    help="train nothing: print the table of the rows in these --out files (runs of other seeds "
                         "merged; a row and seed found twice is taken once)")
    args = ap.parse_args()
    if not 0 < args.pseudo_keep <= 1:
        ap.error(f"--pseudo-keep {args.pseudo_keep:g}: a share of the points, in (0, 1]")
    if (args.pseudo_term_sigma or args.pseudo_term_shape) and not args.finetune_pseudo_weight > 0:
        ap.error("--pseudo-term-sigma and --pseudo-term-shape change the term of --finetune-pseudo-weight: give that too")
    if set(args.train_streets) & set(args.held_out):
        ap.error(f"--held-out {sorted(set(args.train_streets) & set(args.held_out))} is also a training street")
    if args.table:
        rows = {(r.get("pseudo"), r["row"], r["seed"]): r for f in args.table for r in json.loads(f.read_text())["rows"]}
        print_table(list(rows.values()))
        print_paired(list(rows.values()))
        return
    w, h = (int(v) for v in args.size.split("x"))
    model = ModelConfig(height=h, width=w, cvt_depth=args.cvt_depth, encoder_depth=args.encoder_depth,
                        pose_encoder_depth=args.encoder_depth)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}; training streets "
          f"{args.train_streets} x {args.frames} frames, held-out streets {args.held_out}; {w}x{h}, ResNet-{args.encoder_depth} "
          f"({'ImageNet' if args.encoder_weights else 'random init'}), CVT depth {args.cvt_depth}; "
          f"P = {args.pre_epochs}, F = {args.ft_epochs} epochs")
    rows: list[dict] = []
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as scratch:
        tmp = args.work or Path(scratch)
        train, pseudo, held = scenes(tmp, args.frames, args.train_streets, args.held_out)
        runs, tag, error = tmp / "runs", None, None
        if args.pseudo_noise > 0 or args.pseudo_bias > 0 or args.pseudo_keep < 1:
            tag = f"noise{args.pseudo_noise:g}_bias{args.pseudo_bias:g}"
            tag += "_rig" if args.pseudo_bias_per == "rig" and args.pseudo_bias > 0 else ""
            tag += f"_keep{args.pseudo_keep:g}" if args.pseudo_keep < 1 else ""
            pseudo, error = degraded_pseudo(pseudo, train, tmp / f"pseudo_{tag}", noise=args.pseudo_noise,
                                            bias_deg=args.pseudo_bias, bias_per=args.pseudo_bias_per,
                                            keep=args.pseudo_keep)
            runs = tmp / f"runs_{tag}"  # the same row names, other training data
            print(f"pseudo depths {tag}: {error['points']:.1%} of the points, median abs rel "
                  f"{error['median_abs_rel']:.4f}, p95 {error['p95_abs_rel']:.4f} against the clean ones", flush=True)
        steps_per_epoch = len(train) * (args.frames - 2)
        base = TrainConfig(model=model, encoder_weights=args.encoder_weights, save_every=10 ** 6,
                           init_depth_from_pseudo=args.init_depth_from_pseudo)

        def run(name: str, seed: int, stage: str, epochs: int, init: Path | None = None, **extra) -> Path:
            cfg = dataclasses.replace(base, stage=stage, epochs=epochs, seed=seed,
                                      lr_step=max(1, round(0.75 * epochs)), **extra)
            t0 = time.perf_counter()
            folder = runs / f"{name}_{seed}"
            history = Trainer(cfg, train, pseudo_dir=pseudo, run=folder, init=init).train(progress=False)
            reused = not history  # a run of --work that had finished: nothing was trained
            history = history or json.loads((folder / "history.json").read_text())
            last = folder / "checkpoints" / "last.pt"
            row = {"row": name, "seed": seed, "pseudo": tag, "steps": epochs * steps_per_epoch,
                   "seconds": round(time.perf_counter() - t0, 1), "reused": reused, **score(last, held, train),
                   "train_scale_pseudo": history[-1].get("scale_pseudo"),
                   "train_translation_ratio": history[-1].get("translation_ratio")}
            rows.append(row)
            print(f"  {name:<32} seed {seed}: abs rel {row['abs_rel']:.3f}, scale {row['scale']:.3f}, "
                  f"translation {row['translation_ratio']:.3f} ({row['seconds']:.0f} s)", flush=True)
            if args.out:
                args.out.write_text(json.dumps({"args": vars(args), "pseudo_error": error, "rows": rows}, indent=1, default=str))
            return last

        P, F = args.pre_epochs, args.ft_epochs
        for seed in args.seeds[:1] if args.single_seed_only else args.seeds:
            def main_rows(prefix: str, names: tuple[str, str, str], extra: dict) -> Path:
                pre = run(prefix + names[0], seed, "pretrain", P, **extra)
                if not (args.twins_only or args.skip_plain_finetune):
                    run(prefix + names[1], seed, "finetune", F, init=pre, **extra)
                if args.finetune_pseudo_weight > 0:  # with --warmup-steps, warmed up too: the preset plus the term
                    warm = {"warmup_steps": args.warmup_steps} if args.warmup_steps > 0 else {}
                    term = {"finetune_pseudo_shape": args.pseudo_term_shape, "sigma_weighting": args.pseudo_term_sigma}
                    run(prefix + names[1] + (" + warm-up" if warm else "") + " + pseudo term"
                        + " shape" * args.pseudo_term_shape + " 1/sigma" * args.pseudo_term_sigma, seed, "finetune", F,
                        init=pre, finetune_pseudo_weight=args.finetune_pseudo_weight, **warm, **term, **extra)
                if args.warmup_steps > 0:
                    run(prefix + names[1] + " + warm-up", seed, "finetune", F, init=pre,
                        warmup_steps=args.warmup_steps, **extra)
                if args.valid_norm:
                    run(prefix + names[1] + " + valid norm", seed, "finetune", F, init=pre, spatial_norm="valid",
                        **extra)
                if not args.twins_only:
                    run(prefix + names[2], seed, "pretrain", F, init=pre, **extra)
                return pre

            def single_rows(prefix: str, pre: Path, extra: dict) -> None:
                run(prefix + "finetune from scratch", seed, "finetune", P + F, **extra)
                run(prefix + "temporal-only finetune", seed, "finetune", F, init=pre, spatial_weight=0.0, **extra)
                run(prefix + "GT-pose finetune", seed, "finetune", F, init=pre, gt_poses=True, **extra)

            single = seed == args.seeds[0] and not args.main_only
            variants = [] if args.departures_only else [("", {})]  # (row prefix, TrainConfig fields)
            if args.velocity_weight > 0:
                variants.append(("velocity: ", {"velocity_weight": args.velocity_weight}))
            if args.track_weight > 0:
                variants.append(("track: ", {"track_weight": args.track_weight}))
            for prefix, extra in variants:
                if args.single_seed_only:
                    pre = run(prefix + "pretrain", seed, "pretrain", P, **extra)
                else:
                    names = (("pretrain", "pretrain + finetune", "continued pretraining") if not prefix else
                             ("pretrain", "+ finetune", "continued"))
                    pre = main_rows(prefix, names, extra)
                if single:
                    single_rows(prefix, pre, extra)
    print_table(rows)
    print_paired(rows)
    print(f"total {time.perf_counter() - t_start:.0f} s; epochs of {steps_per_epoch} steps (batch 1)")


if __name__ == "__main__":
    main()
