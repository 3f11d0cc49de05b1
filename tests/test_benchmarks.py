"""The benchmark scripts are not run by the suite (they take minutes), but they must stay
runnable: each one imports and answers --help under the interpreter that runs the tests.

All of them answer in one fresh interpreter (torch, cv2 and scipy are imported once, not ten
times), each run as `python benchmarks/<script> --help` runs it: as __main__, with its own
folder first on sys.path."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import REPO

SCRIPTS = sorted((REPO / "benchmarks").glob("bench_*.py"))

# Runs each script given on the command line with --help; prints {script: [exit code, stdout,
# error]}.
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
    proc = subprocess.run(
        [sys.executable, "-c", _RUNNER, *map(str, SCRIPTS)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.splitlines()[-1])


@pytest.mark.parametrize("script", SCRIPTS, ids=[s.stem for s in SCRIPTS])
def test_benchmark_answers_help(script, answers):
    code, out, error = answers[str(script)]
    assert code == 0, error or out[-2000:]
    assert "usage:" in out


def test_tee_markdown_prints_and_writes_the_stamped_record(tmp_path, capsys):
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        from common import tee_markdown
    finally:
        sys.path.remove(str(REPO / "benchmarks"))
    with tee_markdown(tmp_path / "r.md", "A table"):
        print("a | b\n1 | 2")
    assert "a | b\n1 | 2" in capsys.readouterr().out
    text = (tmp_path / "r.md").read_text()
    assert text.startswith("# A table\n") and "Machine:" in text
    assert "```\na | b\n1 | 2\n```" in text
    with tee_markdown(None, "nothing written"):
        print("only printed")
    assert capsys.readouterr().out == "only printed\n"
