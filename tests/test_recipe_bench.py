"""bench_training_recipe.py's parts (benchmarks/recipe): the rows as data, the degraded
pseudo-depth copies, and the tables with their paired statistics, against hand-computed values
and properties; the script itself end to end on rows of a JSON (no training)."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

from conftest import REPO
from depth_train.config import PRESETS, TrainConfig
from sfm_pseudo.cache import pseudo_depth_path
from sfm_pseudo.manifest import load_manifest


def _package():
    """benchmarks/recipe imported as the package `recipe` (as the script imports it)."""
    folder = REPO / "benchmarks" / "recipe"
    spec = importlib.util.spec_from_file_location(
        "recipe", folder / "__init__.py", submodule_search_locations=[str(folder)]
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules["recipe"] = module
    spec.loader.exec_module(module)
    return module


_package()
from recipe import degrade, report, rows  # noqa: E402

# --- rows: data ----------------------------------------------------------------------------------


def test_every_row_is_a_valid_train_config_that_starts_from_a_known_row():
    for name, row in rows.ROWS.items():
        cfg = rows.row_config(row, TrainConfig(), pre=8, ft=4, seed=3)
        assert cfg.stage == row.stage and cfg.seed == 3
        assert cfg.epochs == {"P": 8, "F": 4, "P+F": 12}[row.epochs]
        for key, value in row.overrides.items():
            assert getattr(cfg, key) == value, (name, key)
        assert row.init is None or rows.ROWS[row.init].stage == "pretrain", name
        # every finetuning has its fair comparator in the table
        if row.stage == "finetune" and row.init:
            assert report.comparator(name) in rows.ROWS, name


def test_the_metric_departure_is_the_library_preset():
    """The metric rows train what depth_train.config.PRESETS['metric'] is: its fields that
    depart from the recipe's, no more, no fewer."""
    preset, recipe = PRESETS["metric"], TrainConfig()
    departs = {
        f.name: getattr(preset, f.name)
        for f in dataclasses.fields(TrainConfig)
        if getattr(preset, f.name) != getattr(recipe, f.name)
    }
    assert rows.DEPARTURES["metric"] == departs


def test_select_adds_the_rows_a_row_starts_from_in_table_order():
    assert rows.select(["track: + finetune"]) == ["track: pretrain", "track: + finetune"]
    picked = rows.select(["continued pretraining", "pretrain + finetune + pseudo term*"])
    assert picked == [
        "pretrain",
        "continued pretraining",
        "pretrain + finetune + pseudo term",
        "pretrain + finetune + pseudo term shape",
        "pretrain + finetune + pseudo term 1/sigma",
    ]
    assert len(rows.select(["*"])) == len(rows.ROWS)
    with pytest.raises(ValueError, match="'tracks: \\*': matches no row"):
        rows.select(["tracks: *"])


def test_departure_rows_copy_the_recipe_rows_with_their_fields():
    row = rows.ROWS["velocity: + finetune + warm-up"]
    assert row.init == "velocity: pretrain"
    assert dict(row.overrides) == {"velocity_weight": 0.1, "warmup_steps": 12}
    assert {n for n in rows.ROWS if n.startswith("metric: ")} == {
        "metric: pretrain",
        "metric: + finetune",
        "metric: continued",
    }


# --- report: tables and paired statistics --------------------------------------------------------


def test_paired_gains_hand_computed():
    abs_rel = {
        "track: + finetune": (0.20, 0.25, 0.21, None),
        "track: continued": (0.22, 0.26, 0.22, 0.30),
        "pretrain + finetune": (0.30, 0.40, None, None),
        "continued pretraining": (0.31, 0.38, None, None),
        "pretrain": (0.5, 0.6, None, None),
    }
    results = [
        {"row": name, "seed": seed, "pseudo": "x", "abs_rel": v}
        for name, values in abs_rel.items()
        for seed, v in enumerate(values)
        if v is not None
    ]
    gains = {g["row"]: g for g in report.paired_gains(results)}
    # comparators are not compared with themselves, nor the pretraining they continue
    assert set(gains) == {"track: + finetune", "pretrain + finetune"}
    g = gains["track: + finetune"]
    # gains 0.02, 0.01, 0.01 over the seeds both have (seed 3 has no finetune row)
    assert g["against"] == "track: continued" and g["seeds"] == [0, 1, 2] and g["wins"] == 3
    assert g["gain"] == pytest.approx(0.04 / 3)
    assert g["gain_sd"] == pytest.approx(0.01 / np.sqrt(3))  # deviations +2/3, -1/3, -1/3 of 0.01
    assert g["t"] == pytest.approx(4.0)  # (0.04/3) / (0.01/sqrt(3) / sqrt(3))
    assert g["p"] == pytest.approx(1 - 4 / np.sqrt(18))  # 2 dof: P(|T| > t) = 1 - t / sqrt(t^2 + 2)
    # the spread: the larger of the two rows' population sds (the finetune row's 0.0216)
    assert g["gain_over_spread"] == pytest.approx((0.04 / 3) / 0.021602, rel=1e-4)
    g = gains["pretrain + finetune"]
    assert g["against"] == "continued pretraining" and g["wins"] == 1
    assert g["gain"] == pytest.approx(-0.005)


def _cells(table: str, name: str) -> list[str]:
    line = next(ln for ln in table.splitlines() if ln.startswith(f"| {name} |"))
    return [c.strip() for c in line.strip("|").split("|")[1:]]


def test_where_the_gain_is():
    # by-depth abs rel of 5 ranges; seed 2's rows come from an older run without the column
    by_depth = {
        ("+ finetune", 0): [0.1, 0.2, 0.3, 0.5, None],
        ("continued", 0): [0.2, 0.2, 0.3, 0.75, None],
        ("+ finetune", 1): [0.1, 0.1, 0.4, 0.5, None],
        ("continued", 1): [0.3, 0.2, 0.3, 0.25, None],
    }
    results = [
        {
            "row": "track: " + name,
            "seed": seed,
            "pseudo": None,
            "abs_rel": 0.2,
            "abs_rel_overlap": 0.1,
            "abs_rel_outside": 0.3,
            **({"abs_rel_by_depth": by_depth[name, seed]} if seed < 2 else {}),
        }
        for name in ("+ finetune", "continued")
        for seed in range(3)
    ]
    near = report.paired_gains(results, report.error_of("abs_rel_by_depth", 0))
    assert len(near) == 1 and near[0]["seeds"] == [0, 1] and near[0]["wins"] == 2
    assert near[0]["gain"] == pytest.approx(0.15)
    far = report.paired_gains(results, report.error_of("abs_rel_by_depth", 3))  # +-0.25: no net
    assert far[0]["gain"] == pytest.approx(0.0) and far[0]["wins"] == 1
    assert report.paired_gains(results, report.error_of("abs_rel_by_depth", 4)) == []  # no pixels
    # ovl, outside (3 seeds, equal), 0-5 m, 5-10 m, 10-20 m, 20-40 m, 40-80 m
    assert _cells(report.where_table(results), "track: + finetune") == [
        "+0.000 0/3",
        "+0.000 0/3",
        "+0.150 2/2",
        "+0.050 1/2",
        "-0.050 0/2",
        "+0.000 1/2",
        "-",
    ]


def test_rows_table_means_and_spreads_hand_computed():
    results = [
        {"row": "pretrain", "seed": s, "abs_rel": a, "scale": c, "a1": 0.5}
        for s, (a, c) in enumerate([(0.1, 1.0), (0.3, 1.2)])
    ]
    results.append(
        {
            "row": "pretrain",
            "seed": 0,
            "pseudo": "noise0.1_bias0",
            "abs_rel": 0.4,
            "scale": 0.9,
            "a1": None,
        }
    )
    table = report.rows_table(results)
    cells = _cells(table, "pretrain")
    # seeds, abs rel +- population sd, then columns the rows lack are "-"
    assert cells[:3] == ["2", "0.200 +- 0.100", "-"] and cells[5] == "0.500"
    assert cells[6] == "1.100 +- 0.100"
    assert _cells(table, "pretrain [noise0.1_bias0]")[:3] == ["1", "0.400", "-"]
    assert _cells(table, "pretrain [noise0.1_bias0]")[5] == "-"  # a None is no value


def test_by_depth_range_hand_computed():
    depth = np.array([1.0, 4.0, 7.0, 12.0, 30.0, 30.0, 35.0])  # nothing at 40-80 m
    values = np.array([0.1, 0.3, 0.5, 0.2, 0.1, 0.4, 0.7])
    means = report.by_depth_range(values, depth)
    assert means[:4] == pytest.approx([0.2, 0.5, 0.2, 0.4]) and means[4] is None
    assert report.by_depth_range(values, depth, np.median)[3] == pytest.approx(0.4)


# --- degrade: pseudo-depth copies ----------------------------------------------------------------


def _tracks(folder, manifest) -> dict[str, dict[int, float]]:
    """Per image of a pseudo-depth copy: track id -> depth."""
    m = load_manifest(manifest)
    with h5py.File(pseudo_depth_path(folder, m.scene), "r") as f:
        return {
            key: dict(zip(f[key]["track"][()].tolist(), f[key]["depth"][()].tolist()))
            for key, _ in degrade.image_keys(m)
        }


def test_sparse_copy_keeps_whole_tracks(surround_scene, surround_pseudo, tmp_path):
    dense, _ = degrade.degraded_pseudo(
        surround_pseudo, [surround_scene], tmp_path / "dense", noise=0.05, bias_deg=0.0
    )
    sparse, stats = degrade.degraded_pseudo(
        surround_pseudo, [surround_scene], tmp_path / "sparse", noise=0.05, bias_deg=0.0, keep=0.3
    )
    full, kept = _tracks(dense, surround_scene), _tracks(sparse, surround_scene)
    all_ids = set().union(*(set(v) for v in full.values()))
    kept_ids = set().union(*(set(v) for v in kept.values()))
    assert -1 not in all_ids and len(all_ids) > 500
    # a track is kept in every image that sees it or in none: the track loss keeps its partners
    for key in full:
        assert set(kept[key]) == set(full[key]) & kept_ids
        # the same degraded points, a subset of the keep = 1 copy (its noise draws)
        assert all(kept[key][t] == full[key][t] for t in kept[key])
    assert len(kept_ids) / len(all_ids) == pytest.approx(0.3, abs=0.02)  # hashing: evenly spread
    n_full, n_kept = sum(map(len, full.values())), sum(map(len, kept.values()))
    assert stats["points"] == pytest.approx(n_kept / n_full)
    # |exp(N(0, s)) - 1| has a median of about s x 0.6745
    assert stats["median_abs_rel"] == pytest.approx(0.05 * 0.6745, rel=0.15)


def test_rig_bias_is_one_inverse_depth_offset_per_camera(surround_scene, surround_pseudo, tmp_path):
    """Without noise, 1/z' - 1/z is the same for every point of a camera: delta / b, delta of an
    RMS of bias_deg over the ring and b the gap to its nearest neighbour."""
    out, _ = degrade.degraded_pseudo(
        surround_pseudo, [surround_scene], tmp_path / "rig", noise=0.0, bias_deg=0.5, bias_per="rig"
    )
    m = load_manifest(surround_scene)
    clean, biased = _tracks(surround_pseudo, surround_scene), _tracks(out, surround_scene)
    per_camera = {}
    for key, k in degrade.image_keys(m):
        ids = [t for t in clean[key] if clean[key][t] < 100]  # far points: float32 rounding
        offset = np.array([1 / biased[key][t] - 1 / clean[key][t] for t in ids])
        assert np.ptp(offset) < 1e-4, key
        per_camera.setdefault(k, []).append(offset.mean())
    delta = np.array([np.mean(per_camera[k]) for k in sorted(per_camera)])
    delta *= degrade.nearest_neighbour_gap(m)
    assert np.sqrt(np.mean(np.rad2deg(delta) ** 2)) == pytest.approx(0.5, rel=1e-3)


def test_gross_copy_plants_its_share_and_inlier_prob_doubts_it(
    surround_scene, surround_pseudo, tmp_path
):
    """pseudo_gross: that share of the points moves by a factor in [GROSS_MIN, GROSS_MAX] (or
    its inverse), the rest stay; the copy's inlier_prob is recomputed for its depths, and
    doubts the planted points far more than the others."""
    out, _ = degrade.degraded_pseudo(
        surround_pseudo, [surround_scene], tmp_path / "gross", noise=0.0, bias_deg=0.0, gross=0.05
    )
    m = load_manifest(surround_scene)
    ratio, prob, clean_prob = [], [], []
    with (
        h5py.File(pseudo_depth_path(surround_pseudo, m.scene), "r") as a,
        h5py.File(pseudo_depth_path(out, m.scene), "r") as b,
    ):
        for key, _ in degrade.image_keys(m):
            ratio.append(b[key]["depth"][()] / a[key]["depth"][()])
            prob.append(b[key]["inlier_prob"][()])
            clean_prob.append(a[key]["inlier_prob"][()])
    ratio, prob, clean_prob = (np.concatenate(x) for x in (ratio, prob, clean_prob))
    factor = np.maximum(ratio, 1 / ratio)
    planted = factor > 1.01
    assert planted.mean() == pytest.approx(0.05, abs=0.01)
    assert np.all(factor[planted] >= degrade.GROSS_MIN * 0.999)
    assert np.all(factor[planted] <= degrade.GROSS_MAX * 1.001)
    np.testing.assert_allclose(factor[~planted], 1.0, atol=1e-6)
    # recomputed for the copy's depths, not copied: the planted points lose what they had
    assert np.median(prob[planted]) < 0.5 < np.median(prob[~planted])
    assert np.median(prob[planted]) < np.median(clean_prob[planted]) - 0.2


def test_kept_points_without_tracks(tmp_path):
    with h5py.File(tmp_path / "p.h5", "w") as f:
        f["a/depth"], f["a/track"] = np.ones(4000, np.float32), np.full(4000, -1)
        f["b/depth"], f["b/track"] = np.ones(4000, np.float32), np.full(4000, -1)
        keep = {k: degrade.kept_points(f[k], keep=0.25, seed=0, street=0, image=k) for k in "ab"}
        assert keep["a"].mean() == pytest.approx(0.25, abs=0.03)  # drawn per point: binomial
        assert (keep["a"] != keep["b"]).any()  # drawn per image
        again = degrade.kept_points(f["a"], keep=0.25, seed=0, street=0, image="a")
        assert (again == keep["a"]).all()
        assert degrade.kept_points(f["a"], keep=1.0, seed=0, street=0, image="a").all()
        f["a/uv"] = np.arange(8000, dtype=np.float32).reshape(4000, 2)
        degrade.subset(f["a"], keep["a"])
        assert len(f["a/depth"]) == len(f["a/track"]) == keep["a"].sum()
        assert (f["a/uv"][()][:, 0] == 2 * np.flatnonzero(keep["a"])).all()  # rows stay aligned


# --- the script ----------------------------------------------------------------------------------


def _script(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "bench_training_recipe.py"), *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )


def test_script_tables_of_merged_runs_and_markdown(tmp_path):
    """--table merges the rows of two runs (a row and seed found twice taken once) and
    --markdown writes the stamped tables."""
    a = [
        {"row": n, "seed": s, "pseudo": None, "abs_rel": v + 0.01 * s, "scale": 1.0}
        for s in (0, 1)
        for n, v in (("continued pretraining", 0.2), ("pretrain + finetune", 0.1))
    ]
    (tmp_path / "a.json").write_text(json.dumps({"rows": a}))
    (tmp_path / "b.json").write_text(json.dumps({"rows": a[:1]}))
    proc = _script(
        "--table",
        str(tmp_path / "a.json"),
        str(tmp_path / "b.json"),
        "--markdown",
        str(tmp_path / "recipe.md"),
    )
    assert proc.returncode == 0, proc.stderr
    text = (tmp_path / "recipe.md").read_text()
    assert text.startswith("# Training recipe") and "Machine:" in text
    assert _cells(text, "continued pretraining")[:2] == ["2", "0.205 +- 0.005"]
    assert _cells(text.split("Paired by seed")[1], "pretrain + finetune")[:3] == [
        "2",
        "+0.100 +- 0.000",
        "2/2",
    ]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--rows", "nope"], "--rows 'nope': matches no row"),
        (["--set", "lr=fast"], "lr: expected float"),
        (["--pseudo-keep", "0"], "--pseudo-keep 0: a share"),
    ],
)
def test_script_refuses_bad_options_before_training(args, message, capsys, monkeypatch):
    """parse_args, which main runs first, exits 2 with the option named (in this process: the
    script's own process is run by the test above)."""
    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))  # as when run as a script
    spec = importlib.util.spec_from_file_location(
        "bench_training_recipe", REPO / "benchmarks" / "bench_training_recipe.py"
    )
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    with pytest.raises(SystemExit) as stop:
        script.parse_args(args)
    assert stop.value.code == 2 and message in capsys.readouterr().err
