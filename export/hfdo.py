"""High-Frequency Disparity Optimization (paper Sec. 3.4, Eqs. 6-9): wavelet-domain refinement of the disparity."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# Eq. 7: the four 2x2 Haar kernels, in the order LL, LH, HL, HH. They are orthonormal, so the transposed
# convolution with the same kernels is the exact inverse (Eq. 9's IWT).
HAAR_KERNELS = 0.5 * torch.tensor(
    [[[1.0, 1.0], [1.0, 1.0]], [[1.0, -1.0], [1.0, -1.0]], [[1.0, 1.0], [-1.0, -1.0]], [[1.0, -1.0], [-1.0, 1.0]]]
)


class HaarDWT(nn.Module):
    """Fixed depthwise 2x2 stride-2 convolution: [N, C, H, W] -> [N, 4C, H/2, W/2], bands grouped per channel."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.channels = channels
        self.register_buffer("weight", HAAR_KERNELS.repeat(channels, 1, 1).unsqueeze(1))  # [4C, 1, 2, 2]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.conv2d(x, self.weight, stride=2, groups=self.channels)


class HaarIDWT(nn.Module):
    """Fixed transposed convolution, the exact inverse of HaarDWT: [N, 4C, H/2, W/2] -> [N, C, H, W]."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.channels = channels
        self.register_buffer("weight", HAAR_KERNELS.repeat(channels, 1, 1).unsqueeze(1))  # [4C, 1, 2, 2]

    def forward(self, bands: torch.Tensor) -> torch.Tensor:
        return F.conv_transpose2d(bands, self.weight, stride=2, groups=self.channels)


class WaveletFilter(nn.Module):
    """F_filtered = base branch + IWT(omega * LL', LH', HL', HH') with per-band depthwise 3x3 convs and scales.

    Eq. 8's attenuation of the low band by the constant omega; each sub-band passes a depthwise 3x3 conv times a
    learnable per-channel scale (init 0.1), and a depthwise 3x3 base branch (bias, scale init 1) runs beside it.
    """

    def __init__(self, channels: int, omega: float = 0.3) -> None:
        super().__init__()
        self.dwt, self.idwt = HaarDWT(channels), HaarIDWT(channels)
        self.band_conv = nn.Conv2d(4 * channels, 4 * channels, 3, 1, 1, groups=4 * channels, bias=False)
        self.band_scale = nn.Parameter(torch.full((1, 4 * channels, 1, 1), 0.1))
        band_gain = torch.ones(channels, 4)
        band_gain[:, 0] = omega  # LL of every channel
        self.register_buffer("band_gain", band_gain.view(1, 4 * channels, 1, 1))
        self.base_conv = nn.Conv2d(channels, channels, 3, 1, 1, groups=channels, bias=True)
        self.base_scale = nn.Parameter(torch.ones(1, channels, 1, 1))

    def wavelet_branch(self, x: torch.Tensor) -> torch.Tensor:
        bands = self.dwt(x)  # [N, 4C, H/2, W/2]
        bands = self.band_conv(bands) * self.band_scale * self.band_gain
        return self.idwt(bands)  # [N, C, H, W]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.base_conv(x) * self.base_scale + self.wavelet_branch(x)


class HFDO(nn.Module):
    """D_refined = ReLU(D + PReLU(Conv(upsample(F_filtered)))) (Eq. 10), with F_s = ReLU(Conv3x3(F_l)) (Eq. 6).

    The filter runs at 1/4 resolution (H/4 and W/4 must be even); the filtered 32-channel feature is upsampled
    bilinearly to the disparity's size before the projection.
    """

    def __init__(self, context_channels: int, channels: int = 32, omega: float = 0.3) -> None:
        super().__init__()
        self.inproj = nn.Sequential(nn.Conv2d(context_channels, channels, 3, 1, 1, bias=False), nn.ReLU(inplace=True))
        self.filter = WaveletFilter(channels, omega)
        self.proj = nn.Conv2d(channels, 1, 3, 1, 1, bias=False)
        self.act = nn.PReLU()

    def forward(self, disparity: torch.Tensor, context: torch.Tensor, offset: torch.Tensor | float = 0.0) -> torch.Tensor:
        """``disparity + offset`` is D of Eq. 10; a caller that carries D centred (``DisparityHead.centred``) passes
        the two apart, and the offset is added last, after the residual."""
        f = self.filter(self.inproj(context))  # [N, 32, H/4, W/4]
        f = F.interpolate(f, size=disparity.shape[-2:], mode="bilinear", align_corners=False)  # [N, 32, H, W]
        return torch.relu(disparity + self.act(self.proj(f)) + offset)  # [N, 1, H, W]
