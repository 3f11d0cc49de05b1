"""RUN/history.png: a run's loss curves and scale diagnostics by epoch, from history.json, for a
look without TensorBoard (needs the `viz` extra; skipped without matplotlib)."""

from __future__ import annotations

import math
from pathlib import Path

SCALES = ("scale_pseudo", "translation_ratio")  # diagnostics whose truth is 1: drawn against it


def save_history_plot(history: list[dict], path: Path) -> Path | None:
    """One panel per loss term (log scale over a decade or more) and one for the scale
    diagnostics; None without matplotlib or epochs."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    if not history:
        return None
    from sfm_pseudo.atomic import atomic_path

    epochs = [h["epoch"] for h in history]
    losses = [k for k in history[-1] if k not in SCALES and k != "epoch"]
    fig, axes = plt.subplots(
        1, len(losses) + 1, figsize=(3.2 * (len(losses) + 1), 3.0), squeeze=False
    )
    for ax, key in zip(axes[0], losses):
        values = [h.get(key, math.nan) for h in history]
        ax.plot(epochs, values, marker=".")
        finite = [v for v in values if math.isfinite(v)]
        if finite and min(finite) > 0 and max(finite) > 10 * min(finite):  # a decade or more: log
            ax.set_yscale("log")
        ax.tick_params(labelsize=7)
        ax.set_title(key, fontsize=9)
        ax.set_xlabel("epoch", fontsize=8)
    ax = axes[0][-1]
    for key in SCALES:
        ax.plot(epochs, [h.get(key, math.nan) for h in history], marker=".", label=key)
    ax.axhline(1.0, color="gray", lw=0.8, ls="--")
    ax.set_title("scale (1 = metric)", fontsize=9)
    ax.tick_params(labelsize=7)
    ax.set_xlabel("epoch", fontsize=8)
    ax.legend(fontsize=7)
    # A fixed layout: tight_layout measures every text (2 s of this figure's 2.5 s)
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.16, top=0.9, wspace=0.35)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)
    return Path(path)
