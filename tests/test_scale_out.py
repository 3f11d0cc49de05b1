"""Scale out and hold up: kill -9 mid-run resumes to identical caches; dask gives loky's caches."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from conftest import REPO
from sfm_pseudo.synthetic import make_synthetic


@pytest.fixture(scope="module")
def small_scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("small")
    return [
        make_synthetic(
            root / f"s{k}", cameras=2, frames=2, size=(320, 192), seed=k, scene=f"small_{k}"
        )
        for k in range(4)
    ]


def _cli(*args, **kw):
    return subprocess.Popen(
        [sys.executable, str(REPO / "cli.py"), *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def _contents(path):
    """Every dataset and attribute of an HDF5 file, except the creation time."""
    out = {}
    with h5py.File(path) as f:
        out["/"] = {k: v for k, v in f.attrs.items() if k not in ("created", "stats")}
        f.visititems(
            lambda name, obj: out.__setitem__(
                name, (obj[()] if isinstance(obj, h5py.Dataset) else None, dict(obj.attrs))
            )
        )
    return out


def _assert_same(a, b):
    ca, cb = _contents(a), _contents(b)
    assert ca.keys() == cb.keys()
    for key in ca:
        if key == "/":
            assert ca[key] == cb[key]
            continue
        (da, aa), (db, ab) = ca[key], cb[key]
        assert (da is None) == (db is None) and (da is None or np.array_equal(da, db)), key
        assert aa.keys() == ab.keys() and all(np.array_equal(aa[k], ab[k]) for k in aa), key


def test_kill_9_mid_run_resumes_to_identical_caches(small_scenes, tmp_path):
    ref = _cli("extract-matches", *small_scenes, "--out", tmp_path / "ref", "-j", "1")
    assert ref.wait() == 0, ref.stderr.read()
    out = tmp_path / "killed"
    proc = _cli("extract-matches", *small_scenes, "--out", out, "-j", "1", start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(list(out.glob("*/matches.h5"))) < 1:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the process group: the CLI and its workers
    proc.wait()
    done_before = {p.parent.name for p in out.glob("*/matches.h5")}
    assert 1 <= len(done_before) < 4, "the kill should land mid-run"
    for p in out.glob("*/matches.h5"):  # what looks complete is complete
        h5py.File(p).close()
    # takes over the stale lock
    rerun = _cli("extract-matches", *small_scenes, "--out", out, "-j", "1")
    assert rerun.wait() == 0, rerun.stderr.read()
    assert f"{len(done_before)} skipped" in rerun.stdout.read()
    assert not list(out.glob("*/.*.tmp")) and not (out / ".sfm-pseudo.lock").exists()
    for k in range(4):
        _assert_same(
            tmp_path / "ref" / f"small_{k}" / "matches.h5", out / f"small_{k}" / "matches.h5"
        )


def test_dask_local_cluster_matches_loky(small_scenes, tmp_path):
    pytest.importorskip("dask.distributed")
    from functools import partial

    from sfm_pseudo.extract_matches import extract_matches
    from sfm_pseudo.parallel import run_scenes

    loky = run_scenes(
        partial(extract_matches, out_dir=tmp_path / "loky"),
        small_scenes[:2],
        jobs=2,
        progress=False,
    )
    dask = run_scenes(
        partial(extract_matches, out_dir=tmp_path / "dask"),
        small_scenes[:2],
        jobs=2,
        progress=False,
        backend="dask",
    )
    assert [r.status for r in loky] == [r.status for r in dask] == ["done", "done"]
    for k in range(2):
        _assert_same(
            tmp_path / "loky" / f"small_{k}" / "matches.h5",
            tmp_path / "dask" / f"small_{k}" / "matches.h5",
        )


def _crash_or_hang(manifest):
    """A stand-in stage: scene 'crash' dies of SIGKILL (as the OOM killer does), 'hang' never
    ends."""
    from pathlib import Path

    name = Path(manifest).stem
    if name == "crash":
        os.kill(os.getpid(), signal.SIGKILL)
    if name == "hang":
        time.sleep(120)
    return "done", Path(manifest), {}


@pytest.mark.parametrize("backend", ["loky", "dask"])
def test_a_dead_or_hung_scene_fails_alone(backend, tmp_path):
    if backend == "dask":
        pytest.importorskip("dask.distributed")
    from sfm_pseudo.parallel import run_scenes

    scenes = []
    for name in ("a", "crash", "hang", "b", "c"):
        scenes.append(tmp_path / f"{name}.json")
        scenes[-1].write_text("{}")
    t0 = time.perf_counter()
    results = run_scenes(_crash_or_hang, scenes, jobs=2, progress=False, timeout=4, backend=backend)
    assert time.perf_counter() - t0 < 60
    by_name = {os.path.basename(r.manifest): r for r in results}
    assert [by_name[n].status for n in ("a.json", "b.json", "c.json")] == ["done"] * 3
    assert by_name["crash.json"].status == "failed" and "SIGKILL" in by_name["crash.json"].error
    assert by_name["hang.json"].status == "failed" and "TimeoutError" in by_name["hang.json"].error


def test_frame_chunks_merge_into_the_unchunked_cache(tmp_path):
    """A 5-frame scene in chunks of 2 (3 tasks, one chunk killed and redone) gives the cache of
    one unchunked run, with the temporal matches across the chunk borders."""
    scene = make_synthetic(
        tmp_path / "long", cameras=2, frames=5, size=(320, 192), seed=3, scene="long"
    )
    ref = _cli("extract-matches", scene, "--out", tmp_path / "ref", "-j", "1")
    assert ref.wait() == 0, ref.stderr.read()
    out = tmp_path / "chunked"
    # -j 1 as the reference: BLAS rounds the ratios differently with another thread count.
    run = _cli("extract-matches", scene, "--out", out, "-j", "1", "--chunk-frames", "2")
    assert run.wait() == 0, run.stderr.read()
    assert "1 done" in run.stdout.read()
    _assert_same(tmp_path / "ref" / "long" / "matches.h5", out / "long" / "matches.h5")
    assert not (out / "long" / "matches.chunks").exists()
    report = json.loads((out / "extract_matches_report.json").read_text())
    assert [
        (r["status"], r["stats"]["chunks"], r["stats"]["frames"]) for r in report["scenes"]
    ] == [("done", 3, 5)]
    with h5py.File(out / "long" / "matches.h5") as f:
        # frames 0-3 look one ahead, 1->2 and 3->4 too; 0-2 two ahead, 0->2, 1->3 and 2->4
        # across the borders (temporal_window 2)
        assert all(f"{fr}/temporal" in f for fr in list(f)[:4])
        assert [f"{fr}/temporal2" in f for fr in list(f)] == [True] * 3 + [False] * 2
    # A chunk left over from an interrupted run is reused, a missing one redone, then merged.
    again = tmp_path / "again"
    from sfm_pseudo.cache import chunk_path
    from sfm_pseudo.config import ExtractConfig
    from sfm_pseudo.extract_matches import extract_matches

    for k in (0, 2):
        extract_matches(scene, again, ExtractConfig(), chunk=(k, 2))
    rerun = _cli("extract-matches", scene, "--out", again, "-j", "1", "--chunk-frames", "2")
    assert rerun.wait() == 0, rerun.stderr.read()
    _assert_same(tmp_path / "ref" / "long" / "matches.h5", again / "long" / "matches.h5")
    assert not chunk_path(again, "long", 0).exists()


def _sleeper(manifest):
    """A stand-in stage that writes its pid beside the manifest, then takes a minute."""
    from pathlib import Path

    Path(str(manifest) + ".pid").write_text(str(os.getpid()))
    time.sleep(60)
    return "done", Path(manifest), {}


def test_a_killed_run_takes_its_scenes_with_it(tmp_path):
    """kill -9 of the command alone (not its process group): the scene's process must end too,
    not finish later and install its cache during the rerun."""
    scene = tmp_path / "slow.json"
    scene.write_text("{}")
    code = (
        f"import sys; sys.path[:0] = [{str(REPO)!r}, {str(REPO / 'tests')!r}]\n"
        "from test_scale_out import _sleeper\nfrom sfm_pseudo.parallel import run_scenes\n"
        f"run_scenes(_sleeper, [{str(scene)!r}], jobs=1, progress=False)\n"
    )
    run = subprocess.Popen([sys.executable, "-c", code])
    pid_file = tmp_path / "slow.json.pid"
    deadline = time.time() + 60
    while time.time() < deadline and not pid_file.exists():
        time.sleep(0.1)
    child = int(pid_file.read_text())
    os.kill(run.pid, signal.SIGKILL)
    run.wait()
    deadline = time.time() + 10
    while time.time() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        time.sleep(0.2)
    else:
        os.kill(child, signal.SIGKILL)
        pytest.fail("the scene's process outlived the killed run")
