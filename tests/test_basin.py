"""The losses' basin at the training resolution (160x96): with the recipe's normalisation the
spatial and temporal photometric losses are lowest within +-5% of the true depth and motion;
SSIM and the auto-masked minimum reprojection against hand-computed values."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from depth_train.data import network_input
from depth_train.losses import (
    photometric_error,
    spatial_loss,
    ssim_dissimilarity,
    temporal_loss,
    warp,
)
from sfm_pseudo.geometry import relative_pose, scale_intrinsics
from sfm_pseudo.manifest import load_manifest

W, H = 160, 96
SCALES = np.round(np.arange(0.8, 1.2001, 0.025), 3)


@pytest.fixture(scope="module")
def rig(surround_scene):
    """The six-camera street at 640x384 (the session's surround scene), read at the training
    size: images, GT depth, K."""
    m = load_manifest(surround_scene)
    cams = [m.cameras[c] for c in m.ring]

    def frame(t):
        imgs = torch.stack([network_input(m.frames[t].images[c.name], W, H) for c in cams])
        depth = torch.stack(
            [
                torch.from_numpy(
                    cv2.resize(
                        np.load(m.frames[t].depth[c.name]), (W, H), interpolation=cv2.INTER_NEAREST
                    )
                )[None]
                for c in cams
            ]
        )
        return imgs, depth

    K = torch.tensor(
        np.stack([scale_intrinsics(c.K, W / c.width, H / c.height) for c in cams]),
        dtype=torch.float32,
    )
    return m, cams, frame, K


def _argmin(losses: list[float]) -> float:
    return float(SCALES[int(np.argmin(losses))])


def test_spatial_loss_is_lowest_within_5_percent_of_the_true_depth(rig):
    m, cams, frame, K = rig
    imgs, depth = frame(1)
    index = {c.name: k for k, c in enumerate(cams)}
    pairs = [(index[a], index[b]) for a, b in m.pairs()] + [
        (index[b], index[a]) for a, b in m.pairs()
    ]
    T = torch.tensor(
        np.stack(
            [m.cam_from_cam(m.frames[1], src=cams[i].name, dst=cams[j].name) for i, j in pairs]
        ),
        dtype=torch.float32,
    )
    i, j = (torch.tensor(x) for x in zip(*pairs))

    def loss(s):
        warped, valid = warp(
            imgs[j],
            depth[i] * s,
            K[i],
            K[j],
            T,
            source_mask=torch.ones_like(depth[j], dtype=torch.bool),
        )
        return float(spatial_loss(imgs[i], warped, valid, depth[i] > 0))

    losses = [loss(s) for s in SCALES]
    assert 0.95 <= _argmin(losses) <= 1.05, dict(zip(SCALES, np.round(losses, 4)))
    assert max(losses[0], losses[-1]) > 1.2 * min(losses)  # a basin, not a plateau, at +-20%


def _temporal(rig, depth_scale: float, travel_scale: float) -> float:
    m, cams, frame, K = rig
    (prev, _), (cur, depth), (nxt, _) = frame(0), frame(1), frame(2)
    loss = 0.0
    for t, src in ((0, prev), (2, nxt)):
        T = np.stack(
            [
                relative_pose(m.frames[1].world_from_camera(c), m.frames[t].world_from_camera(c))
                for c in cams
            ]
        )
        T[:, :3, 3] *= travel_scale
        T = torch.tensor(T, dtype=torch.float32)
        warped = warp(src, depth * depth_scale, K, K, T, padding="border")[0]
        loss += float(temporal_loss(cur, [warped], [src], mask=depth > 0))
    return loss


def test_temporal_loss_is_lowest_within_5_percent_of_the_true_depth(rig):
    losses = [_temporal(rig, s, 1.0) for s in SCALES]
    assert 0.95 <= _argmin(losses) <= 1.05, dict(zip(SCALES, np.round(losses, 4)))


def test_temporal_loss_is_lowest_within_5_percent_of_the_true_travel(rig):
    losses = [_temporal(rig, 1.0, s) for s in SCALES]
    assert 0.95 <= _argmin(losses) <= 1.05, dict(zip(SCALES, np.round(losses, 4)))


def _flat(value: float, shape=(1, 3, 8, 8)) -> torch.Tensor:
    return torch.full(shape, value)


def _dissim_of_constants(a: float, b: float) -> float:
    """(1 - SSIM) / 2 of two constant images: no variance, so SSIM = (2ab + c1) / (a^2 + b^2 +
    c1)."""
    c1 = 0.01**2
    return (1 - (2 * a * b + c1) / (a * a + b * b + c1)) / 2


def test_ssim_of_constant_and_identical_images():
    # float32 window variances of a constant are ~1e-8, not 0: the structure term is 1 to ~1e-4
    torch.testing.assert_close(
        ssim_dissimilarity(_flat(0.2), _flat(0.6)),
        _flat(_dissim_of_constants(0.2, 0.6)),
        atol=1e-4,
        rtol=1e-3,
    )
    x = torch.rand(1, 3, 8, 8, generator=torch.Generator().manual_seed(0))
    assert float(ssim_dissimilarity(x, x).max()) < 1e-6
    # 0.85 SSIM + 0.15 L1
    torch.testing.assert_close(
        photometric_error(_flat(0.2), _flat(0.6)),
        torch.full((1, 1, 8, 8), 0.85 * _dissim_of_constants(0.2, 0.6) + 0.15 * 0.4),
        atol=1e-4,
        rtol=1e-3,
    )


def test_ssim_of_textured_images_by_hand():
    """SSIM's 3x3 window statistics at an interior pixel and at a corner (reflection padded),
    computed with numpy from the definition."""
    g = torch.Generator().manual_seed(1)
    x, y = torch.rand(1, 2, 6, 7, generator=g), torch.rand(1, 2, 6, 7, generator=g)
    got = ssim_dissimilarity(x, y)
    xp, yp = (
        np.pad(t[0].double().numpy(), ((0, 0), (1, 1), (1, 1)), mode="reflect") for t in (x, y)
    )
    c1, c2 = 0.01**2, 0.03**2
    for c, r, col in ((0, 3, 4), (1, 0, 0), (1, 5, 6)):
        # the window centred on (r, col)
        a, b = xp[c, r : r + 3, col : col + 3], yp[c, r : r + 3, col : col + 3]
        ma, mb = a.mean(), b.mean()
        va, vb, cov = (a * a).mean() - ma**2, (b * b).mean() - mb**2, (a * b).mean() - ma * mb
        ssim = (2 * ma * mb + c1) * (2 * cov + c2) / ((ma**2 + mb**2 + c1) * (va + vb + c2))
        assert float(got[0, c, r, col]) == pytest.approx(np.clip((1 - ssim) / 2, 0, 1), abs=1e-5)


def test_auto_masked_minimum_reprojection_by_hand():
    target = _flat(0.5)

    def err(v):
        return 0.85 * _dissim_of_constants(v, 0.5) + 0.15 * abs(v - 0.5)

    # (abs 5e-5: the float32 window variances of constants, see above.) The warped source fits
    # better than the unwarped one: its error counts.
    assert float(temporal_loss(target, [_flat(0.45)], [_flat(0.3)])) == pytest.approx(
        err(0.45), abs=5e-5
    )
    # The unwarped source fits better (a static scene): its error counts, and no gradient flows.
    warped = _flat(0.3).requires_grad_()
    out = temporal_loss(target, [warped], [_flat(0.48)])
    assert float(out.detach()) == pytest.approx(err(0.48), abs=5e-5)
    out.backward()
    assert float(warped.grad.abs().sum()) == 0
    # Masked pixels add 0 to a mean over all pixels; the minimum over two sources per pixel.
    mask = torch.zeros(1, 1, 8, 8, dtype=torch.bool)
    mask[..., :4] = True
    got = temporal_loss(target, [_flat(0.45), _flat(0.4)], [_flat(0.2), _flat(0.1)], mask=mask)
    assert float(got) == pytest.approx(0.5 * err(0.45), abs=5e-5)
