"""Edge snap: the refined disparity moved to the colour-weighted mode of its neighbours' (beyond the paper).

The network regresses disparity at 1/4 resolution, so at a depth edge its answer ramps over several pixels and
thin gaps between foreground parts fill in. A pixel's colour says which side of an edge it is on. This stage weighs
the disparities on a grid of offsets around each pixel by how close each neighbour's colour is to the pixel's own,
and moves the pixel to the mode of that weighted distribution: a few mean-shift steps with a shrinking disparity
kernel, from the weighted mean. Like a colour-weighted median (Ma et al., "Constant time weighted median filtering
for stereo matching and beyond", ICCV 2013), the mode picks one side of an edge instead of blending the two; unlike
a median it needs no sort (onnxruntime's TopK made a median several times slower, docs/accuracy.md) and it is
smooth in its inputs, so two runtimes that differ by rounding give answers that differ by about as much. No weights:
pads, slices, exponentials and MatMuls, so the graph stays plain ONNX. Eval mode only.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class EdgeSnap(nn.Module):
    """[N, 1, H, W] disparity and [N, 3, H, W] left view (RGB in [0, 1]) -> [N, 1, H, W] snapped disparity.

    Args:
        radius: the candidates sit at the offsets -radius..radius (px, both axes) in steps of ``step``:
            (2 radius / step + 1)^2 of them, the pixel itself included.
        step: spacing of the candidate grid (px); radius must be a multiple of it.
        sigma: RGB distance at which a candidate's colour weight falls to exp(-1/2) of the pixel's own.
        bandwidths: the disparity kernel's width (px) in each mean-shift step, widest first: the first step sees
            both sides of an edge, the last settles on one.
    """

    def __init__(self, radius: int = 12, step: int = 6, sigma: float = 0.1,
                 bandwidths: tuple[float, ...] = (8.0, 4.0, 2.0)) -> None:
        super().__init__()
        if radius < 1 or step < 1 or radius % step:
            raise ValueError(f"radius must be a positive multiple of step, got radius {radius}, step {step}")
        if not bandwidths or min(bandwidths) <= 0:
            raise ValueError(f"bandwidths must be positive, got {bandwidths}")
        self.radius, self.sigma, self.bandwidths = int(radius), float(sigma), tuple(float(b) for b in bandwidths)
        self.offsets = [(dy, dx) for dy in range(-radius, radius + 1, step) for dx in range(-radius, radius + 1, step)]
        # Sums over the candidates and over RGB as products with a row of ones: onnxruntime's ReduceSum over a
        # non-last axis took a quarter of this stage's time.
        self.register_buffer("sum_candidates", torch.ones(1, len(self.offsets)), persistent=False)
        self.register_buffer("sum_rgb", torch.ones(1, 3), persistent=False)

    def shifted(self, x: torch.Tensor) -> list[torch.Tensor]:
        """``x`` [N, C, H, W] read at every candidate offset (replicated borders): [N, C, H, W] each. The slice
        bounds are constants counted from both ends, so the graph keeps H and W dynamic."""
        r = self.radius
        p = F.pad(x, (r, r, r, r), mode="replicate")
        return [p[..., r + dy:p.shape[-2] - r + dy, r + dx:p.shape[-1] - r + dx] for dy, dx in self.offsets]

    @staticmethod
    def summed(x: torch.Tensor, ones: torch.Tensor) -> torch.Tensor:
        """[N, C, H, W] -> [N, 1, H, W]: the sum over C, as one MatMul."""
        return torch.matmul(ones, x.flatten(2)).view(x.shape[0], 1, x.shape[2], x.shape[3])

    def forward(self, disparity: torch.Tensor, left: torch.Tensor) -> torch.Tensor:
        candidates = torch.cat(self.shifted(disparity), 1)  # [N, K, H, W]
        distance = torch.cat([self.summed((c - left) * (c - left), self.sum_rgb) for c in self.shifted(left)], 1)
        colour = torch.exp(distance * (-0.5 / self.sigma ** 2))  # [N, K, H, W]; the pixel's own weight is 1
        mode = self.summed(colour * candidates, self.sum_candidates) / self.summed(colour, self.sum_candidates)
        for b in self.bandwidths:
            # The floor keeps the division defined where every candidate is far from the mode.
            offset = candidates - mode
            weight = colour * torch.exp(offset * offset * (-0.5 / b ** 2)) + 1e-12
            mode = self.summed(weight * candidates, self.sum_candidates) / self.summed(weight, self.sum_candidates)
        return mode  # [N, 1, H, W]
