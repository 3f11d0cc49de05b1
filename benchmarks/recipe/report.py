"""The tables of bench_training_recipe.py: one line per row (the mean over its seeds and the
seed-to-seed spread), every row's gain over its fair comparator paired by seed, and where on
the held-out pixels that gain is. Each table is markdown text; rows are the dicts the script
writes to its JSON."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence

import numpy as np
import scipy.stats

DEPTH_BINS = (0, 5, 10, 20, 40, 80)  # m: ranges of true depth

# (column title, row key, format) of the table of rows
COLUMNS = (
    ("abs rel", "abs_rel", ".3f"),
    ("ovl", "abs_rel_overlap", ".3f"),
    ("out", "abs_rel_outside", ".3f"),
    ("train", "train_abs_rel", ".3f"),
    ("d<1.25", "a1", ".3f"),
    ("scale", "scale", ".3f"),
    ("in ovl", "scale_overlap", ".3f"),
    ("outside", "scale_outside", ".3f"),
    ("consist", "consistency", ".3f"),
    ("transl", "translation_ratio", ".3f"),
    ("t cos", "translation_cosine", ".3f"),
)


def by_depth_range(values: np.ndarray, depth: np.ndarray, reduce=np.mean) -> list[float | None]:
    """reduce(values) of the pixels (M,) in each DEPTH_BINS range of their true depth (M,) m,
    None where a range has no pixel."""
    which = np.digitize(depth, DEPTH_BINS) - 1
    return [
        float(reduce(values[which == b])) if (which == b).any() else None
        for b in range(len(DEPTH_BINS) - 1)
    ]


def label(row: dict) -> str:
    """A row's name in the tables, with the tag of its pseudo-depth copy."""
    return row["row"] + (f" [{row['pseudo']}]" if row.get("pseudo") else "")


def comparator(name: str) -> str:
    """The fair comparator of a row (the same steps of pretraining): continued pretraining of
    the same departure ("track: + finetune" -> "track: continued")."""
    prefix = name.split(": ", 1)[0] + ": " if ": " in name else ""
    return prefix + ("continued" if prefix else "continued pretraining")


def _pretraining(comparator_name: str) -> str:
    """The row a comparator continues ("track: continued" -> "track: pretrain")."""
    return comparator_name.replace("continued pretraining", "pretrain").replace(
        "continued", "pretrain"
    )


def markdown(header: Sequence[str], lines: Sequence[Sequence[str]]) -> str:
    """A markdown table."""
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(out + ["| " + " | ".join(cells) + " |" for cells in lines])


def rows_table(rows: list[dict]) -> str:
    """One line per row name: the mean of every column over its seeds (a column a row's run
    lacks, or None: left out of the mean), and the seed-to-seed sd of abs rel and scale."""
    names = list(dict.fromkeys(map(label, rows)))
    lines = []
    for name in names:
        sel = [r for r in rows if label(r) == name]
        cells = [name, str(len(sel))]
        for _, key, fmt in COLUMNS:
            with warnings.catch_warnings():  # a column no seed has: NaN, quietly
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean([np.nan if r.get(key) is None else r[key] for r in sel])
            cell = "-" if np.isnan(mean) else format(mean, fmt)
            if key in ("abs_rel", "scale") and len(sel) > 1:
                cell += f" +- {np.std([r[key] for r in sel]):.3f}"
            cells.append(cell)
        lines.append(cells)
    return markdown(["row", "seeds", *(c for c, _, _ in COLUMNS)], lines)


def paired_gains(
    rows: list[dict], value: Callable[[dict], float | None] = lambda r: r["abs_rel"]
) -> list[dict]:
    """Every row against its comparator, paired by seed (both start from the same pretraining,
    so the seed-to-seed spread they share cancels). Per row with 2+ seeds in common: the mean
    and sd of comparator error - row error (> 0: the row is better), the seeds it wins, the
    paired t with its two-sided p, and the mean gain over the seed-to-seed spread, the larger of
    the two rows' sds (an sd of 3 seeds is itself noisy, and one row's can be near 0 by chance).
    `value` picks the error of a row (None: the row lacks it, and its seed is left out)."""
    by = {(r.get("pseudo"), r["row"], r["seed"]): v for r in rows if (v := value(r)) is not None}
    out = []
    for pseudo, name in dict.fromkeys((p, n) for p, n, _ in by):
        ref = comparator(name)
        seeds = sorted(s for p, n, s in by if (p, n) == (pseudo, name) and (pseudo, ref, s) in by)
        # the comparator itself, and the pretraining both start from, are not compared
        if name in (ref, _pretraining(ref)) or len(seeds) < 2:
            continue
        theirs, ours = (np.array([by[pseudo, n, s] for s in seeds]) for n in (ref, name))
        gain, spread = theirs - ours, max(theirs.std(), ours.std())
        test = scipy.stats.ttest_rel(theirs, ours)
        out.append(
            {
                "row": name,
                "pseudo": pseudo,
                "against": ref,
                "seeds": seeds,
                "gain": float(gain.mean()),
                "gain_sd": float(gain.std(ddof=1)),
                "wins": int((gain > 0).sum()),
                "t": float(test.statistic),
                "p": float(test.pvalue),
                "gain_over_spread": float(gain.mean() / spread) if spread > 0 else float("nan"),
            }
        )
    return out


def paired_table(rows: list[dict]) -> str:
    """The table of paired_gains in abs rel, one line per row it compares ('' if none)."""
    gains = paired_gains(rows)
    lines = [
        [
            label(g),
            str(len(g["seeds"])),
            f"{g['gain']:+.3f} +- {g['gain_sd']:.3f}",
            f"{g['wins']}/{len(g['seeds'])}",
            f"{g['t']:.2f}",
            f"{g['p']:.2f}",
            f"{g['gain_over_spread']:.2f}",
        ]
        for g in gains
    ]
    return (
        markdown(["row", "seeds", "gain", "wins", "t", "p", "gain/spread"], lines) if lines else ""
    )


def error_of(key: str, b: int | None = None) -> Callable[[dict], float | None]:
    """A row's error `key` (its DEPTH_BINS range b), None where the row lacks it (an older
    run) or has no pixel there."""

    def value(r: dict):
        v = r.get(key)
        return v if b is None or v is None else v[b]

    return value


def where_table(rows: list[dict]) -> str:
    """Where on the held-out pixels the paired gains come from: inside / outside the overlaps
    and by range of true depth (mean gain in the pixels' abs rel, seeds won / seeds; '' if no
    row is paired)."""
    ranges = zip(DEPTH_BINS, DEPTH_BINS[1:])
    columns = {
        "ovl": error_of("abs_rel_overlap"),
        "outside": error_of("abs_rel_outside"),
        **{f"{a}-{b} m": error_of("abs_rel_by_depth", i) for i, (a, b) in enumerate(ranges)},
    }
    gains = {
        c: {(g["pseudo"], g["row"]): g for g in paired_gains(rows, value)}
        for c, value in columns.items()
    }
    keys = list(dict.fromkeys(k for by in gains.values() for k in by))
    lines = [
        [
            label({"row": row, "pseudo": pseudo}),
            *(
                f"{g['gain']:+.3f} {g['wins']}/{len(g['seeds'])}"
                if (g := gains[c].get((pseudo, row)))
                else "-"
                for c in columns
            ),
        ]
        for pseudo, row in keys
    ]
    return markdown(["row", *columns], lines) if lines else ""


def report(rows: list[dict]) -> str:
    """All three tables, with their captions."""
    parts = ["Rows (mean over seeds, +- the seed-to-seed sd):\n\n" + rows_table(rows)]
    if paired := paired_table(rows):
        parts.append(
            "Paired by seed against continued pretraining (gain = its abs rel - the "
            "row's; > 0: the row is better):\n\n" + paired
        )
        parts.append(
            "Where the gain is (mean gain in the pixels' abs rel, wins / seeds):\n\n"
            + where_table(rows)
        )
    return "\n\n".join(parts) + "\n"
