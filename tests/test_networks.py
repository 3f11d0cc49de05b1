"""depth_train networks: shapes, view permutation, joint pose consistency, gradients, weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from depth_train import geometry as tg
from depth_train.networks import (
    CrossViewTransformer,
    ModelConfig,
    ResNetEncoder,
    SurroundDepthModel,
    load_encoder_weights,
)
from depth_train.networks.pose import transfer_rig_motion
from sfm_pseudo import geometry as geo
from sfm_pseudo.synthetic import SURROUND, rig_from_cam

torch.manual_seed(0)


def _rigs(B=1):
    T = torch.tensor(np.stack([rig_from_cam(s) for s in SURROUND]), dtype=torch.float32)
    return T[None].expand(B, -1, -1, -1)


@pytest.mark.parametrize("H,W", [(192, 320), (384, 640)])
def test_shapes_at_every_scale(H, W):
    # two views: the shapes of each view's maps do not depend on how many there are
    model = SurroundDepthModel(ModelConfig(num_views=2, height=H, width=W, cvt_depth=1)).eval()
    with torch.no_grad():
        out = model(torch.rand(1, 2, 3, H, W))
    for s in (0, 1, 2, 3):
        assert out[s].shape == (1, 2, 1, H // 2**s, W // 2**s)
        assert torch.all((out[s] > 0) & (out[s] < 1))


@pytest.mark.parametrize("H,W", [(192, 320), (384, 640)])
def test_cvt_keeps_size_and_channels(H, W):
    for k, C in enumerate((64, 64, 128, 256, 512)):
        size = (H // 2 ** (k + 1), W // 2 ** (k + 1))
        cvt = CrossViewTransformer(C, 6, size, (H // 32, W // 32), depth=1, heads=8)
        x = torch.rand(6, C, *size)
        assert cvt(x).shape == x.shape


def test_view_permutation_equivariance():
    """Without the view encoding, attention cannot tell views apart: permuting the input views
    permutes the outputs identically (this catches token-order bugs in the reshapes)."""
    model = SurroundDepthModel(ModelConfig(height=64, width=96, cvt_depth=2)).eval()
    with torch.no_grad():
        for cvt in model.cvts.values():
            cvt.pe_view.zero_()
        x = torch.rand(2, 6, 3, 64, 96)
        perm = torch.tensor([3, 0, 5, 1, 4, 2])
        # Compared before the sigmoid: the head starts near disparity 0, where outputs differ
        # little.
        a, b = ({s: torch.logit(d.double()) for s, d in model(v).items()} for v in (x, x[:, perm]))
    for s in a:
        torch.testing.assert_close(b[s], a[s][:, perm], atol=1e-5, rtol=0)
    # ... and with the view encoding the views are told apart (the test can fail).
    with torch.no_grad():
        for cvt in model.cvts.values():
            torch.nn.init.normal_(cvt.pe_view, std=1.0)
        a, b = ({s: torch.logit(d.double()) for s, d in model(v).items()} for v in (x, x[:, perm]))
    assert (b[0] - a[0][:, perm]).abs().max() > 1e-4  # 100x the equivariance tolerance


def test_cvt_mixes_views():
    """Changing one view changes the CVT output of the other views."""
    cvt = CrossViewTransformer(64, 6, (8, 12), (2, 3), depth=1, heads=4).eval()
    x = torch.rand(6, 64, 8, 12)
    y = x.clone()
    y[0] += 1.0
    with torch.no_grad():
        d = (cvt(x) - cvt(y)).abs().amax(dim=(1, 2, 3))
    assert torch.all(d[1:] > 1e-4)


def test_joint_pose_is_one_rig_motion():
    model = SurroundDepthModel(ModelConfig(height=64, width=96, cvt=False))
    T = _rigs(2)
    P_i = model.pose(torch.rand(2, 6, 3, 64, 96), torch.rand(2, 6, 3, 64, 96), T)
    rig = T @ P_i @ torch.linalg.inv(T)  # back to the rig frame: the same for every camera
    torch.testing.assert_close(rig, rig[:, :1].expand_as(rig), atol=1e-5, rtol=0)
    sep = SurroundDepthModel(ModelConfig(height=64, width=96, cvt=False, joint_pose=False))
    P_s = sep.pose(torch.rand(2, 6, 3, 64, 96), torch.rand(2, 6, 3, 64, 96), T)
    rig_s = T @ P_s @ torch.linalg.inv(T)
    assert not torch.allclose(rig_s, rig_s[:, :1].expand_as(rig_s), atol=1e-6)


def test_transfer_rig_motion_reference():
    """Rig moves 1 m forward (+x). The front-left camera (yaw 60 degrees) has its right axis
    (sin 60, -cos 60, 0) and optical axis (cos 60, sin 60, 0) in the rig frame, so in its own
    frame the motion is the pure translation (sin 60, 0, cos 60) = (0.866, 0, 0.5)."""
    P = torch.eye(4, dtype=torch.float64)[None]
    P[0, 0, 3] = 1.0
    T = torch.tensor(rig_from_cam(SURROUND[1]))[None, None]
    got = transfer_rig_motion(P, T)[0, 0].numpy()
    np.testing.assert_allclose(got[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(got[:3, 3], [np.sin(np.pi / 3), 0.0, 0.5], atol=1e-12)


def test_gradients_reach_every_parameter():
    model = SurroundDepthModel(ModelConfig(height=64, width=96, cvt_depth=1)).train()
    x = torch.rand(1, 6, 3, 64, 96)
    out = model(x)
    poses = model.pose(x, torch.rand_like(x), _rigs())
    loss = sum(d.mean() for d in out.values()) + poses[..., :3, :].square().mean()
    loss.backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert not dead, dead


def test_encoder_keys_are_torchvision_and_weights_load(tmp_path):
    enc = ResNetEncoder(18)
    keys = set(enc.state_dict())
    for k in (
        "conv1.weight",
        "bn1.running_mean",
        "layer1.0.conv1.weight",
        "layer2.0.downsample.0.weight",
        "layer2.0.downsample.1.weight",
        "layer4.1.bn2.bias",
    ):
        assert k in keys
    assert len([k for k in keys if k.startswith("layer3.")]) == 2 * 12 + 6  # 2 blocks + downsample
    state = {
        k: torch.randn_like(v, dtype=torch.float32) if v.is_floating_point() else v
        for k, v in enc.state_dict().items()
    }
    state["fc.weight"], state["fc.bias"] = torch.zeros(1000, 512), torch.zeros(1000)
    torch.save(state, tmp_path / "resnet18.pth")
    pose_enc = ResNetEncoder(18, num_input_images=2)
    load_encoder_weights(pose_enc, tmp_path / "resnet18.pth")
    torch.testing.assert_close(pose_enc.conv1.weight, torch.cat([state["conv1.weight"]] * 2, 1) / 2)
    torch.testing.assert_close(pose_enc.layer4[1].bn2.bias, state["layer4.1.bn2.bias"])
    with pytest.raises(ValueError, match="torchvision ResNet"):
        load_encoder_weights(ResNetEncoder(34), tmp_path / "resnet18.pth")


def test_config_round_trip_and_repr():
    cfg = ModelConfig(height=64, width=96, cvt_levels=(3, 4), cvt_grid=(2, 3))
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    text = repr(SurroundDepthModel(cfg))
    assert "parameters=" in text and '"cvt_levels": [3, 4]' in text
    with pytest.raises(ValueError, match="multiple of 32"):
        ModelConfig(height=100, width=96)


def test_geometry_matches_sfm_pseudo():
    rng = np.random.default_rng(0)
    rv = rng.normal(size=(5, 3))
    np.testing.assert_allclose(
        tg.axis_angle_to_matrix(torch.tensor(rv)).numpy(),
        Rotation.from_rotvec(rv).as_matrix(),
        atol=1e-12,
    )
    np.testing.assert_allclose(
        tg.axis_angle_to_matrix(torch.zeros(1, 3, dtype=torch.float64)).numpy()[0], np.eye(3)
    )
    K = np.array([[200.0, 0, 47.5], [0, 210, 31.5], [0, 0, 1]])
    depth = rng.uniform(2, 30, (1, 1, 4, 6))
    pts = tg.backproject(torch.tensor(depth), torch.tensor(np.linalg.inv(K))[None])
    v, u = np.mgrid[0:4, 0:6]
    ref = geo.backproject(K, np.stack([u.ravel(), v.ravel()], 1).astype(float), depth.ravel())
    np.testing.assert_allclose(pts[0].numpy().T, ref, atol=1e-9)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.1, -0.3, 0.05]).as_matrix()
    T[:3, 3] = [0.5, -0.1, 0.2]
    uv, z = tg.project(pts, torch.tensor(K)[None], torch.tensor(T)[None])
    uv_ref, z_ref = geo.project(K, geo.transform_points(T, ref))
    np.testing.assert_allclose(uv[0].numpy().T, uv_ref, atol=1e-9)
    np.testing.assert_allclose(z[0, 0].numpy(), z_ref, atol=1e-9)


def test_patch_expand_equals_depthwise_transposed_conv():
    from depth_train.networks.cvt import DepthwisePatchExpand

    layer = DepthwisePatchExpand(8, (4, 5))
    ref = torch.nn.ConvTranspose2d(8, 8, (4, 5), (4, 5), groups=8)
    with torch.no_grad():
        ref.weight.copy_(layer.weight[:, None])
        ref.bias.copy_(layer.bias)
    y = torch.rand(3, 8, 6, 7)
    torch.testing.assert_close(layer(y), ref(y), atol=1e-6, rtol=1e-5)
    skip = torch.rand(3, 8, 24, 35, requires_grad=True)
    y.requires_grad_(True)
    fused = layer(y, residual=skip)  # the CVT's skip connection, fused
    torch.testing.assert_close(fused, ref(y) + skip, atol=1e-6, rtol=1e-5)
    grads = torch.autograd.grad(fused.square().sum(), (y, skip, layer.weight))
    want = torch.autograd.grad((ref(y) + skip).square().sum(), (y, skip, ref.weight))
    for g, r in zip(grads, want):
        torch.testing.assert_close(g, r.reshape(g.shape), atol=1e-4, rtol=1e-4)


def test_bf16_autocast_agrees_with_fp32_and_keeps_float32_outputs():
    """Same weights, bf16 convolutions and attention: float32 disparities within a few percent
    of the fp32 ones; the heads and the pose algebra stay float32 (joint pose exact). Two views
    and ResNet-18 encoders: bf16 convolutions run ~16x slower than fp32 on a CPU without bf16
    instructions, and the number of views changes none of the precision paths."""
    cfg = ModelConfig(
        num_views=2,
        height=64,
        width=96,
        cvt_depth=2,
        focal_scale=None,
        encoder_depth=18,
        pose_encoder_depth=18,
    )
    fp32 = SurroundDepthModel(cfg).eval()
    bf16 = SurroundDepthModel(ModelConfig(**{**cfg.to_dict(), "precision": "bf16"})).eval()
    bf16.load_state_dict(fp32.state_dict())
    x, T = torch.rand(1, 2, 3, 64, 96), _rigs()[:, [0, 3]]
    with torch.no_grad():
        a, b = fp32(x), bf16(x)
        for s in a:
            assert b[s].dtype == torch.float32
            rel = ((fp32.depth(b[s]) - fp32.depth(a[s])).abs() / fp32.depth(a[s])).median()
            assert 0 < float(rel) < 0.03
        P_i = bf16.pose(x, torch.rand_like(x), T)
    assert P_i.dtype == torch.float32
    rig = T @ P_i @ torch.linalg.inv(T)
    torch.testing.assert_close(rig, rig[:, :1].expand_as(rig), atol=1e-5, rtol=0)
    bf16.train()
    sum(d.mean() for d in bf16(x).values()).backward()  # trains: float32 gradients, all finite
    grads = [p.grad for p in bf16.parameters() if p.grad is not None]
    assert grads and all(g.dtype == torch.float32 and torch.isfinite(g).all() for g in grads)
    with pytest.raises(ValueError, match="precision"):
        ModelConfig(precision="fp16")


def test_focal_scaling_is_the_recipes_and_does_not_depend_on_the_training_size():
    """depth = disp_to_depth x fx' / 500, fx' the focal length at a 640 px wide input: a camera
    of fx 500 at 640 px keeps the plain depth, at any training width; twice the focal length,
    twice the depth."""
    from depth_train.networks.decoder import disp_to_depth

    disp = torch.full((1, 2, 1, 4, 4), 0.3)
    plain = disp_to_depth(disp, 0.1, 200.0)
    for width, height in ((640, 384), (160, 96)):
        model = SurroundDepthModel(
            ModelConfig(
                height=height, width=width, cvt=False, encoder_depth=18, pose_encoder_depth=18
            )
        )
        K = torch.eye(3).repeat(1, 2, 1, 1)
        K[0, 0, 0, 0] = 500.0 * width / 640
        K[0, 1, 0, 0] = 1000.0 * width / 640
        depth = model.depth(disp, K)
        torch.testing.assert_close(depth[0, 0], plain[0, 0])
        torch.testing.assert_close(depth[0, 1], 2 * plain[0, 1])
    with pytest.raises(ValueError, match="intrinsics"):
        model.depth(disp)


def test_temporal_poses_see_pairs_in_time_order_and_invert_the_previous():
    """As Monodepth2 and the recipe: the pose network gets (t-1, t) and (t, t+1), both forward in
    time, and the motion to t-1 is the inverse of the one it predicts from t-1 to t."""
    torch.manual_seed(0)
    model = SurroundDepthModel(
        ModelConfig(height=64, width=96, cvt=False, encoder_depth=18, pose_encoder_depth=18)
    ).eval()
    cur, prev, nxt = torch.rand(3, 1, 6, 3, 64, 96)
    T = _rigs()
    with torch.no_grad():
        poses = model.temporal_poses(cur, prev, nxt, T)
        torch.testing.assert_close(poses["next"], model.pose(cur, nxt, T))
        torch.testing.assert_close(
            poses["prev"] @ model.pose(prev, cur, T),
            torch.eye(4).expand(1, 6, 4, 4),
            atol=1e-5,
            rtol=0,
        )
