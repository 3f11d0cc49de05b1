"""`sfm-pseudo predict`: depth maps and point clouds of a user's frames, the same depths as
`evaluate` (issue 32)."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from test_hostile import _refused

from cli import main
from conftest import small_model
from depth_train.checkpoints import model_from_checkpoint
from depth_train.evaluate import predict
from sfm_pseudo.manifest import load_manifest


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """An untrained network that starts at street depths (10 m): what is tested here is the
    verb, not the training."""
    from depth_train.config import TrainConfig
    from depth_train.networks import SurroundDepthModel

    torch.manual_seed(0)
    cfg = dataclasses.replace(small_model(), init_depth=10.0)
    path = tmp_path_factory.mktemp("ckpt") / "model.pt"
    torch.save(
        {
            "model": SurroundDepthModel(cfg).state_dict(),
            "epoch": 1,
            "config": TrainConfig(stage="pretrain", model=cfg).to_dict(),
        },
        path,
    )
    return path


def _read_ply(path):
    data = path.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    count = int(
        next(ln for ln in head.decode().splitlines() if ln.startswith("element vertex")).split()[-1]
    )
    vertex = np.frombuffer(
        body,
        dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")],
        count=count,
    )
    assert len(body) == vertex.nbytes
    return np.stack([vertex["x"], vertex["y"], vertex["z"]], 1).astype(np.float64), vertex


def test_predict_writes_evaluates_depths_as_npy_png_and_a_point_cloud(
    surround_scene, checkpoint, tmp_path
):
    out = tmp_path / "pred"
    res = CliRunner().invoke(
        main,
        [
            "predict",
            str(surround_scene),
            "--checkpoint",
            str(checkpoint),
            "--out",
            # 3 frames: batches of 2 and 1
            str(out),
            "--ply",
            "--batch-size",
            "2",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "3 frames, 18 images" in res.output
    m = load_manifest(surround_scene)
    model = model_from_checkpoint(checkpoint)
    for frame in m.frames:
        expected = predict(model, m, frame)  # evaluate's depths, one frame at a time
        for k, name in enumerate(m.ring):
            depth = np.load(out / m.scene / frame.id / f"{name}.npy")
            cam = m.cameras[name]
            assert depth.dtype == np.float32 and depth.shape == (cam.height, cam.width)
            np.testing.assert_allclose(depth, expected[k], rtol=1e-4)
            png = cv2.imread(
                str(out / m.scene / frame.id / f"{name}_depth.png"), cv2.IMREAD_UNCHANGED
            )
            assert png.dtype == np.uint16 and np.abs(png / 256.0 - depth).max() <= 0.5 / 256 + 1e-6
            color = cv2.imread(str(out / m.scene / frame.id / f"{name}_color.png"))
            assert color.shape == (cam.height, cam.width, 3)
    # street depths
    assert 3 < np.median(np.load(out / m.scene / m.frames[0].id / f"{m.ring[0]}.npy")) < 30
    # The point cloud: each camera's points go back to pixels of its stride-4 grid, at their depth.
    frame = m.frames[0]
    points, vertex = _read_ply(out / m.scene / frame.id / "surround.ply")
    cam = m.cameras[m.ring[0]]
    depth = np.load(out / m.scene / frame.id / f"{m.ring[0]}.npy")
    grid = depth[::4, ::4]
    n0 = int(((grid > 0) & (grid < 80)).sum())
    cam_from_rig = np.linalg.inv(cam.rig_from_cam)
    X = points[:n0] @ cam_from_rig[:3, :3].T + cam_from_rig[:3, 3]
    uv = X[:, :2] / X[:, 2:] @ cam.K[:2, :2].T + cam.K[:2, 2]
    np.testing.assert_allclose(uv, np.round(uv / 4) * 4, atol=1e-2)
    u, v = np.round(uv).astype(int).T
    np.testing.assert_allclose(X[:, 2], depth[v, u], rtol=1e-5)
    image = cv2.cvtColor(cv2.imread(str(frame.images[m.ring[0]])), cv2.COLOR_BGR2RGB)
    assert np.array_equal(np.stack([vertex["r"], vertex["g"], vertex["b"]], 1)[:n0], image[v, u])
    report = json.loads((out / "predict_report.json").read_text())
    assert report["scenes"][m.scene]["images"] == 18


def test_predict_keeps_a_users_file_and_refuses_bad_input(surround_scene, checkpoint, tmp_path):
    m = load_manifest(surround_scene)
    out = tmp_path / "pred"
    mine = out / m.scene / m.frames[0].id / f"{m.ring[0]}.npy"
    mine.parent.mkdir(parents=True)
    np.save(mine, np.zeros(3))
    _refused(
        tmp_path,
        "predict",
        surround_scene,
        "--checkpoint",
        checkpoint,
        "--out",
        out,
        needle=mine.name,
    )
    _refused(
        tmp_path,
        "predict",
        surround_scene,
        "--checkpoint",
        checkpoint,
        "--out",
        out,
        "--device",
        "nope",
        needle="--device",
    )
    (tmp_path / "file").write_text("x")
    _refused(
        tmp_path,
        "predict",
        surround_scene,
        "--checkpoint",
        checkpoint,
        "--out",
        tmp_path / "file" / "o",
        needle="--out",
    )


def test_a_rig_of_another_size_than_the_network_is_refused(pair_scene, checkpoint, tmp_path):
    """A 2-camera manifest and a 6-view network: a RuntimeError traceback in the transformer."""
    _refused(
        tmp_path,
        "predict",
        pair_scene,
        "--checkpoint",
        checkpoint,
        "--out",
        tmp_path / "o",
        needle="model.num_views",
    )
    _refused(
        tmp_path,
        "evaluate",
        "--checkpoint",
        checkpoint,
        "--manifests",
        pair_scene,
        "--out",
        tmp_path / "e.json",
        needle="model.num_views",
    )
