"""What the benchmark scripts share: the machine's name, and results written as markdown that
says which command, commit and date produced them."""

from __future__ import annotations

import datetime as _dt
import os
import platform
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def machine() -> str:
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                   if ln.startswith("model name"))
    except (OSError, StopIteration):
        cpu = platform.processor() or platform.machine()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return f"{cpu}, {cores} cores, Python {platform.python_version()}"


def write_markdown(path: Path, title: str, body: str) -> Path:
    """path <- '# title', the command line that ran (this process's), the commit, the date and
    the machine, then body."""
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO).stdout
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True,
                           cwd=REPO).stdout.strip()
    script = Path(sys.argv[0]).resolve()
    command = " ".join([f"benchmarks/{script.name}" if script.parent == REPO / "benchmarks" else sys.argv[0],
                        *sys.argv[1:]])
    head = (f"# {title}\n\nWritten by `.venv/bin/python {command}` at commit {commit.strip()}"
            f"{' (with uncommitted changes)' if dirty else ''} on {_dt.date.today().isoformat()}.\n"
            f"Machine: {machine()}.\n\n")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(head + body.rstrip() + "\n")
    return path
