"""The docs' tables of config fields, generated from the config dataclasses (their defaults and
the Args sections of their docstrings), so that a field cannot be added, renamed or removed
without the docs following.

A doc holds a block per config:

    <!-- fields: sfm_pseudo.config.ExtractConfig -->
    ...the table...
    <!-- end of fields -->

and `python -m sfm_pseudo.docgen docs/pipeline.md docs/training.md` rewrites the tables
(`--check`: exit 1 where one is stale; tests/test_docs.py runs the check).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import re
import sys
from pathlib import Path

BLOCK = re.compile(r"(<!-- fields: ([\w.]+) -->\n)(.*?)(<!-- end of fields -->)", re.S)


def documented(cls) -> dict[str, str]:
    """{field: its meaning} from the Args section of `cls`'s docstring (one entry per field,
    `name: text` at 8 spaces, continued at 12)."""
    doc = cls.__doc__ or ""
    section = doc.split("\n    Args:\n", 1)[1] if "\n    Args:\n" in doc else ""
    out: dict[str, str] = {}
    name = None
    for line in section.splitlines():
        entry = re.match(r"^        (\w+): (.*)$", line)
        if entry:
            name = entry.group(1)
            out[name] = entry.group(2).strip()
        elif name and line.startswith("            "):
            out[name] += " " + line.strip()
        elif line.strip() and not line.startswith("        "):
            break
    return out


def rows(cfg, prefix: str = "") -> list[tuple[str, str, str]]:
    """(field, default, meaning) of every field of the dataclass instance `cfg`, nested configs
    expanded as prefix.field."""
    meaning = documented(type(cfg))
    out = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out += rows(value, f"{prefix}{f.name}.")
            continue
        shown = json.dumps(list(value) if isinstance(value, tuple) else value)
        out.append((prefix + f.name, shown, meaning.get(f.name, "")))
    return out


def table(qualname: str) -> str:
    """The markdown table of the config class `module.Class` (its default instance)."""
    module, _, name = qualname.rpartition(".")
    cls = getattr(importlib.import_module(module), name)
    lines = ["| field | default | meaning |", "|---|---|---|"]
    for field, default, meaning in rows(cls()):
        lines.append(f"| `{field}` | `{default}` | {meaning.replace('|', '/')} |")
    return "\n".join(lines) + "\n"


def render(text: str) -> str:
    """`text` with every fields block regenerated."""
    return BLOCK.sub(lambda m: m.group(1) + table(m.group(2)) + m.group(4), text)


def main(argv: list[str]) -> int:
    check = "--check" in argv
    stale = []
    for path in map(Path, (a for a in argv if a != "--check")):
        text = path.read_text()
        new = render(text)
        if new != text:
            stale.append(str(path))
            if not check:
                path.write_text(new)
    if check and stale:
        print(f"stale config tables in {', '.join(stale)}: run python -m sfm_pseudo.docgen")
    return 1 if check and stale else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
