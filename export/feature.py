"""Feature extraction (paper Sec. 3.1): MobileNetV4 down path + a trainable U-Net up path to 1/4 resolution."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .norm import InstanceNorm

from .mobilenetv4 import MobileNetV4, make_divisible


class UpBlock(nn.Module):
    """ConvTranspose(k4, s2) + IN + LeakyReLU, concat the skip, Conv3x3 + IN + LeakyReLU (release layout)."""

    def __init__(self, cin: int, cup: int, cskip: int) -> None:
        super().__init__()
        cout = cup + cskip
        self.up = nn.Sequential(
            nn.ConvTranspose2d(cin, cup, 4, 2, 1, bias=False), InstanceNorm(), nn.LeakyReLU(0.01, inplace=True)
        )
        # Bias-free: the instance norm right after removes any constant offset.
        self.fuse = nn.Sequential(
            nn.Conv2d(cout, cout, 3, 1, 1, bias=False), InstanceNorm(), nn.LeakyReLU(0.01, inplace=True)
        )
        self.out_channels = cout

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = self.up(x)  # [N, cup, 2h, 2w]
        if x.shape[-2:] != skip.shape[-2:]:
            x = F.interpolate(x, size=skip.shape[-2:], mode="nearest")
        return self.fuse(torch.cat([x, skip], 1))  # [N, cup + cskip, 2h, 2w]


class FeatureNet(nn.Module):
    """Returns (matching feature [N, C, H/4, W/4], context feature [N, Cctx, H/4, W/4]).

    With ``decoder_width = 1`` the up path is the release's: 256 -> 160 (+160) -> 80 (+80) -> 48 (+48), so the
    context feature has 96 channels and ``out_proj`` (3x3, bias) maps it to C = 320 matching channels.
    """

    def __init__(self, feature_channels: int = 320, decoder_width: float = 1.0) -> None:
        super().__init__()
        self.encoder = MobileNetV4()
        c4, c8, c16, c32 = self.encoder.feature_info
        self.up16 = UpBlock(c32, make_divisible(c16 * decoder_width), c16)
        self.up8 = UpBlock(self.up16.out_channels, make_divisible(c8 * decoder_width), c8)
        self.up4 = UpBlock(self.up8.out_channels, make_divisible(c4 * decoder_width), c4)
        self.context_channels = self.up4.out_channels
        self.out_proj = nn.Conv2d(self.context_channels, feature_channels, 3, 1, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f4, f8, f16, f32 = self.encoder(x)
        y = self.up16(f32, f16)  # [N, 320, H/16, W/16]
        y = self.up8(y, f8)  # [N, 160, H/8, W/8]
        context = self.up4(y, f4)  # [N, 96, H/4, W/4]
        return self.out_proj(context), context
