"""Monodepth2-style depth decoder and the disparity-to-depth mapping."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

DECODER_CHANNELS = (16, 32, 64, 128, 256)


class ConvBlock(nn.Module):
    """3x3 convolution (reflection padded) + ELU."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, padding=1, padding_mode="reflect")
        self.act = nn.ELU(inplace=True)

    def forward(self, x):
        return self.act(self.conv(x))


class DepthDecoder(nn.Module):
    """Encoder features (5 levels) -> {scale: sigmoid disparity (B, 1, H / 2^scale, W /
    2^scale)}."""

    def __init__(self, encoder_channels=(64, 64, 128, 256, 512), scales=(0, 1, 2, 3)):
        super().__init__()
        self.scales = tuple(scales)
        self.up0 = nn.ModuleList()
        self.up1 = nn.ModuleList()
        for i in range(4, -1, -1):
            cin = encoder_channels[-1] if i == 4 else DECODER_CHANNELS[i + 1]
            self.up0.append(ConvBlock(cin, DECODER_CHANNELS[i]))
            skip = encoder_channels[i - 1] if i > 0 else 0
            self.up1.append(ConvBlock(DECODER_CHANNELS[i] + skip, DECODER_CHANNELS[i]))
        self.disp = nn.ModuleDict(
            {
                str(s): nn.Conv2d(DECODER_CHANNELS[s], 1, 3, padding=1, padding_mode="reflect")
                for s in self.scales
            }
        )

    def init_depth(self, depth: float, min_depth: float, max_depth: float) -> None:
        """Start from a plausible depth instead of disparity 0.5 (= about 2 min_depth): with a
        sigmoid output, climbing from 0.2 m to street depths would take thousands of steps."""
        min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
        d = min(max((1.0 / depth - min_disp) / (max_disp - min_disp), 1e-4), 1 - 1e-4)
        with torch.no_grad():
            for conv in self.disp.values():
                conv.bias.fill_(float(torch.logit(torch.tensor(d))))
                conv.weight.mul_(0.1)

    def forward(self, features: list[torch.Tensor]) -> dict[int, torch.Tensor]:
        out = {}
        x = features[-1]
        for step, i in enumerate(range(4, -1, -1)):
            x = F.interpolate(self.up0[step](x), scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = self.up1[step](x)
            if i in self.scales:
                # The disparity head in float32 even under bf16 autocast: the sigmoid's input
                # sits near -4.6 (10 m), where bf16 steps would quantise depth by ~1.5%.
                with torch.autocast(x.device.type, enabled=False):
                    out[i] = torch.sigmoid(self.disp[str(i)](x.float()))
        return out


def disp_to_depth(disp: torch.Tensor, min_depth: float, max_depth: float) -> torch.Tensor:
    """Sigmoid disparity -> depth in [min_depth, max_depth] (Monodepth2's scaled inverse)."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return 1.0 / (min_disp + (max_disp - min_disp) * disp)
