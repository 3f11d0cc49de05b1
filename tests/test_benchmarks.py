"""The benchmark scripts are not run by the suite (they take minutes), but they must stay
runnable: each one imports and answers --help under the interpreter that runs the tests.

All of them answer in one fresh interpreter (torch, cv2 and scipy are imported once, not ten
times), each run as `python benchmarks/<script> --help` runs it: as __main__, with its own
folder first on sys.path."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO

SCRIPTS = sorted((REPO / "benchmarks").glob("bench_*.py"))

# Runs each script given on the command line with --help; prints {script: [exit code, stdout, error]}.
_RUNNER = r"""
import contextlib, io, json, runpy, sys, traceback
results, base_path = {}, list(sys.path[1:])
for script in sys.argv[1:]:
    out, code, error = io.StringIO(), None, ""
    sys.argv, sys.path[:] = [script, "--help"], [script.rsplit("/", 1)[0], *base_path]
    try:
        with contextlib.redirect_stdout(out):
            runpy.run_path(script, run_name="__main__")
    except SystemExit as e:
        code = e.code or 0
    except BaseException:
        code, error = 1, traceback.format_exc()[-2000:]
    results[script] = [code, out.getvalue(), error]
print(json.dumps(results))
"""


@pytest.fixture(scope="module")
def answers() -> dict:
    proc = subprocess.run([sys.executable, "-c", _RUNNER, *map(str, SCRIPTS)], capture_output=True, text=True,
                          timeout=300, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.splitlines()[-1])


@pytest.mark.parametrize("script", SCRIPTS, ids=[s.stem for s in SCRIPTS])
def test_benchmark_answers_help(script, answers):
    code, out, error = answers[str(script)]
    assert code == 0, error or out[-2000:]
    assert "usage:" in out


def _bench(name: str):
    """A benchmark script imported as a module (its folder first on sys.path, as when it runs)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(REPO / "benchmarks"))
    return module


def test_training_recipe_paired_gains_hand_computed():
    bench = _bench("bench_training_recipe")
    abs_rel = {"track: + finetune": (0.20, 0.25, 0.21, None), "track: continued": (0.22, 0.26, 0.22, 0.30),
               "pretrain + finetune": (0.30, 0.40, None, None), "continued pretraining": (0.31, 0.38, None, None)}
    rows = [{"row": name, "seed": seed, "pseudo": "x", "abs_rel": v}
            for name, values in abs_rel.items() for seed, v in enumerate(values) if v is not None]
    gains = {g["row"]: g for g in bench.paired_gains(rows)}
    assert set(gains) == {"track: + finetune", "pretrain + finetune"}  # comparators are not compared with themselves
    g = gains["track: + finetune"]
    # gains 0.02, 0.01, 0.01 over the seeds both have (seed 3 has no finetune row)
    assert g["against"] == "track: continued" and g["seeds"] == [0, 1, 2] and g["wins"] == 3
    assert g["gain"] == pytest.approx(0.04 / 3)
    assert g["gain_sd"] == pytest.approx(0.01 / np.sqrt(3))  # deviations +2/3, -1/3, -1/3 of 0.01
    assert g["t"] == pytest.approx(4.0)  # (0.04/3) / (0.01/sqrt(3) / sqrt(3))
    assert g["p"] == pytest.approx(1 - 4 / np.sqrt(18))  # t with 2 dof: P(|T| > t) = 1 - t / sqrt(t^2 + 2)
    # the spread: the larger of the two rows' population sds (the finetune row's 0.0216, over 0.0189)
    assert g["gain_over_spread"] == pytest.approx((0.04 / 3) / 0.021602, rel=1e-4)
    g = gains["pretrain + finetune"]
    assert g["against"] == "continued pretraining" and g["wins"] == 1 and g["gain"] == pytest.approx(-0.005)


def test_training_recipe_where_the_gain_is(capsys):
    bench = _bench("bench_training_recipe")
    # by-depth abs rel of 5 ranges; seed 2's rows come from an older run without the column
    by_depth = {("+ finetune", 0): [0.1, 0.2, 0.3, 0.5, None], ("continued", 0): [0.2, 0.2, 0.3, 0.75, None],
                ("+ finetune", 1): [0.1, 0.1, 0.4, 0.5, None], ("continued", 1): [0.3, 0.2, 0.3, 0.25, None]}
    rows = [{"row": "track: " + name, "seed": seed, "pseudo": None, "abs_rel": 0.2, "abs_rel_overlap": 0.1,
             "abs_rel_outside": 0.3, **({"abs_rel_by_depth": by_depth[name, seed]} if seed < 2 else {})}
            for name in ("+ finetune", "continued") for seed in range(3)]
    near = bench.paired_gains(rows, bench._where("abs_rel_by_depth", 0))
    assert len(near) == 1 and near[0]["seeds"] == [0, 1] and near[0]["gain"] == pytest.approx(0.15)
    assert near[0]["wins"] == 2
    far = bench.paired_gains(rows, bench._where("abs_rel_by_depth", 3))  # +0.25 and -0.25: no net gain
    assert far[0]["gain"] == pytest.approx(0.0) and far[0]["wins"] == 1
    assert bench.paired_gains(rows, bench._where("abs_rel_by_depth", 4)) == []  # no pixels there
    bench.print_where(rows, 32)
    line = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("track: + finetune")][0]
    cells = [c.strip() for c in line.split("|")[1:]]
    # ovl, outside (3 seeds, equal), 0-5 m, 5-10 m, 10-20 m, 20-40 m, 40-80 m
    assert cells == ["+0.000  0/3", "+0.000  0/3", "+0.150  2/2", "+0.050  1/2", "-0.050  0/2", "+0.000  1/2", "-"]


def test_training_recipe_by_depth_range_hand_computed():
    bench = _bench("bench_training_recipe")
    depth = np.array([1.0, 4.0, 7.0, 12.0, 30.0, 30.0, 35.0])  # nothing at 40-80 m
    values = np.array([0.1, 0.3, 0.5, 0.2, 0.1, 0.4, 0.7])
    means = bench.by_depth_range(values, depth)
    assert means[:4] == pytest.approx([0.2, 0.5, 0.2, 0.4]) and means[4] is None
    assert bench.by_depth_range(values, depth, np.median)[3] == pytest.approx(0.4)


def _tracks(folder, manifest, bench) -> dict[str, dict[int, float]]:
    """Per image of a pseudo-depth copy: track id -> depth."""
    import h5py

    from sfm_pseudo.cache import pseudo_depth_path
    from sfm_pseudo.manifest import load_manifest
    m = load_manifest(manifest)
    with h5py.File(pseudo_depth_path(folder, m.scene), "r") as f:
        return {key: dict(zip(f[key]["track"][()].tolist(), f[key]["depth"][()].tolist()))
                for key, _ in bench._image_keys(m)}


def test_training_recipe_sparse_copy_keeps_whole_tracks(surround_scene, surround_pseudo, tmp_path):
    bench = _bench("bench_training_recipe")
    dense, _ = bench.degraded_pseudo(surround_pseudo, [surround_scene], tmp_path / "dense", noise=0.05, bias_deg=0.0)
    sparse, stats = bench.degraded_pseudo(surround_pseudo, [surround_scene], tmp_path / "sparse", noise=0.05,
                                          bias_deg=0.0, keep=0.3)
    full, kept = _tracks(dense, surround_scene, bench), _tracks(sparse, surround_scene, bench)
    all_ids = set().union(*(set(v) for v in full.values()))
    kept_ids = set().union(*(set(v) for v in kept.values()))
    assert -1 not in all_ids and len(all_ids) > 500
    # a track is kept in every image that sees it or in none: the track loss keeps its partners
    for key in full:
        assert set(kept[key]) == set(full[key]) & kept_ids
        # the same degraded points, a subset of the keep = 1 copy (its noise draws)
        assert all(kept[key][t] == full[key][t] for t in kept[key])
    assert len(kept_ids) / len(all_ids) == pytest.approx(0.3, abs=0.02)  # Fibonacci hashing: evenly spread
    n_full, n_kept = sum(map(len, full.values())), sum(map(len, kept.values()))
    assert stats["points"] == pytest.approx(n_kept / n_full)
    assert stats["median_abs_rel"] == pytest.approx(0.05 * 0.6745, rel=0.15)  # |exp(N(0, s)) - 1|: s x 0.6745


def test_training_recipe_kept_points_without_tracks(tmp_path):
    import h5py
    bench = _bench("bench_training_recipe")
    with h5py.File(tmp_path / "p.h5", "w") as f:
        f["a/depth"], f["a/track"] = np.ones(4000, np.float32), np.full(4000, -1)
        f["b/depth"], f["b/track"] = np.ones(4000, np.float32), np.full(4000, -1)
        keep = {k: bench.kept_points(f[k], keep=0.25, seed=0, street=0, image=k) for k in "ab"}
        assert keep["a"].mean() == pytest.approx(0.25, abs=0.03)  # drawn per point: binomial spread
        assert (keep["a"] != keep["b"]).any()  # drawn per image
        assert (bench.kept_points(f["a"], keep=0.25, seed=0, street=0, image="a") == keep["a"]).all()
        assert bench.kept_points(f["a"], keep=1.0, seed=0, street=0, image="a").all()
        f["a/uv"] = np.arange(8000, dtype=np.float32).reshape(4000, 2)
        bench._subset(f["a"], keep["a"])
        assert len(f["a/depth"]) == len(f["a/track"]) == keep["a"].sum()
        assert (f["a/uv"][()][:, 0] == 2 * np.flatnonzero(keep["a"])).all()  # rows stay aligned


@pytest.mark.parametrize("flag", ["--pseudo-term-shape", "--pseudo-term-sigma"])
def test_training_recipe_refuses_a_pseudo_term_option_without_the_term(flag, monkeypatch, capsys):
    """The two options change the term of --finetune-pseudo-weight: alone they are refused before
    anything is rendered or trained."""
    bench = _bench("bench_training_recipe")
    monkeypatch.setattr(sys, "argv", ["bench_training_recipe.py", flag])
    with pytest.raises(SystemExit) as exc:
        bench.main()
    assert exc.value.code == 2
    assert "--finetune-pseudo-weight" in capsys.readouterr().err
