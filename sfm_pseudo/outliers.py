"""Where the gross errors of pseudo depth are: the share of scored points off by more than 10%
(abs rel > 0.1), by ground-truth depth, by what sees a point, by its number of views and by
quartile of its relative sigma, and how well sigma ranks them (issue 50: find out where they
come from before choosing a filter). evaluate-pseudo writes it as pseudo_eval.json's
`outliers` and draws them (plots.py, outliers.png).

Shapes: N scored points; every input (N,).
"""

from __future__ import annotations

import numpy as np

GROSS = 0.1  # abs rel beyond which a point counts as an outlier
DEPTH_BINS = (0.0, 10.0, 20.0, 40.0, 80.0, np.inf)  # m, by ground truth
VIEW_BINS = ((2, 2), (3, 5), (6, 10**9))  # views of a point's track


def _row(rel: np.ndarray, sel: np.ndarray) -> dict:
    n = int(sel.sum())
    out = int((rel[sel] > GROSS).sum()) if n else 0
    return {"points": n, "outliers": out, "share": out / n if n else None}


def _bin_name(lo: float, hi: float, unit: str = "") -> str:
    return f"{lo:g}+{unit}" if not np.isfinite(hi) or hi >= 10**9 else f"{lo:g}-{hi:g}{unit}"


def outlier_table(
    depth: np.ndarray,
    gt: np.ndarray,
    sigma: np.ndarray,
    kind: np.ndarray,
    views: np.ndarray | None = None,
    inlier_prob: np.ndarray | None = None,
) -> dict:
    """The share of points off by more than GROSS among the scored ones (gt finite and > 0):
    overall, by_depth (DEPTH_BINS of gt), by_kind (the labels of `kind`), by_views (VIEW_BINS;
    with `views`, each point's number of views, 0 where unknown), by_sigma_quartile (of
    sigma / depth), and ranking: the highest sigma quartile's share over the lowest's (how
    much more often a point sigma calls uncertain is wrong; 1 = no ranking at all); with
    `inlier_prob`, the same of 1 - inlier_prob as by_doubt_quartile and doubt_ranking."""
    ok = np.isfinite(gt) & (gt > 0)
    depth, gt, sigma, kind = depth[ok], gt[ok], sigma[ok], np.asarray(kind, dtype=object)[ok]
    rel = np.abs(depth - gt) / gt
    table = {"threshold_abs_rel": GROSS, "overall": _row(rel, np.ones(len(rel), bool))}
    table["by_depth"] = {
        _bin_name(lo, hi, " m"): _row(rel, (gt >= lo) & (gt < hi))
        for lo, hi in zip(DEPTH_BINS[:-1], DEPTH_BINS[1:])
    }
    table["by_kind"] = {str(k): _row(rel, kind == k) for k in sorted(set(kind.tolist()))}
    if views is not None:
        views = np.asarray(views)[ok]
        table["by_views"] = {
            _bin_name(lo, hi): _row(rel, (views >= lo) & (views <= hi)) for lo, hi in VIEW_BINS
        }
    table["by_sigma_quartile"], table["ranking"] = _by_quartile(rel, sigma / depth)
    if inlier_prob is not None:
        doubt = 1.0 - np.asarray(inlier_prob, np.float64)[ok]
        table["by_doubt_quartile"], table["doubt_ranking"] = _by_quartile(rel, doubt, "doubt")
    return table


def quartile_of(score: np.ndarray) -> np.ndarray:
    """(N,) 0-3: each item's quartile of score (N,), ties split by rank (stable), so that a
    score that is mostly one value (1 - inlier_prob near 0) still gives four equal quartiles."""
    rank = np.argsort(np.argsort(score, kind="stable"), kind="stable")
    return np.minimum(4 * rank // max(len(score), 1), 3)


def _by_quartile(
    rel: np.ndarray, score: np.ndarray, name: str = "rel_sigma"
) -> tuple[list[dict], float | None]:
    """The outlier rows of each quartile_of score (its range as `<name>_range`), and the
    highest quartile's share over the lowest's."""
    if len(rel) < 8:
        return [], None
    quartile = quartile_of(score)
    rows = []
    for q in range(4):
        sel = quartile == q
        rows.append(
            {"quartile": q + 1, f"{name}_range": [float(score[sel].min()), float(score[sel].max())]}
        )
        rows[-1].update(_row(rel, sel))
    low, high = rows[0]["share"], rows[3]["share"]
    ranking = high / low if low else (None if not high else float("inf"))
    return rows, ranking


def views_per_point(track: np.ndarray, all_tracks: np.ndarray) -> np.ndarray:
    """(N,) the number of images that observe each point's track (`all_tracks`: the track of
    every written observation of the scene); 0 for a point without a track (-1)."""
    valid = all_tracks[all_tracks >= 0]
    # at least one bin: a scene without tracks (each pair on its own) has none to count
    counts = np.bincount(valid, minlength=int(max(valid.max(initial=0), track.max(initial=0)) + 1))
    return np.where(track >= 0, counts[np.maximum(track, 0)], 0)


def summary_line(table: dict) -> str:
    """One line for the text table: the overall share, the worst depth bin, the ranking."""
    overall = table["overall"]
    if not overall["points"]:
        return "outliers (abs rel > 0.1): no scored points"
    bins = [(k, v) for k, v in table["by_depth"].items() if v["points"] >= 20]
    worst = max(bins, key=lambda kv: kv[1]["share"]) if bins else None
    rank = table.get("ranking")
    causes = (table.get("by_cause") or {}).get("classes") or {}
    return (
        f"outliers (abs rel > 0.1): {100 * overall['share']:.1f}% of {overall['points']} scored"
        + (f"; worst depth bin {worst[0]}: {100 * worst[1]['share']:.1f}%" if worst else "")
        + ("" if rank is None else f"; highest sigma quartile {rank:.1f}x the lowest's rate")
        + (
            f"; highest doubt (1 - inlier_prob) quartile {doubt:.1f}x"
            if (doubt := table.get("doubt_ranking")) is not None
            else ""
        )
        + "".join(f"; {c} {100 * v['share']:.0f}%" for c, v in causes.items() if v["outliers"])
        + (
            f"; the edge class by chance {100 * by_cause['edge_chance_share']:.0f}%"
            if "edge_chance_share" in (by_cause := table.get("by_cause") or {})
            else ""
        )
    )
