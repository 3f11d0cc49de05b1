"""Golden files: compare a computed summary with tests/golden/<name>.json.

Regenerate deliberately with SFM_PSEUDO_UPDATE_GOLDEN=1 (see tests/golden/README.md) and say
why in the commit message.
"""

from __future__ import annotations

import json
import os

import numpy as np

from conftest import GOLDEN


def check_golden(name: str, summary: dict, tolerances: dict[str, float]) -> None:
    """Assert summary == golden within tolerances (absolute, keyed by top-level field)."""
    path = GOLDEN / f"{name}.json"
    if os.environ.get("SFM_PSEUDO_UPDATE_GOLDEN") == "1":
        path.write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    golden = json.loads(path.read_text())
    assert sorted(golden) == sorted(summary), f"{path}: fields differ"
    for key, want in golden.items():
        got = summary[key]
        tol = tolerances.get(key, 0.0)
        if _numeric(want):
            np.testing.assert_allclose(
                np.asarray(got, float),
                np.asarray(want, float),
                atol=tol,
                rtol=0,
                err_msg=f"{path}: {key}",
            )
        else:
            assert got == want, f"{path}: {key}: {got!r} != {want!r}"


def _numeric(x) -> bool:
    if isinstance(x, bool):
        return False
    if isinstance(x, (int, float)):
        return True
    return isinstance(x, list) and len(x) > 0 and all(_numeric(v) for v in x)
