"""One run per output folder: a live owner is refused with a clear message, a stale lock is
taken."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest
from click.testing import CliRunner

from cli import main
from sfm_pseudo.errors import InputError
from sfm_pseudo.lock import LOCK_NAME, output_lock


def _write_lock(folder, pid, host=None):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / LOCK_NAME).write_text(
        json.dumps(
            {
                "pid": pid,
                "host": host or socket.gethostname(),
                "stage": "extract-matches",
                "started": "then",
            }
        )
    )


def test_live_owner_is_refused(pair_scene, tmp_path):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        _write_lock(tmp_path, sleeper.pid)
        res = CliRunner().invoke(main, ["extract-matches", str(pair_scene), "--out", str(tmp_path)])
        assert res.exit_code == 2
        assert f"pid {sleeper.pid}" in res.output and "another sfm-pseudo run" in res.output
        assert not (tmp_path / "extract_matches_report.json").exists()
    finally:
        sleeper.kill()
        sleeper.wait()


def test_stale_lock_is_taken_over_and_released(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    _write_lock(tmp_path, dead.pid)
    with output_lock(tmp_path, "triangulate") as path:
        assert json.loads(path.read_text())["pid"] == os.getpid()
        with pytest.raises(InputError, match="another sfm-pseudo run"):
            with output_lock(tmp_path, "evaluate-pseudo"):
                pass
    assert not (tmp_path / LOCK_NAME).exists()


def test_lock_of_another_host_is_respected(tmp_path):
    _write_lock(tmp_path, 1, host="some-other-node")
    with pytest.raises(InputError, match="some-other-node"):
        with output_lock(tmp_path, "triangulate"):
            pass


def test_the_lock_appears_with_its_content(tmp_path):
    """Created by a hard link of a complete file: a second run can never read it empty (which
    it would take for stale, and remove) and creating it again fails."""
    from sfm_pseudo.lock import _create_with

    path = tmp_path / LOCK_NAME
    _create_with(path, {"pid": 1, "host": "h"})
    assert json.loads(path.read_text()) == {"pid": 1, "host": "h"}
    with pytest.raises(FileExistsError):
        _create_with(path, {"pid": 2, "host": "h"})
    assert json.loads(path.read_text())["pid"] == 1 and list(tmp_path.iterdir()) == [path]


def _hold(folder, ready, results):
    import time

    ready.wait()
    try:
        with output_lock(folder, "triangulate"):
            start = time.monotonic()
            time.sleep(0.3)
            results.put((os.getpid(), start, time.monotonic()))
    except InputError:
        results.put((os.getpid(), None, None))


def _assert_one_holder_at_a_time(ctx, folder, runs: int = 6) -> None:
    """Start `runs` processes that each take the lock for 0.3 s, all at once."""
    ready, results = ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=_hold, args=(folder, ready, results)) for _ in range(runs)]
    for p in procs:
        p.start()
    ready.set()
    got = [results.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(30)
    held = sorted((start, end) for _, start, end in got if start is not None)
    assert len(held) >= 1
    for (_, end), (start, _) in zip(held, held[1:]):
        assert start >= end  # one holder at a time
    assert not (folder / LOCK_NAME).exists()


def test_concurrent_runs_never_hold_the_lock_together(tmp_path):
    import multiprocessing as mp

    _assert_one_holder_at_a_time(mp.get_context("spawn"), tmp_path)


@pytest.mark.parametrize(
    "content", ['{"pid": "abc"}', "[1, 2]", "garbage", "", '{"pid": -5}', '{"pid": 7}']
)
def test_a_file_that_is_no_lock_of_ours_is_refused_and_kept(tmp_path, content):
    """Not JSON, or not an object with a positive pid and a host: a file this tool did not write
    (issue 31: it used to be deleted as a stale lock)."""
    (tmp_path / LOCK_NAME).write_text(content)
    with pytest.raises(InputError, match="not a lock file that sfm-pseudo wrote"):
        with output_lock(tmp_path, "triangulate"):
            pass
    assert (tmp_path / LOCK_NAME).read_text() == content


def test_runs_started_together_on_a_dead_owners_lock_hold_it_one_at_a_time(tmp_path, monkeypatch):
    """The takeover of a stale lock races: each run read the dead owner's lock, removed it, and one
    of them removed the other's new lock too (issue 31: both ran, 1 try in 10). The liveness check
    is slowed down here, in the forked runs too, so that the window is wide on every try."""
    import multiprocessing as mp
    import time

    from sfm_pseudo import lock

    alive = lock._alive
    monkeypatch.setattr(lock, "_alive", lambda pid: time.sleep(0.05) or alive(pid))

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    for _ in range(3):
        _write_lock(tmp_path, dead.pid)
        # fork: the runs keep the slow check
        _assert_one_holder_at_a_time(mp.get_context("fork"), tmp_path)


def test_a_lock_that_is_a_folder_is_a_clear_error(pair_scene, tmp_path):
    (tmp_path / LOCK_NAME).mkdir()
    res = CliRunner().invoke(main, ["triangulate", str(pair_scene), "--out", str(tmp_path)])
    assert (
        res.exit_code == 2
        and "is a folder, not a lock file" in res.output
        and "Traceback" not in res.output
    )
