"""Learned convex upsampling of the 1/4-resolution disparity (beyond the paper; RAFT-Stereo's ``upsample_flow``).

Bilinear upsampling blends the quarter grid's values across a depth edge, so a band of pixels on each side of it
gets a disparity between the two surfaces. Here every full-resolution pixel is a convex combination of its 3x3
quarter-grid neighbours with weights predicted from the left image's context feature, so it can take its value from
the side of the edge it belongs to. The weights start as bilinear interpolation's: an untrained upsampler is the
bilinear one.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .regression import channel_softmax

FACTOR = 4  # the cost volume's resolution: 1/4


def bilinear_taps(factor: int = FACTOR) -> torch.Tensor:
    """[9, factor * factor]: the weights half-pixel bilinear upsampling (align_corners=False) gives each of the 3x3
    neighbours (row-major, offsets -1..1) for each sub-pixel (row-major), with the border replicated."""
    t = (torch.arange(factor, dtype=torch.float64) + 0.5) / factor - 0.5  # sub-pixel offsets from the coarse centre
    axis = torch.stack([(-t).clamp_min(0), 1 - t.abs(), t.clamp_min(0)])  # [3 neighbours, factor]
    taps = axis[:, None, :, None] * axis[None, :, None, :]  # [3, 3, factor, factor]
    return taps.reshape(9, factor * factor).float()


class ConvexUpsample(nn.Module):
    """[N, 1, h, w] disparity and [N, C, h, w] context -> [N, 1, 4h, 4w].

    Args:
        context_channels: channels of the context feature (FeatureNet.context_channels).
        hidden: width of the 3x3 conv that reads the context before the 1x1 that predicts the 9 x 16 weights.
        floor: weight given at initialisation to the neighbours bilinear interpolation does not use, so that their
            logits start where a gradient can move them (0 would make the softmax saturate there).
    """

    def __init__(self, context_channels: int, hidden: int = 32, floor: float = 0.01) -> None:
        super().__init__()
        self.mask = nn.Sequential(nn.Conv2d(context_channels, hidden, 3, 1, 1), nn.ReLU(inplace=True),
                                  nn.Conv2d(hidden, 9 * FACTOR * FACTOR, 1))
        nn.init.zeros_(self.mask[2].weight)
        with torch.no_grad():
            self.mask[2].bias.copy_(torch.log(bilinear_taps() + floor).flatten())

    def forward(self, disparity: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        n, _, h, w = disparity.shape
        weights = channel_softmax(self.mask(context).view(n, 9, FACTOR * FACTOR, h, w))  # [N, 9, 16, h, w]
        padded = F.pad(disparity, (1, 1, 1, 1), mode="replicate")  # [N, 1, h + 2, w + 2]
        # Nine shifted views rather than unfold: plain Slice ops in the graph.
        neighbours = torch.cat([padded[:, :, dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)], 1)
        up = (weights * neighbours[:, :, None]).sum(1)  # [N, 16, h, w]
        return F.pixel_shuffle(up, FACTOR)  # [N, 1, 4h, 4w]
