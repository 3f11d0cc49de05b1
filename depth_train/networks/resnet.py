"""ResNet-18/34 feature encoder with torchvision-compatible state_dict keys.

Five feature levels: 64 ch at 1/2 (after conv1), 64 at 1/4, 128 at 1/8, 256 at 1/16, 512 at
1/32. `num_input_images` > 1 stacks images along channels (the pose encoder), and ImageNet
weights from a local torchvision file are adapted to it as Monodepth2 does.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

LAYERS = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3)}
CHANNELS = (64, 64, 128, 256, 512)
# ImageNet statistics: the encoder normalises its [0, 1] input as torchvision's weights expect.
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class ResNetEncoder(nn.Module):
    """(B, 3 * num_input_images, H, W) in [0, 1] -> list of 5 feature maps."""

    def __init__(self, depth: int = 18, num_input_images: int = 1):
        super().__init__()
        if depth not in LAYERS:
            raise ValueError(f"ResNet depth must be 18 or 34, got {depth}")
        self.num_input_images = num_input_images
        self.conv1 = nn.Conv2d(3 * num_input_images, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = 64
        for k, (cout, n) in enumerate(zip(CHANNELS[1:], LAYERS[depth]), start=1):
            blocks = [BasicBlock(cin, cout, 1 if k == 1 else 2)] + [
                BasicBlock(cout, cout) for _ in range(n - 1)
            ]
            setattr(self, f"layer{k}", nn.Sequential(*blocks))
            cin = cout
        self.register_buffer(
            "mean", torch.tensor(MEAN * num_input_images).view(1, -1, 1, 1), persistent=False
        )
        self.register_buffer(
            "std", torch.tensor(STD * num_input_images).view(1, -1, 1, 1), persistent=False
        )
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = (x - self.mean) / self.std
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        return [f0, f1, f2, f3, self.layer4(f3)]


def load_encoder_weights(encoder: ResNetEncoder, path: str | Path) -> None:
    """Load torchvision ResNet weights from a local file (the `fc` head is ignored).

    For an encoder over k stacked images the first convolution is repeated k times and divided
    by k, so that the pretrained filters respond as they would to one image.
    """
    state = torch.load(path, map_location="cpu", weights_only=True)
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    k = encoder.num_input_images
    if k > 1:
        state["conv1.weight"] = torch.cat([state["conv1.weight"]] * k, 1) / k
    missing, unexpected = encoder.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(
            f"{path}: not a torchvision ResNet state dict of this depth "
            f"(missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
