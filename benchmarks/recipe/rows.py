"""The rows bench_training_recipe.py can train, as data: each a named set of TrainConfig fields,
the stage it trains, for how long and from which other row's checkpoint.

The recipe's rows (the paper's Table 4 and its fair comparator), twins of its finetuning with one
change each, and each departure's copy of all of them ("track: + finetune"). Pick them with
`--rows NAME_OR_GLOB ...`; a row's `init` row is trained first when it is not asked for."""

from __future__ import annotations

import dataclasses
import fnmatch
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from depth_train.config import TrainConfig
from sfm_pseudo.options import apply_assignments


@dataclass(frozen=True)
class Row:
    """One training run of the table.

    Args:
        stage: "pretrain" (pseudo depths) or "finetune" (photometric losses).
        epochs: "P" (--pre-epochs), "F" (--ft-epochs) or "P+F" (both: as long as the pretraining
            and the finetuning together).
        init: the row whose last checkpoint this one starts from; None: from scratch.
        overrides: TrainConfig fields of this row (nested as `options.assignments` gives them).
        first_seed_only: an oracle or an ablation, trained with the first seed only.
    """

    stage: str
    epochs: str
    init: str | None = None
    overrides: Mapping[str, Any] = field(default_factory=dict)
    first_seed_only: bool = False

    def n_epochs(self, *, pre: int, ft: int) -> int:
        return {"P": pre, "F": ft, "P+F": pre + ft}[self.epochs]


def _twin(**fields) -> Row:
    """The recipe's finetuning from the pretraining, with fields changed."""
    return Row("finetune", "F", init="pretrain", overrides=fields)


RECIPE: dict[str, Row] = {
    "pretrain": Row("pretrain", "P"),
    "pretrain + finetune": _twin(),
    # the fair comparator of a finetuning: as many more steps of pretraining
    "continued pretraining": Row("pretrain", "F", init="pretrain"),
    "finetune from scratch": Row("finetune", "P+F", first_seed_only=True),
    "temporal-only finetune": Row("finetune", "F", "pretrain", {"spatial_weight": 0.0}, True),
    "GT-pose finetune": Row("finetune", "F", "pretrain", {"gt_poses": True}, True),  # an oracle
    "pretrain + finetune + warm-up": _twin(warmup_steps=12),
    "pretrain + finetune + valid norm": _twin(spatial_norm="valid"),
    "pretrain + finetune + pseudo term": _twin(finetune_pseudo_weight=0.1),
    "pretrain + finetune + warm-up + pseudo term": _twin(
        warmup_steps=12, finetune_pseudo_weight=0.1
    ),
    "pretrain + finetune + pseudo term shape": _twin(
        finetune_pseudo_weight=0.5, finetune_pseudo_shape=True
    ),
    "pretrain + finetune + pseudo term 1/sigma": _twin(
        finetune_pseudo_weight=0.1, sigma_weighting=True
    ),
}

# Departures from the recipe in both stages: each gets a copy of the recipe's rows (the metric
# preset of its three main rows: its own fields would clash with the twins').
DEPARTURES: dict[str, dict[str, Any]] = {
    # PackNet-SfM's supervision of the predicted travel by the world poses
    "velocity": {"velocity_weight": 0.1},
    # the predicted motion supervised by the pseudo points' temporal tracks
    "track": {"track_weight": 10.0},
    # each pseudo point weighted by its inlier_prob (sfm_pseudo.inlier)
    "inlier": {"inlier_weighting": True},
    # depth_train.config.PRESETS["metric"]: the fields in which it departs from the recipe
    "metric": {
        "track_weight": 10.0,
        "warmup_steps": 100,
        "init_depth_from_pseudo": True,
        "finetune_pseudo_weight": 0.5,
        "finetune_pseudo_shape": True,
    },
}

DEFAULT_ROWS = ("pretrain", "pretrain + finetune", "continued pretraining")
_MAIN_ONLY = {"metric", "inlier"}


def _short(name: str) -> str:
    """A recipe row's name under a departure's prefix."""
    return name.replace("pretrain + finetune", "+ finetune").replace(
        "continued pretraining", "continued"
    )


def _departure(prefix: str, fields: Mapping[str, Any]) -> dict[str, Row]:
    return {
        f"{prefix}: {_short(name)}": dataclasses.replace(
            row,
            init=row.init and f"{prefix}: {_short(row.init)}",
            overrides={**fields, **row.overrides},
        )
        for name, row in RECIPE.items()
        if prefix not in _MAIN_ONLY or name in DEFAULT_ROWS
    }


ROWS: dict[str, Row] = {
    **RECIPE,
    **{
        name: row
        for prefix, fields in DEPARTURES.items()
        for name, row in _departure(prefix, fields).items()
    },
}


def select(patterns: Iterable[str]) -> list[str]:
    """The rows named by the patterns (exact names or fnmatch globs: "track: *"), with the rows
    they start from, in the order of ROWS (a row after its init). ValueError naming a pattern
    that matches no row."""
    chosen: set[str] = set()
    for pattern in patterns:
        hits = [n for n in ROWS if n == pattern or fnmatch.fnmatchcase(n, pattern)]
        if not hits:
            raise ValueError(f"--rows {pattern!r}: matches no row (see --list-rows)")
        chosen.update(hits)
    for name in list(chosen):
        while (name := ROWS[name].init) is not None:
            chosen.add(name)
    return [n for n in ROWS if n in chosen]


def row_config(row: Row, base: TrainConfig, *, pre: int, ft: int, seed: int) -> TrainConfig:
    """The TrainConfig of a row: the base (the recipe, with the run's --set fields), its stage,
    epochs, seed and the learning-rate step at 3/4 of its epochs, then its overrides."""
    epochs = row.n_epochs(pre=pre, ft=ft)
    cfg = dataclasses.replace(
        base, stage=row.stage, epochs=epochs, seed=seed, lr_step=max(1, round(0.75 * epochs))
    )
    return apply_assignments(cfg, row.overrides)


def describe() -> str:
    """One line per row: its name, stage, epochs, start and fields (--list-rows)."""
    width = max(map(len, ROWS))
    return "\n".join(
        f"{name:<{width}}  {row.stage:<8} {row.epochs:<3} from {row.init or 'scratch'}"
        + "".join(f", {k}={v}" for k, v in row.overrides.items())
        + (", first seed only" if row.first_seed_only else "")
        for name, row in ROWS.items()
    )
