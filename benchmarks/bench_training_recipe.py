"""Does the training recipe keep and improve the SfM-learned metric scale? (the paper's Table 4)

Synthetic training streets (--train-streets, six cameras, --frames frames each, rendered at
640x384) and held-out streets of other seeds (--held-out, 4 frames each); each row trained at
--size and scored on the held-out frames. The rows are data (recipe/rows.py, listed by
--list-rows): the recipe's own (pretrain; pretrain + finetune; continued pretraining, the fair
comparator with as many steps), single-seed ablations and oracles (finetune from scratch,
temporal-only, GT-pose), twins of the finetuning with one change each (warm-up, valid norm, a
kept pseudo-depth term), and each departure's copy of them all ("track: + finetune",
"velocity: ...", "metric: ...", the metric preset). --rows picks them by name or glob; a row
trains the row it starts from first. --set FIELD=VALUE changes the base TrainConfig of every row
(e.g. model.cvt_depth=8).

--pseudo-noise SIGMA, --pseudo-bias DEG, --pseudo-keep SHARE and --pseudo-gross SHARE (gross
errors, as of look-alikes) train every row on a copy of the pseudo depths with a real rig's errors
(recipe/degrade.py; rows tagged "[noiseSIGMA_biasDEG]"):
the synthetic ones are nearly exact (median abs rel 0.0007), DDAD's are not.

Seeds can run apart (each with its own --out) and be merged: --table A.json B.json prints the
tables of their rows (recipe/report.py): the mean and seed-to-seed spread of every row; every
row's gain over continued pretraining paired by seed, with the seeds it wins, the paired t and p
and the gain over the seed-to-seed spread; and where that gain is (inside / outside the camera
overlaps, by range of true depth). --markdown FILE writes them, stamped, to
benchmarks/results/.

    .venv/bin/python benchmarks/bench_training_recipe.py --rows "pretrain*" "track: *" \
        --seeds 0 1 2 --work WORK --out WORK/seed012.json \
        --markdown benchmarks/results/training_recipe.md

Rows are written to --out as they finish, so a run that is stopped keeps what it has; with --work
DIR the streets, their pseudo depths and the training runs stay in DIR, and a later run renders
nothing again and reuses every finished run of the same config.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from common import write_markdown
from depth_train.config import ModelConfig, TrainConfig
from depth_train.train import Trainer
from recipe import degrade, report, rows
from scenes import training_scenes
from sfm_pseudo.errors import InputError
from sfm_pseudo.options import apply_assignments, assignments

# Four streets: at the same number of steps, two streets of 8 frames generalise to a third at
# held-out scale 1.10-1.25 (pretraining, track loss, seed 0), four of 5 frames at 1.04-1.12.
TRAIN_STREETS, HELD_OUT_STREETS = (11, 12, 14, 15), (13, 16)


def degradation_tag(args) -> str | None:
    """The tag of the pseudo-depth copy the rows train on (None: the clean pseudo depths)."""
    if not (
        args.pseudo_noise > 0 or args.pseudo_bias > 0 or args.pseudo_keep < 1 or args.pseudo_gross
    ):
        return None
    tag = f"noise{args.pseudo_noise:g}_bias{args.pseudo_bias:g}"
    tag += "_rig" if args.pseudo_bias_per == "rig" and args.pseudo_bias > 0 else ""
    tag += f"_keep{args.pseudo_keep:g}" if args.pseudo_keep < 1 else ""
    return tag + (f"_gross{args.pseudo_gross:g}" if args.pseudo_gross > 0 else "")


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--rows",
        nargs="+",
        default=list(rows.DEFAULT_ROWS),
        metavar="NAME",
        help="rows to train: names or globs (see --list-rows)",
    )
    ap.add_argument("--list-rows", action="store_true", help="print the rows and exit")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--pre-epochs", type=int, default=10, help="P: epochs of pretraining")
    ap.add_argument("--ft-epochs", type=int, default=10, help="F: epochs of finetuning")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a TrainConfig field of every row (repeatable)",
    )
    ap.add_argument("--frames", type=int, default=10, help="frames of each training street")
    ap.add_argument(
        "--train-streets", type=int, nargs="+", default=list(TRAIN_STREETS), metavar="SEED"
    )
    ap.add_argument(
        "--held-out",
        type=int,
        nargs="+",
        default=list(HELD_OUT_STREETS),
        metavar="SEED",
        help="streets every row is scored on",
    )
    ap.add_argument("--size", default="160x96", help="training size WxH")
    ap.add_argument("--encoder-weights", default=None, help="torchvision ResNet file")
    ap.add_argument(
        "--pseudo-noise",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="log-normal matching noise per point",
    )
    ap.add_argument(
        "--pseudo-bias",
        type=float,
        default=0.0,
        metavar="DEG",
        help="per-camera rotation error (sd, degrees)",
    )
    ap.add_argument("--pseudo-bias-per", choices=("street", "rig"), default="street")
    ap.add_argument(
        "--pseudo-keep", type=float, default=1.0, metavar="SHARE", help="share of the tracks kept"
    )
    ap.add_argument(
        "--pseudo-gross",
        type=float,
        default=0.0,
        metavar="SHARE",
        help="share of the points with a gross error (x1.25-2 or its inverse)",
    )
    ap.add_argument("--work", type=Path, default=None, help="folder kept between runs")
    ap.add_argument("--out", type=Path, default=None, help="JSON of the rows")
    ap.add_argument("--markdown", type=Path, default=None, help="write the tables here")
    ap.add_argument(
        "--table",
        type=Path,
        nargs="+",
        default=None,
        metavar="JSON",
        help="train nothing: the tables of these --out files, merged",
    )
    args = ap.parse_args(argv)
    if not 0 < args.pseudo_keep <= 1:
        ap.error(f"--pseudo-keep {args.pseudo_keep:g}: a share of the points, in (0, 1]")
    if set(args.train_streets) & set(args.held_out):
        ap.error(
            f"--held-out {sorted(set(args.train_streets) & set(args.held_out))} is also a "
            "training street"
        )
    try:
        args.row_names = rows.select(args.rows)
        args.base = base_config(args)
    except (ValueError, InputError) as e:
        ap.error(str(e))
    return args


def base_config(args) -> TrainConfig:
    """The recipe at --size, with --encoder-weights and the --set fields."""
    w, h = (int(v) for v in args.size.split("x"))
    base = TrainConfig(
        model=ModelConfig(height=h, width=w, cvt_depth=1),
        encoder_weights=args.encoder_weights,
        save_every=10**6,
    )
    base = apply_assignments(base, assignments(args.set))
    for name in args.row_names:  # every row's fields are checked before anything trains
        rows.row_config(rows.ROWS[name], base, pre=1, ft=1, seed=0)
    return base


def train_rows(args, work: Path) -> list[dict]:
    """Train and score the chosen rows for every seed; rows go to --out as they finish."""
    from recipe.score import score  # torch models: only when training

    train, pseudo, held = training_scenes(work, args.frames, args.train_streets, args.held_out)
    tag, error, runs = degradation_tag(args), None, work / "runs"
    if tag:
        pseudo, error = degrade.degraded_pseudo(
            pseudo,
            train,
            work / f"pseudo_{tag}",
            noise=args.pseudo_noise,
            bias_deg=args.pseudo_bias,
            bias_per=args.pseudo_bias_per,
            keep=args.pseudo_keep,
            gross=args.pseudo_gross,
        )
        runs = work / f"runs_{tag}"  # the same row names, other training data
        print(
            f"pseudo depths {tag}: {error['points']:.1%} of the points, median abs rel "
            f"{error['median_abs_rel']:.4f}, p95 {error['p95_abs_rel']:.4f} against the clean "
            "ones",
            flush=True,
        )
    steps_per_epoch = len(train) * (args.frames - 2)
    done: list[dict] = []
    for seed in args.seeds:
        for name in args.row_names:
            row = rows.ROWS[name]
            if row.first_seed_only and seed != args.seeds[0]:
                continue
            cfg = rows.row_config(row, args.base, pre=args.pre_epochs, ft=args.ft_epochs, seed=seed)
            folder = runs / f"{name.replace('/', '_')}_{seed}"
            init = (
                runs / f"{row.init.replace('/', '_')}_{seed}" / "checkpoints" / "last.pt"
                if row.init
                else None
            )
            t0 = time.perf_counter()
            history = Trainer(cfg, train, pseudo_dir=pseudo, run=folder, init=init).train(
                progress=False
            )
            reused = not history  # a run of --work that had finished: nothing was trained
            history = history or json.loads((folder / "history.json").read_text())
            result = {
                "row": name,
                "seed": seed,
                "pseudo": tag,
                "steps": cfg.epochs * steps_per_epoch,
                "seconds": round(time.perf_counter() - t0, 1),
                "reused": reused,
                **score(folder / "checkpoints" / "last.pt", held, train),
                "train_scale_pseudo": history[-1].get("scale_pseudo"),
                "train_translation_ratio": history[-1].get("translation_ratio"),
            }
            done.append(result)
            print(
                f"  {name:<40} seed {seed}: abs rel {result['abs_rel']:.3f}, scale "
                f"{result['scale']:.3f} ({result['seconds']:.0f} s)",
                flush=True,
            )
            if args.out:
                keep = {k: v for k, v in vars(args).items() if k != "base"}
                args.out.write_text(
                    json.dumps(
                        {"args": keep, "pseudo_error": error, "rows": done}, indent=1, default=str
                    )
                )
    return done


def merged(files: list[Path]) -> list[dict]:
    """The rows of several --out files, a row and seed found twice taken once."""
    found = {
        (r.get("pseudo"), r["row"], r["seed"]): r
        for f in files
        for r in json.loads(f.read_text())["rows"]
    }
    return list(found.values())


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.list_rows:
        print(rows.describe())
        return
    if args.table:
        done = merged(args.table)
    else:
        print(
            f"machine: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}; "
            f"training streets {args.train_streets} x {args.frames} frames, held-out streets "
            f"{args.held_out}; {args.size}; P = {args.pre_epochs}, F = {args.ft_epochs} epochs; "
            f"rows: {', '.join(args.row_names)}"
        )
        t_start = time.perf_counter()
        with tempfile.TemporaryDirectory() as scratch:
            done = train_rows(args, args.work or Path(scratch))
        print(f"total {time.perf_counter() - t_start:.0f} s")
    text = report.report(done)
    print("\n" + text)
    if args.markdown:
        print(
            f"wrote {write_markdown(args.markdown, 'Training recipe on synthetic streets', text)}"
        )


if __name__ == "__main__":
    main()
