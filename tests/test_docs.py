"""Docs that cannot drift (issue 51): every option a doc names exists, every `--set FIELD=`
names a config field, and every config field is in the docs.

An option exists when a command of `sfm-pseudo` (click), a benchmark script (argparse) or one
of the other tools the docs show (torchrun, ruff, pytest) takes it. docs/experiments.md logs
runs made with flags since retired; its table "flags of the logs below" declares them, and
only that file may name them.
"""

from __future__ import annotations

import dataclasses
import re
import sys

import click
import pytest

import cli
from conftest import REPO
from depth_train.config import TrainConfig
from sfm_pseudo.config import CalibrateConfig, EvalConfig, ExtractConfig, TriangulateConfig

DOCS = [
    REPO / "README.md",
    REPO / "benchmarks" / "README.md",
    *sorted((REPO / "docs").glob("*.md")),
]
OPTION = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)")
SET = re.compile(r"--set\s+`?([a-z_][a-z0-9_.]*)=")
# the other tools' flags the docs show: torchrun's, ruff's, pytest's (-n, --dist)
OTHER_TOOLS = {"--help", "--nproc_per_node", "--nproc", "--nnodes", "--node", "--rdzv"}
OTHER_TOOLS |= {"--run-path", "--dist", "--check", "--fix"}
CONFIGS = (ExtractConfig(), TriangulateConfig(), CalibrateConfig(), EvalConfig(), TrainConfig())


def _cli_options() -> set[str]:
    found: set[str] = set()

    def walk(cmd):
        for p in cmd.params:
            found.update(p.opts + p.secondary_opts)
        if isinstance(cmd, click.Group):
            for sub in cmd.commands.values():
                walk(sub)

    walk(cli.main)
    return found


def _benchmark_options() -> set[str]:
    return {
        o
        for f in (REPO / "benchmarks").rglob("*.py")
        for o in re.findall(r"""["'](--[a-z][a-z0-9-]*)["']""", f.read_text())
    }


def _retired() -> set[str]:
    text = (REPO / "docs" / "experiments.md").read_text()
    table = text.split("| flags of the logs below |", 1)[1].split("\n\n", 1)[0]
    return {o for line in table.splitlines() for o in OPTION.findall(line.split("|")[1])}


def _fields(cfg, prefix: str = "") -> set[str]:
    out = set()
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        out.add(prefix + f.name)
        if dataclasses.is_dataclass(value):
            out |= _fields(value, f"{prefix}{f.name}.")
    return out


def test_every_option_a_doc_names_exists():
    known = _cli_options() | _benchmark_options() | OTHER_TOOLS
    retired = _retired()
    assert "--twins-only" in retired  # the table is read
    wrong = [
        f"{doc.name}:{i}: {o}"
        for doc in DOCS
        for i, line in enumerate(doc.read_text().splitlines(), 1)
        for o in OPTION.findall(line)
        if o not in known and not (doc.name == "experiments.md" and o in retired)
    ]
    assert not wrong, "options that no command takes:\n" + "\n".join(wrong)


def test_every_set_field_a_doc_names_exists():
    fields = set().union(*(_fields(c) for c in CONFIGS))
    # the pipeline verbs reach the calibration's fields as calibration.<field>
    fields |= {f"calibration.{f}" for f in _fields(CalibrateConfig())}
    wrong = [
        f"{doc.name}: --set {path}="
        for doc in DOCS
        for path in SET.findall(doc.read_text().replace("\n", " "))
        if path not in fields
    ]
    assert not wrong, "fields that no config has:\n" + "\n".join(wrong)


def test_every_config_field_is_in_a_generated_table_that_is_current():
    """The field lists were copied by hand (58 names in docs/pipeline.md); now a table per config
    is generated from the dataclasses, and a field added or renamed without regenerating them
    fails here."""
    from sfm_pseudo import docgen

    docs = {
        p: p.read_text() for p in (REPO / "docs" / "pipeline.md", REPO / "docs" / "training.md")
    }
    for path, text in docs.items():
        assert docgen.render(text) == text, f"stale: python -m sfm_pseudo.docgen {path}"
    blocks = {name for text in docs.values() for name in docgen.BLOCK.findall(text)}
    tabled = {m[1].rsplit(".", 1)[1] for m in blocks}
    assert tabled == {type(c).__name__ for c in CONFIGS}
    for cfg in CONFIGS:  # every field has its meaning from the docstring
        assert all(meaning for _, _, meaning in docgen.rows(cfg)), type(cfg).__name__


def test_the_drift_test_sees_a_drifted_doc(tmp_path, monkeypatch):
    """The old formats.md named --temporal-window, which no command takes."""
    doc = tmp_path / "old.md"
    doc.write_text("one per later frame up to `--temporal-window` (default 2)")
    monkeypatch.setattr(sys.modules[__name__], "DOCS", [doc])
    with pytest.raises(AssertionError, match="--temporal-window"):
        test_every_option_a_doc_names_exists()
