"""Data-parallel training under torchrun (gloo, 2 CPU processes) against one process with the
same global batch: the same loss curve, within tolerance; rank 0 alone writes the run folder.

(Not the weights: batch-norm statistics are per process, and Adam's first steps are close to
sign descent, so tiny gradient differences give lr-sized weight differences; the curves agree
to 0.1% over two epochs and drift apart slowly after that, 1% by the third.)"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from depth_train.config import TrainConfig
from depth_train.train import Trainer
from sfm_pseudo.errors import InputError
from sfm_pseudo.synthetic import make_synthetic

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def two_targets(tmp_path_factory) -> Path:
    """Six cameras, 4 frames: frames 1 and 2 have both temporal neighbours (2 samples)."""
    return make_synthetic(
        tmp_path_factory.mktemp("ddp"), cameras=6, frames=4, size=(192, 128), seed=1
    )


def _train(scene: Path, run: Path, processes: int) -> subprocess.CompletedProcess:
    # ResNet-18 encoders: only the data split matters here. A start at 10 m, not the recipe's
    # fraction of a metre, whose warps leave the neighbours' images (a spatial loss of 0 to
    # compare).
    small = run.parent / "resnet18.json"
    small.write_text(
        json.dumps(
            {
                "save_every": 2,
                "model": {"encoder_depth": 18, "pose_encoder_depth": 18, "init_depth": 10.0},
            }
        )
    )
    args = [
        "train",
        "--stage",
        "finetune",
        "--manifests",
        str(scene),
        "--run",
        str(run),
        "--epochs",
        "2",
        "--batch-size",
        "2",
        "--size",
        "96x64",
        "--set",
        "model.cvt_depth=1",
        "--lr",
        "1e-3",
        "--config",
        str(small),
    ]
    launcher = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        f"--nproc_per_node={processes}",
    ]
    # "--": torchrun would otherwise take train's --run for its own --run-path.
    cmd = (launcher + ["--"] if processes > 1 else [sys.executable]) + [str(REPO / "cli.py"), *args]
    # One thread per process in both runs, so that only the data split differs.
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "GLOO_SOCKET_IFNAME": "lo",
        "MASTER_ADDR": "127.0.0.1",
    }
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300, cwd=REPO)


def test_two_gloo_processes_follow_the_single_process_loss_curve(two_targets, tmp_path):
    runs = {}
    for n in (1, 2):
        runs[n] = tmp_path / f"np{n}"
        proc = _train(two_targets, runs[n], n)
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert proc.stdout.count("train finetune: 2 epochs") == 1  # rank 0 reports, once
    curves = {n: json.loads((runs[n] / "history.json").read_text()) for n in runs}
    assert [r["epoch"] for r in curves[2]] == [1, 2]
    for a, b in zip(curves[1], curves[2]):
        assert a["spatial"] > 0.01  # the comparison is not of zeros
        for key in ("total", "temporal", "spatial"):
            # Batch-norm statistics are per process (6 images, not 12): close, not equal.
            assert b[key] == pytest.approx(a[key], rel=0.01), (key, a, b)
    assert curves[1][-1]["total"] < curves[1][0]["total"]  # it trained
    assert sorted(p.name for p in (runs[2] / "checkpoints").iterdir()) == sorted(
        p.name for p in (runs[1] / "checkpoints").iterdir()
    )


def test_sync_batch_norm_is_refused_on_the_cpu(two_targets, tmp_path):
    from depth_train.networks import ModelConfig

    cfg = TrainConfig(
        stage="finetune",
        epochs=1,
        sync_bn=True,
        model=ModelConfig(
            height=64, width=96, cvt_depth=1, encoder_depth=18, pose_encoder_depth=18
        ),
    )
    with pytest.raises(InputError, match="CUDA"):
        Trainer(cfg, [two_targets], pseudo_dir=None, run=tmp_path)
