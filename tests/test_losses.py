"""Losses on a synthetic surround sample: minimal for the true depth and pose, larger under a
wrong scale; the spatial warp with GT depth reproduces the neighbour image in the overlap."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from depth_train.losses import (
    photometric_error,
    shape_depth_loss,
    smoothness_loss,
    sparse_depth_loss,
    spatial_loss,
    temporal_loss,
    warp,
)
from sfm_pseudo.gt import true_correspondences
from sfm_pseudo.images import read_image
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.synthetic import make_synthetic


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    return load_manifest(
        make_synthetic(
            tmp_path_factory.mktemp("loss"), cameras=6, frames=3, size=(320, 192), seed=2
        )
    )


def _img(frame, cam):
    return torch.from_numpy(read_image(frame.images[cam]).astype(np.float32) / 255).permute(
        2, 0, 1
    )[None]


def _depth(frame, cam):
    return torch.from_numpy(np.load(frame.depth[cam]))[None, None]


def _t(x):
    return torch.from_numpy(np.asarray(x, np.float32))[None]


def test_spatial_warp_with_gt_depth_reproduces_the_neighbour(sample):
    m, fr = sample, sample.frames[0]
    for src, dst in m.pairs():  # warp dst into src's view
        depth = _depth(fr, src)
        T = _t(m.cam_from_cam(fr, src=src, dst=dst))
        warped, valid = warp(_img(fr, dst), depth, _t(m.cameras[src].K), _t(m.cameras[dst].K), T)
        uv_i, _, vis = true_correspondences(
            m.cameras[src].K,
            m.cameras[dst].K,
            T[0].double().numpy(),
            depth[0, 0].numpy(),
            np.load(fr.depth[dst]),
        )
        seen = torch.zeros_like(valid)  # visible in both views (not occluded in dst)
        seen[0, 0, uv_i[vis, 1].astype(int), uv_i[vis, 0].astype(int)] = True
        err = photometric_error(warped, _img(fr, src))
        shifted = photometric_error(torch.roll(warped, 7, dims=-1), _img(fr, src))
        assert (valid & seen).float().mean() > 0.03, (src, dst)
        assert err[valid & seen].median() < 0.5 * shifted[valid & seen].median(), (src, dst)
        losses = [
            spatial_loss(
                _img(fr, src),
                *warp(_img(fr, dst), depth * s, _t(m.cameras[src].K), _t(m.cameras[dst].K), T),
                mask=depth > 0,
            )
            for s in (1.0, 1.5, 0.6)
        ]
        assert losses[0] < losses[1] and losses[0] < losses[2], (src, dst, losses)


def test_temporal_loss_is_lowest_at_the_true_scale(sample):
    m = sample
    prev, cur, nxt = m.frames
    for cam in ("CAM_FRONT_LEFT", "CAM_BACK_RIGHT"):
        c = m.cameras[cam]
        K = _t(c.K)
        depth = _depth(cur, cam)
        poses = [
            _t(np.linalg.inv(f.world_from_camera(c)) @ cur.world_from_camera(c))
            for f in (prev, nxt)
        ]
        sources = [_img(f, cam) for f in (prev, nxt)]

        def loss(scale):
            warped = [warp(s, depth * scale, K, K, T)[0] for s, T in zip(sources, poses)]
            return temporal_loss(_img(cur, cam), warped, sources, mask=depth > 0)

        l_true, l_big, l_small = loss(1.0), loss(1.4), loss(0.7)
        assert l_true < l_big and l_true < l_small, (cam, l_true, l_big, l_small)


def test_sparse_depth_loss_is_zero_at_gt_and_grows_with_scale(sample):
    fr = sample.frames[0]
    depth = _depth(fr, "CAM_FRONT")
    rng = np.random.default_rng(0)
    v, u = np.nonzero(depth[0, 0].numpy() > 0)
    pick = rng.choice(len(u), 200, replace=False)
    uv = torch.tensor(np.stack([u[pick], v[pick]], 1), dtype=torch.float32)[None]
    target = depth[0, 0][v[pick], u[pick]][None]
    assert sparse_depth_loss(depth, uv, target) < 1e-5
    l2 = sparse_depth_loss(depth * 1.2, uv, target)
    np.testing.assert_allclose(l2.item(), 0.2 * target.mean().item(), rtol=1e-4)
    weight = torch.zeros_like(target)
    weight[0, :10] = 1
    np.testing.assert_allclose(
        sparse_depth_loss(depth * 1.2, uv, target, weight).item(),
        0.2 * target[0, :10].mean().item(),
        rtol=1e-4,
    )


def test_shape_depth_loss_ignores_each_images_scale(sample):
    """Zero at the truth and at the truth times any scale per image; a shape error costs the
    same at either scale."""
    fr = sample.frames[0]
    depth = torch.cat([_depth(fr, "CAM_FRONT"), _depth(fr, "CAM_BACK")])
    rng = np.random.default_rng(0)
    uv, target = [], []
    for d in depth[:, 0].numpy():
        v, u = np.nonzero(d > 0)
        pick = rng.choice(len(u), 100, replace=False)
        uv.append(np.stack([u[pick], v[pick]], 1))
        target.append(d[v[pick], u[pick]])
    uv, target = torch.tensor(np.stack(uv), dtype=torch.float32), torch.tensor(np.stack(target))
    scales = torch.tensor([1.3, 0.6]).view(2, 1, 1, 1)
    assert shape_depth_loss(depth, uv, target) < 1e-5
    assert shape_depth_loss(depth * scales, uv, target) < 1e-5
    assert sparse_depth_loss(depth * scales, uv, target) > 0.5  # the metric term sees the scale
    warped = depth**1.1  # far points stretched more than near ones: a shape error
    lost = shape_depth_loss(warped, uv, target)
    assert lost > 0.01
    np.testing.assert_allclose(
        shape_depth_loss(warped * scales, uv, target).item(), lost.item(), rtol=1e-4
    )


def test_shape_depth_loss_hand_computed():
    """Two points of one image, log ratios 0 and log 2 around their mean log(2)/2: each off by
    log(2)/2; with weights 3 and 1 the mean is log(2)/4 and the offsets 1/4 and 3/4 of log 2,
    weighted mean (3 x 1/4 + 1 x 3/4) / 4 x log 2 = 3/8 log 2. Padding (weight 0) is left out."""
    depth = torch.tensor([[2.0, 4.0, 9.0]]).expand(2, 3)[None, None]  # (1, 1, 2, 3), rows alike
    uv = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])
    target = torch.tensor([[2.0, 2.0, 1.0]])
    np.testing.assert_allclose(
        shape_depth_loss(depth, uv, target, torch.tensor([[1.0, 1.0, 0.0]])).item(),
        np.log(2) / 2,
        rtol=1e-5,
    )
    np.testing.assert_allclose(
        shape_depth_loss(depth, uv, target, torch.tensor([[3.0, 1.0, 0.0]])).item(),
        3 / 8 * np.log(2),
        rtol=1e-5,
    )


def test_shape_depth_loss_gradcheck():
    depth = (torch.rand(2, 1, 4, 5, dtype=torch.float64) + 1).requires_grad_()
    uv = torch.tensor([[[0.5, 0.5], [2.2, 1.7], [3.6, 2.9]]] * 2, dtype=torch.float64)
    target = torch.rand(2, 3, dtype=torch.float64) + 1
    assert torch.autograd.gradcheck(lambda d: shape_depth_loss(d, uv, target), (depth,))


def test_smoothness_is_zero_for_flat_disparity_and_edge_aware():
    img = torch.zeros(1, 3, 16, 16)
    assert smoothness_loss(torch.full((1, 1, 16, 16), 0.3), img) == 0
    step = torch.zeros(1, 1, 16, 16)
    step[..., 8:] = 1.0
    step += 0.1
    edge = torch.zeros(1, 3, 16, 16)
    edge[..., 8:] = 1.0  # an image edge where the disparity jumps
    assert smoothness_loss(step, edge) < smoothness_loss(step, img)
    assert smoothness_loss(step, img, scale=1) == pytest.approx(
        smoothness_loss(step, img).item() / 2
    )


def test_automask_ignores_pixels_a_static_source_explains():
    target = torch.rand(1, 3, 8, 8)
    static = target.clone()  # the source did not move: the unwarped image already fits
    assert temporal_loss(target, [torch.rand(1, 3, 8, 8)], [static]) == 0


def test_velocity_loss_reference_and_the_datasets_travel(sample, tmp_path):
    from depth_train.data import DataConfig, SurroundDataset
    from depth_train.losses import velocity_loss

    poses = torch.eye(4).repeat(2, 4, 1, 1)
    poses[:, :, :3, 3] = torch.tensor([3.0, 4.0, 0.0])  # 5 m
    travel = torch.tensor([[5.0, 4.0, 7.0, float("nan")], [5.0, 5.0, 5.0, 5.0]])
    assert float(velocity_loss(poses, travel)) == pytest.approx((0 + 1 + 2 + 0 + 0 + 0 + 0) / 7)
    assert float(velocity_loss(poses, torch.full((2, 4), float("nan")))) == 0.0
    # The dataset's travel is the distance between the camera centres in the world poses, and
    # the true relative pose (source_from_target) has exactly that translation norm.
    ds = SurroundDataset([sample.file], cfg=DataConfig(height=64, width=96))
    item = ds[0]
    for k, other in enumerate((sample.frames[0], sample.frames[2])):
        for n, name in enumerate(sample.ring):
            cam = sample.cameras[name]
            rel = np.linalg.inv(other.world_from_camera(cam)) @ sample.frames[1].world_from_camera(
                cam
            )
            assert float(item["travel"][k, n]) == pytest.approx(
                np.linalg.norm(rel[:3, 3]), rel=1e-5
            )
    assert float(item["travel"].min()) > 0.1


def test_scale_and_translation_ratios_reference():
    from depth_train.losses import scale_ratio, translation_ratio

    depth = torch.full((1, 1, 8, 8), 20.0)
    uv = torch.tensor([[[1.0, 1.0], [5.0, 3.0], [2.0, 6.0], [0.0, 0.0]]])
    target = torch.tensor([[10.0, 10.0, 5.0, 0.0]])
    weight = torch.tensor([[1.0, 1.0, 1.0, 0.0]])  # the last is padding
    assert scale_ratio(depth, uv, target, weight).item() == pytest.approx(2.0)  # median of 2, 2, 4
    assert torch.isnan(scale_ratio(depth, uv, target, torch.zeros_like(weight)))
    poses = torch.eye(4).repeat(3, 1, 1)
    poses[:, 0, 3] = torch.tensor([0.5, 1.0, 3.0])
    travel = torch.tensor([1.0, 2.0, float("nan")])
    assert translation_ratio(poses, travel).item() == pytest.approx(0.5)
    assert torch.isnan(translation_ratio(poses, torch.full((3,), float("nan"))))


def test_spatial_norms_by_hand_and_the_recipes_degenerate_minimum():
    """A constant error e on the valid pixels: the recipe's mean over all pixels is e x the valid
    fraction, so a depth that moves points out of the overlap lowers it; the valid-pixel mean
    stays e whatever the overlap."""
    target = torch.zeros(2, 3, 8, 10)
    warped = torch.full_like(target, 0.5)  # L1 0.5; flat images: SSIM = c1 / (0.5^2 + c1)
    c1 = 0.01**2
    e = 0.85 * (1 - c1 / (0.25 + c1)) / 2 + 0.15 * 0.5
    wide, narrow = (
        torch.zeros(2, 1, 8, 10, dtype=torch.bool),
        torch.zeros(2, 1, 8, 10, dtype=torch.bool),
    )
    wide[:, :, :, :6], narrow[:, :, :, :2] = True, True
    narrow[1] = False  # the second image's points all left the overlap: it has no valid pixel
    assert float(spatial_loss(target, warped, wide)) == pytest.approx(e * 0.6)
    # lower: the degenerate way
    assert float(spatial_loss(target, warped, narrow)) == pytest.approx(e * 0.2 / 2)
    assert float(spatial_loss(target, warped, wide, norm="valid")) == pytest.approx(e)
    # An image without valid pixels is left out of the mean (adding it as 0 would reward leaving).
    assert float(spatial_loss(target, warped, narrow, norm="valid")) == pytest.approx(e)
    assert float(spatial_loss(target, warped, torch.zeros_like(wide), norm="valid")) == 0
    with pytest.raises(ValueError, match="spatial norm"):
        spatial_loss(target, warped, wide, norm="overlap")


def test_track_loss_reference_and_its_wide_basin():
    """One point at 10 m on the optical axis of a camera with f = 100 px, seen 1 m nearer at
    the source (t = (0, 0, -1)): by hand, and smooth in the translation (no plateau)."""
    from depth_train.losses import track_loss

    K = torch.tensor([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])[None]
    uv = torch.tensor([[[50.0, 40.0], [70.0, 40.0]]])  # the centre and 20 px right of it
    depth = torch.tensor([[10.0, 10.0]])
    truth = torch.eye(4)[None].clone()
    truth[0, 2, 3] = -1.0
    # At the source: the centre stays; the other point at x = 2 m, z = 9 m -> 50 + 100 x 2 / 9.
    target = torch.tensor([[[50.0, 40.0], [50 + 200 / 9, 40.0]]])
    weight = torch.ones(1, 2)
    assert float(track_loss(uv, depth, K, truth, target, weight, width=100)) == pytest.approx(
        0, abs=1e-5
    )
    still = track_loss(uv, depth, K, torch.eye(4)[None], target, weight, width=100)
    # one point off by 2.2 px
    assert float(still) == pytest.approx((200 / 9 - 20) / 2 / 100, rel=1e-4)
    losses = []
    for s in (0.0, 0.25, 0.5, 0.75, 1.0, 1.5):
        T = truth.clone()
        T[0, 2, 3] = -s
        losses.append(float(track_loss(uv, depth, K, T, target, weight, width=100)))
    # one basin
    assert all(a > b for a, b in zip(losses[:4], losses[1:5])) and losses[5] > losses[4]
    # Differentiable in the pose (the pose network's only signal from it).
    T = truth.clone().requires_grad_(True)
    track_loss(uv, depth, K, T + 0.1, target, weight, width=100).backward()
    assert T.grad.abs().sum() > 0
    # no correspondence
    assert float(track_loss(uv, depth, K, truth, target, torch.zeros(1, 2), width=100)) == 0
