"""Shared fixtures: synthetic scenes rendered once per session, and the real DDAD sample."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from sfm_pseudo.synthetic import make_synthetic

REPO = Path(__file__).resolve().parents[1]
GOLDEN = Path(__file__).resolve().parent / "golden"


def small_model():
    """The training tests' network: 96x64, ResNet-18 encoders, one CVT block (a ModelConfig)."""
    from depth_train.networks import ModelConfig

    return ModelConfig(
        height=64, width=96, cvt_depth=1, max_depth=100, encoder_depth=18, pose_encoder_depth=18
    )


def pretrain(scene: Path, pseudo: Path, run: Path, **fields) -> list:
    """Pretrain small_model() on a scene's pseudo depths with the track loss (weight 10), lr 4e-4
    decayed x0.1 after 50 steps, and `fields` of TrainConfig: the loss history (checkpoints in
    run)."""
    from depth_train.config import TrainConfig
    from depth_train.train import Trainer

    cfg = TrainConfig(
        stage="pretrain", lr=4e-4, lr_step=50, model=small_model(), track_weight=10.0, **fields
    )
    return Trainer(cfg, [scene], pseudo_dir=pseudo, run=run).train(progress=False)


# The thread pools that read their size from the environment when their library loads
POOLS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM")


def pytest_configure(config):
    """Under pytest-xdist (setup.cfg's `-n auto`), share the cores among the workers, rather than
    each worker's torch, OpenBLAS and OpenCV starting a thread per core of the machine: pools of
    spinning threads on oversubscribed cores cost 10-15% of the suite's time. The run's own
    process sets the sizes before its workers start (they load numpy and OpenCV before this
    hook runs in them); a size already in the environment is kept."""
    tx = getattr(config.option, "tx", None) or []
    if not os.environ.get("PYTEST_XDIST_WORKER") and len(tx) > 1:
        for var in POOLS:
            os.environ.setdefault(var, str(max(1, (os.cpu_count() or 1) // len(tx))))
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
    if workers > 1:
        import torch

        torch.set_num_threads(max(1, (os.cpu_count() or 1) // workers))


# The modules that take longest start first, longest first, so that no worker is left with one
# of them at the end while the other idles. The rest keep their order: setup.cfg turns off
# xdist's reordering by number of tests, which sends a long module of few tests last. Each
# worker takes the next module as it gets free. (Measured with `pytest --durations=0`, summed
# per file.)
SLOW_FIRST = (
    "test_train_convergence.py",  # `pytest -m slow` only
    "test_train.py",
    "test_scale_out.py",
    "test_train_runs.py",
    "test_lens_pipeline.py",
    "test_distributed.py",
    "test_networks.py",
    "test_triangulate.py",
    "test_run.py",
    "test_bad_input.py",
    "test_hostile_runs.py",
    "test_basin.py",
)


def pytest_collection_modifyitems(items):
    rank = {name: k for k, name in enumerate(SLOW_FIRST)}
    # stable: the rest keep their order
    items.sort(key=lambda item: rank.get(item.path.name, len(SLOW_FIRST)))


def realdata_root() -> Path:
    """The DDAD sample: $SFM_PSEUDO_REALDATA, else ../shared/realdata beside the repository."""
    return Path(os.environ.get("SFM_PSEUDO_REALDATA", REPO.parent / "shared" / "realdata"))


@pytest.fixture(scope="session")
def realdata() -> Path:
    root = realdata_root() / "ddad_dgp_testscene"
    if not root.is_dir():
        pytest.skip(
            f"real DDAD sample not found at {root} (set SFM_PSEUDO_REALDATA to the folder "
            "holding ddad_dgp_testscene)"
        )
    return root


def made_once(tmp_path_factory, name: str, make) -> Path:
    """The folder `name` that `make(folder)` fills, made once per test run: under pytest-xdist
    the first worker makes it in the run's common temporary folder and the others wait for it
    (a rendered scene takes 20 s); tests must treat it as read-only."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # shared by this run's workers
    folder, done = root / name, root / f"{name}.done"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, also if `make` raises
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)
            make(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session")
def pair_scene(tmp_path_factory) -> Path:
    """The golden two-camera scene: manifest path (seed 0, 2 frames, 640x384)."""
    folder = made_once(
        tmp_path_factory,
        "pair",
        lambda d: make_synthetic(d, cameras=2, frames=2, size=(640, 384), seed=0),
    )
    return folder / "manifest.json"


@pytest.fixture(scope="session")
def surround_scene(tmp_path_factory) -> Path:
    """The six-camera surround scene: manifest path (seed 0, 3 frames, 640x384)."""
    folder = made_once(
        tmp_path_factory,
        "surround",
        lambda d: make_synthetic(d, cameras=6, frames=3, size=(640, 384), seed=0),
    )
    return folder / "manifest.json"


@pytest.fixture(scope="session")
def surround_pseudo(surround_scene, tmp_path_factory) -> Path:
    """extract-matches + triangulate (defaults) of the surround scene: the output folder."""
    from sfm_pseudo.extract_matches import extract_matches
    from sfm_pseudo.triangulate import triangulate

    def make(out):
        extract_matches(surround_scene, out)
        triangulate(surround_scene, out)

    return made_once(tmp_path_factory, "surround_pseudo", make)


def write_variant(manifest: Path, tmp: Path, edit, name: str = "variant.json") -> Path:
    """Copy a manifest with `edit(doc)` applied; image_root points back at the original scene."""
    doc = json.loads(manifest.read_text())
    doc["image_root"] = str(manifest.parent.resolve())
    edit(doc)
    out = tmp / name
    out.write_text(json.dumps(doc))
    return out


def shared_folder(name: str) -> Path:
    """A folder of the shared real data beside DDAD's (skips the test when it is absent)."""
    root = realdata_root() / name
    if not root.is_dir():
        pytest.skip(
            f"{name} not found at {root} (set SFM_PSEUDO_REALDATA to the folder holding it)"
        )
    return root


@contextlib.contextmanager
def small_tmpfs(path: Path, options: str):
    """A tmpfs mounted at `path` (created) with mount options such as "size=96k" or
    "ro,size=64k", unmounted after; skips the test where mounting needs a root it lacks."""
    path.mkdir(parents=True, exist_ok=True)
    mount = ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)]
    if subprocess.run(mount, capture_output=True).returncode:
        pytest.skip(f"cannot mount a tmpfs ({options}) here (needs root)")
    try:
        yield path
    finally:
        subprocess.run(["umount", str(path)])
