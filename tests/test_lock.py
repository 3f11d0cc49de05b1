"""One run per output folder: a live owner is refused with a clear message, a stale lock is taken."""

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
    (folder / LOCK_NAME).write_text(json.dumps({"pid": pid, "host": host or socket.gethostname(),
                                                "stage": "extract-matches", "started": "then"}))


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
