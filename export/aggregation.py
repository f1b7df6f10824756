"""Cost aggregation (paper Sec. 3.3): a GwcNet-style 3D hourglass with MCA on its two skip paths."""
from __future__ import annotations

import torch
from torch import nn

from .mca import MCA, MambaOptions


def convbn3d(cin: int, cout: int, k: int = 3, stride: int = 1, relu: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv3d(cin, cout, k, stride, (k - 1) // 2, bias=False), nn.BatchNorm3d(cout)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def deconvbn3d(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.ConvTranspose3d(cin, cout, 3, stride=2, padding=1, output_padding=1, bias=False), nn.BatchNorm3d(cout)
    )


class Hourglass3D(nn.Module):
    """[N, c, D, H, W] -> [N, c, D, H, W]; D, H, W must be multiples of 4.

    conv5 = ReLU(deconv(conv4) + MCA_2c(redir2(conv2))), conv6 = ReLU(deconv(conv5) + MCA_c(redir1(x))).
    Without MCA (ablation) the skips are GwcNet's plain 1x1x1 redirections.
    """

    def __init__(self, c: int, use_mca: bool = True, mamba: MambaOptions = MambaOptions()) -> None:
        super().__init__()
        self.conv1 = convbn3d(c, 2 * c, stride=2)
        self.conv2 = convbn3d(2 * c, 2 * c)
        self.conv3 = convbn3d(2 * c, 4 * c, stride=2)
        self.conv4 = convbn3d(4 * c, 4 * c)
        self.conv5 = deconvbn3d(4 * c, 2 * c)
        self.conv6 = deconvbn3d(2 * c, c)
        self.redir1 = convbn3d(c, c, k=1, relu=False)
        self.redir2 = convbn3d(2 * c, 2 * c, k=1, relu=False)
        self.mca1 = MCA(c, mamba.d_state, mamba.d_conv, mamba.expand) if use_mca else nn.Identity()
        self.mca2 = MCA(2 * c, mamba.d_state, mamba.d_conv, mamba.expand) if use_mca else nn.Identity()
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c2 = self.conv2(self.conv1(x))  # [N, 2c, D/2, H/2, W/2]
        c4 = self.conv4(self.conv3(c2))  # [N, 4c, D/4, H/4, W/4]
        c5 = self.relu(self.conv5(c4) + self.mca2(self.redir2(c2)))  # [N, 2c, D/2, H/2, W/2]
        return self.relu(self.conv6(c5) + self.mca1(self.redir1(x)))  # [N, c, D, H, W]


class CostAggregation(nn.Module):
    """Group-wise volume [N, G, D, H, W] -> (cost0, hourglass output), both [N, c, D, H, W]."""

    def __init__(self, groups: int, c: int, use_mca: bool = True, mamba: MambaOptions = MambaOptions()) -> None:
        super().__init__()
        self.dres0 = convbn3d(groups, c)
        self.hourglass = Hourglass3D(c, use_mca, mamba)

    def forward(self, volume: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        cost0 = self.dres0(volume)
        return cost0, self.hourglass(cost0)
