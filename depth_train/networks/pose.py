"""Pose network: a ResNet over the stacked (target, source) pair and a Monodepth2 pose decoder.

Joint (universal) pose, SurroundDepth's design: the features of the N camera pairs are averaged
over the views and decoded into one rig motion P; each camera's motion is P_i = T_i^-1 P T_i
with T_i = T_rig_from_cam, so the N motions are consistent by construction. `joint=False`
decodes each camera separately (the ablation).
"""

from __future__ import annotations

import torch
from torch import nn

from ..geometry import pose_from_vector
from .precision import autocast
from .resnet import ResNetEncoder


class PoseDecoder(nn.Module):
    """(B, 512, h, w) -> axis-angle (B, 3) and translation (B, 3)."""

    def __init__(self, channels: int = 512):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(channels, 256, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(256, 6, 1),
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = 0.01 * self.net(x).mean(dim=(2, 3))  # small initial motions, as in Monodepth2
        return out[:, :3], out[:, 3:]


class PoseNetwork(nn.Module):
    def __init__(self, encoder_depth: int = 18, joint: bool = True, precision: str = "fp32"):
        super().__init__()
        self.joint, self.precision = joint, precision
        self.encoder = ResNetEncoder(encoder_depth, num_input_images=2)
        self.decoder = PoseDecoder()

    def forward(
        self, target: torch.Tensor, source: torch.Tensor, rig_from_cam: torch.Tensor
    ) -> torch.Tensor:
        """target, source (B, N, 3, H, W); rig_from_cam (B, N, 4, 4) -> source_from_target (B, N, 4,
        4).

        The result maps points in each camera's frame at the target time into the same
        camera's frame at the source time.
        """
        B, N = target.shape[:2]
        pair = torch.cat([target, source], 2).flatten(0, 1)  # (B*N, 6, H, W)
        with autocast(pair, self.precision):
            feat = self.encoder(pair)[-1]
            if not self.joint:
                aa, t = self.decoder(feat)
            else:
                aa, t = self.decoder(feat.view(B, N, *feat.shape[1:]).mean(1))
        aa, t = aa.float(), t.float()  # the pose algebra in float32
        if not self.joint:
            return pose_from_vector(aa, t).view(B, N, 4, 4)
        rig_motion = pose_from_vector(aa, t)  # (B, 4, 4): rig(source) from rig(target)
        return transfer_rig_motion(rig_motion, rig_from_cam)


def transfer_rig_motion(rig_motion: torch.Tensor, rig_from_cam: torch.Tensor) -> torch.Tensor:
    """P_i = T_i^-1 P T_i: (B, 4, 4) rig motion, (B, N, 4, 4) extrinsics -> (B, N, 4, 4)."""
    return torch.linalg.inv(rig_from_cam) @ rig_motion[:, None] @ rig_from_cam
