"""Shared fixtures: synthetic scenes rendered once per session, and the real DDAD sample."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from sfm_pseudo.synthetic import make_synthetic

REPO = Path(__file__).resolve().parents[1]
GOLDEN = Path(__file__).resolve().parent / "golden"


def realdata_root() -> Path:
    """The DDAD sample: $SFM_PSEUDO_REALDATA, else ../shared/realdata beside the repository."""
    return Path(os.environ.get("SFM_PSEUDO_REALDATA", REPO.parent / "shared" / "realdata"))


@pytest.fixture(scope="session")
def realdata() -> Path:
    root = realdata_root() / "ddad_dgp_testscene"
    if not root.is_dir():
        pytest.skip(f"real DDAD sample not found at {root} (set SFM_PSEUDO_REALDATA to the folder "
                    "holding ddad_dgp_testscene)")
    return root


@pytest.fixture(scope="session")
def pair_scene(tmp_path_factory) -> Path:
    """The golden two-camera scene: manifest path (seed 0, 2 frames, 640x384)."""
    return make_synthetic(tmp_path_factory.mktemp("pair"), cameras=2, frames=2, size=(640, 384), seed=0)


@pytest.fixture(scope="session")
def surround_scene(tmp_path_factory) -> Path:
    """The six-camera surround scene: manifest path (seed 0, 3 frames, 640x384)."""
    return make_synthetic(tmp_path_factory.mktemp("surround"), cameras=6, frames=3, size=(640, 384), seed=0)


@pytest.fixture(scope="session")
def surround_pseudo(surround_scene, tmp_path_factory) -> Path:
    """extract-matches + triangulate (defaults) of the surround scene: the output folder."""
    from sfm_pseudo.extract_matches import extract_matches
    from sfm_pseudo.triangulate import triangulate

    out = tmp_path_factory.mktemp("surround_pseudo")
    extract_matches(surround_scene, out)
    triangulate(surround_scene, out)
    return out


def write_variant(manifest: Path, tmp: Path, edit, name: str = "variant.json") -> Path:
    """Copy a manifest with `edit(doc)` applied; image_root points back at the original scene."""
    doc = json.loads(manifest.read_text())
    doc["image_root"] = str(manifest.parent.resolve())
    edit(doc)
    out = tmp / name
    out.write_text(json.dumps(doc))
    return out
