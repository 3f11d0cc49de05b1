"""SurroundDataset: sample contents against the manifest and the caches, workers, augmentation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from depth_train.data import DataConfig, SurroundDataset
from depth_train.losses import sparse_depth_loss
from sfm_pseudo.manifest import load_manifest


def test_sample_contents(surround_scene, surround_pseudo):
    ds = SurroundDataset([surround_scene], pseudo_dir=surround_pseudo, cfg=DataConfig(height=96, width=160))
    assert len(ds) == 1  # three frames: only the middle one has both temporal neighbours
    s = ds[0]
    assert s["images"].shape == s["prev"].shape == s["next"].shape == (6, 3, 96, 160)
    m = load_manifest(surround_scene)
    np.testing.assert_allclose(s["K"][0, 0, 0].item(), m.cameras[m.ring[0]].K[0, 0] / 4, rtol=1e-6)
    assert s["neighbours"][0].tolist() == [5, 1]
    np.testing.assert_allclose(s["nbr_from_cam"][0, 1].numpy(), m.cam_from_cam(m.frames[1], src=m.ring[0],
                                                                              dst=m.ring[1]), atol=1e-6)
    assert s["masks"].shape == (6, 1, 96, 160) and not s["masks"][3].all() and s["masks"][0].all()
    assert s["pseudo_weight"].sum(1).min() > 50


def test_rescaled_pseudo_points_match_the_gt_depth_at_training_size(surround_scene, surround_pseudo):
    """uv rescaled to 160x96 still lands where the dense GT (resized alike) has that depth."""
    import cv2

    ds = SurroundDataset([surround_scene], pseudo_dir=surround_pseudo, cfg=DataConfig(height=96, width=160))
    s = ds[0]
    m = load_manifest(surround_scene)
    for k, cam in enumerate(m.ring):
        gt = np.load(m.frames[1].depth[cam])
        small = torch.from_numpy(cv2.resize(gt, (160, 96), interpolation=cv2.INTER_NEAREST))[None, None]
        w = s["pseudo_weight"][k:k + 1] * (small[0, 0][s["pseudo_uv"][k, :, 1].round().long().clamp(0, 95),
                                                     s["pseudo_uv"][k, :, 0].round().long().clamp(0, 159)] > 0)
        err = sparse_depth_loss(small.float(), s["pseudo_uv"][k:k + 1], s["pseudo_depth"][k:k + 1], w)
        assert err / (s["pseudo_depth"][k][w[0] > 0].mean()) < 0.1, cam


def test_workers_and_augmentation(surround_scene, surround_pseudo):
    ds = SurroundDataset([surround_scene], pseudo_dir=surround_pseudo, cfg=DataConfig(height=64, width=96, augment=True))
    loader = torch.utils.data.DataLoader(ds, batch_size=1, num_workers=2)
    a = next(iter(loader))
    b = ds[0]
    torch.testing.assert_close(a["images"][0], b["images"])  # deterministic per sample, in any process
    plain = SurroundDataset([surround_scene], pseudo_dir=surround_pseudo, cfg=DataConfig(height=64, width=96))[0]
    ratio = (b["images"] + 1e-3) / (plain["images"] + 1e-3)
    assert not torch.allclose(b["images"], plain["images"])
    # The same colour change for every view: per-view mean ratios agree.
    per_view = ratio.mean((1, 2, 3))
    assert per_view.std() < 0.05 * per_view.mean()


def test_missing_cache_is_named(surround_scene, tmp_path):
    from sfm_pseudo.errors import CacheError

    with pytest.raises(CacheError, match="pseudo_depth.h5"):
        SurroundDataset([surround_scene], pseudo_dir=tmp_path)
