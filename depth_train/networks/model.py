"""The surround depth model of one config: shared encoder, a CVT per level, shared decoder."""

from __future__ import annotations

import json

import torch
from torch import nn

from ..config import ModelConfig
from .cvt import CrossViewTransformer
from .decoder import DepthDecoder, disp_to_depth
from .pose import PoseNetwork
from .precision import autocast
from .resnet import CHANNELS, ResNetEncoder, load_encoder_weights

FOCAL_REFERENCE_WIDTH = 640  # px: the recipe's input width, where focal_scale = 500 px


class SurroundDepthModel(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = ResNetEncoder(cfg.encoder_depth)
        self.cvts = nn.ModuleDict()
        if cfg.cvt:
            for k in cfg.cvt_levels:
                size = (cfg.height // 2 ** (k + 1), cfg.width // 2 ** (k + 1))
                self.cvts[str(k)] = CrossViewTransformer(
                    CHANNELS[k],
                    cfg.num_views,
                    size,
                    cfg.grid,
                    depth=cfg.cvt_depth,
                    heads=max(1, CHANNELS[k] // cfg.cvt_head_dim),
                )
        self.decoder = DepthDecoder(CHANNELS, cfg.scales)
        if cfg.init_depth is not None:
            self.decoder.init_depth(cfg.init_depth, cfg.min_depth, cfg.max_depth)
        self.pose_net = PoseNetwork(
            cfg.pose_encoder_depth, joint=cfg.joint_pose, precision=cfg.precision
        )

    def forward(self, images: torch.Tensor) -> dict[int, torch.Tensor]:
        """images (B, N, 3, H, W) in [0, 1] -> {scale: disparity (B, N, 1, H / 2^s, W / 2^s)}."""
        B, N = images.shape[:2]
        with autocast(images, self.cfg.precision):
            feats = self.encoder(images.flatten(0, 1))
            feats = [
                self.cvts[str(k)](f) if str(k) in self.cvts else f for k, f in enumerate(feats)
            ]
            disp = self.decoder(feats)  # float32 (the heads leave autocast)
        return {s: d.view(B, N, *d.shape[1:]) for s, d in disp.items()}

    def depth(self, disp: torch.Tensor, K: torch.Tensor | None = None) -> torch.Tensor:
        """Disparity (B, N, 1, h, w) -> metric depth; with focal_scale, scaled by fx' / focal_scale
        where fx' is the focal length of K (the input size's intrinsics, (B, N, 3, 3)) at a 640 px
        wide input."""
        depth = disp_to_depth(disp, self.cfg.min_depth, self.cfg.max_depth)
        if self.cfg.focal_scale is not None:
            if K is None:
                raise ValueError("focal_scale needs the intrinsics K (B, N, 3, 3)")
            fx = K[..., 0, 0] * (FOCAL_REFERENCE_WIDTH / self.cfg.width)
            depth = depth * (fx / self.cfg.focal_scale)[..., None, None, None]
        return depth

    def load_encoder_weights(self, path) -> None:
        """Both encoders (depth and pose) from one local torchvision ResNet file of their depth."""
        for encoder in (self.encoder, self.pose_net.encoder):
            load_encoder_weights(encoder, path)

    def pose(
        self, target: torch.Tensor, source: torch.Tensor, rig_from_cam: torch.Tensor
    ) -> torch.Tensor:
        """Per-camera source_from_target (B, N, 4, 4), see PoseNetwork."""
        return self.pose_net(target, source, rig_from_cam)

    def temporal_poses(
        self,
        images: torch.Tensor,
        prev: torch.Tensor,
        next_: torch.Tensor,
        rig_from_cam: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """source_from_target of each camera to t-1 and t+1, {"prev", "next"} (B, N, 4, 4), from
        images at t, t-1, t+1 (B, N, 3, H, W). The pose network sees each pair in temporal order
        (earlier, later), and the motion to t-1 is the inverse of the one it predicts from t-1 to
        t, as in Monodepth2 and SurroundDepth: one forward motion then explains both sides (fed
        (t, t-1) instead, the network has to learn to reverse its output for the previous frame,
        which short runs never do)."""
        return {
            "prev": torch.linalg.inv(self.pose(prev, images, rig_from_cam)),
            "next": self.pose(images, next_, rig_from_cam),
        }

    def num_parameters(self) -> dict[str, int]:
        count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
        return {
            "encoder": count(self.encoder),
            "cvt": count(self.cvts),
            "decoder": count(self.decoder),
            "pose": count(self.pose_net),
            "total": count(self),
        }

    def extra_repr(self) -> str:
        n = self.num_parameters()
        return f"config={json.dumps(self.cfg.to_dict())}, parameters={n['total'] / 1e6:.2f}M ({n})"
