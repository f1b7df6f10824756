"""3D Mamba Coordinate Attention (paper Sec. 3.3, Eqs. 2-5), in the form the authors released."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .mamba2 import Mamba2
from .norm import InstanceNorm


@dataclass(frozen=True)
class MambaOptions:
    """The Bi-Mamba2's sizes in every MCA of a model (config fields ``mamba_*``; the release's values).

    Args:
        d_state: SSM state size per head.
        d_conv: width of the causal depthwise conv before the scan.
        expand: inner width as a multiple of the channels.
    """

    d_state: int = 128
    d_conv: int = 4
    expand: int = 8


def axis_maxima(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Max of a [N, C, D, H, W] volume over the two other axes, per axis: ([N, C, D], [N, C, H], [N, C, W]).

    The same numbers as ``x.amax(dim=(3, 4))`` etc. (a max is exact in any order), reduced one axis at a time and
    sharing the max over W: two passes over the volume instead of three, and no multi-axis ReduceMax, which
    onnxruntime runs through slow generic paths (over (D, W) 25 ms, over (D, H) up to 139 ms in the int8 graph,
    against 15 ms one axis at a time, on a 16 x 48 x 64 x 80 volume).
    """
    m_dh = x.amax(dim=4)  # [N, C, D, H]
    return m_dh.amax(dim=3), m_dh.amax(dim=2), x.amax(dim=3).amax(dim=2)


class Mamba2Block(nn.Module):
    """The release's block around the mixer: LayerNorm -> Mamba2 -> + residual -> LayerNorm -> Linear."""

    def __init__(self, channels: int, d_state: int, d_conv: int, expand: int) -> None:
        super().__init__()
        self.norm_in = nn.LayerNorm(channels)
        self.mixer = Mamba2(channels, d_state=d_state, d_conv=d_conv, expand=expand, headdim=channels)
        self.norm_out = nn.LayerNorm(channels)
        self.proj = nn.Linear(channels, channels)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.proj(self.norm_out(self.mixer(self.norm_in(s)) + s))  # [N, L, C]


class BiMamba2(nn.Module):
    """Bidirectional scan: fwd(s) + bwd(s reversed) reversed back, two blocks with their own weights."""

    def __init__(self, channels: int, d_state: int = 128, d_conv: int = 4, expand: int = 8) -> None:
        super().__init__()
        self.fwd = Mamba2Block(channels, d_state, d_conv, expand)
        self.bwd = Mamba2Block(channels, d_state, d_conv, expand)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.fwd(s) + self.bwd(s.flip(1)).flip(1)  # [N, L, C]


class MCA(nn.Module):
    """Axis-wise descriptors of a [N, C, D, H, W] volume, Bi-Mamba2 over the [D | H | W] tokens, re-weighting.

    Release form (differs from the paper's Eqs. 2-3, see the model card): instance-normalised input; per axis a max
    over the two other axes and a Linear(C, C); no sigmoid before the concat; sigmoid after the Bi-Mamba2 and again
    after the split; output = normed input * a_D * a_H * a_W (Eq. 5), no residual inside.
    """

    def __init__(self, channels: int, d_state: int = 128, d_conv: int = 4, expand: int = 8) -> None:
        super().__init__()
        self.norm = InstanceNorm()
        self.proj_d = nn.Linear(channels, channels)
        self.proj_h = nn.Linear(channels, channels)
        self.proj_w = nn.Linear(channels, channels)
        self.mamba = BiMamba2(channels, d_state, d_conv, expand)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # The normalised volume is centred * scale; it is never written. Its maxima are those of centred, scaled
        # afterwards (a positive per-channel factor commutes with max, exactly in floating point too, as rounding
        # is monotonic), and the scale joins a_D in the output product: on the full-resolution volume that is
        # three passes fewer.
        centred, scale = self.norm.centred_and_scale(x)  # [N, C, D, H, W], [N, C, 1, 1, 1]
        scale = scale[..., 0, 0]  # [N, C, 1]
        d, h, w = x.shape[2:]
        m_d, m_h, m_w = (m * scale for m in axis_maxima(centred))
        z_d = self.proj_d(m_d.transpose(1, 2))  # Eq. 2, [N, D, C]
        z_h = self.proj_h(m_h.transpose(1, 2))  # [N, H, C]
        z_w = self.proj_w(m_w.transpose(1, 2))  # [N, W, C]
        tokens = torch.cat([z_d, z_h, z_w], 1)  # Eq. 3, [N, D + H + W, C]
        a = torch.sigmoid(self.mamba(tokens))  # Eq. 4
        a_d, a_h, a_w = (torch.sigmoid(t).transpose(1, 2) for t in torch.split(a, [d, h, w], 1))  # [N, C, n] each
        # Eq. 5, normed x * a_D * a_H * a_W, as centred * (scale a_D) * (a_H a_W): the small factors multiplied
        # first, two passes over the volume instead of four.
        a_hw = a_h[..., :, None] * a_w[..., None, :]  # [N, C, H, W]
        return centred * (scale * a_d)[..., None, None] * a_hw[:, :, None]  # [N, C, D, H, W]
