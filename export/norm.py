"""Instance normalisation written out in two passes, so that the exported graph is as exact as PyTorch."""
from __future__ import annotations

import torch
from torch import nn


class InstanceNorm(nn.Module):
    """``nn.InstanceNorm{2,3}d(affine=False)`` over all spatial axes: (x - mean) / sqrt(var + eps).

    Exported, ``nn.InstanceNorm3d`` becomes onnxruntime's InstanceNormalization kernel, which is about 20x less exact
    than PyTorch's in fp32 (measured: 7.3e-5 vs 3.5e-6 max error on unit-variance data of mean 30), and a plain
    ReduceMean over all of D x H x W no better (4.3e-4 vs 1.2e-6 on the trained model's MCA input): through the
    trained hourglass that grew to 6e-3 px of disparity. Here the mean is taken out first, the variance is that of
    the residual, and every mean goes one axis at a time.
    """

    def __init__(self, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        centred, scale = self.centred_and_scale(x)
        return centred * scale

    def centred_and_scale(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(x - mean [N, C, ...], 1 / sqrt(var + eps) [N, C, 1, ..., 1]): the normalised input is their product, which
        a caller that multiplies by more factors anyway (MCA) can fold into its own product, one pass fewer."""
        centred = x - _mean(x)  # [N, C, ...]
        # The squares summed inside the reduction over the last axis (ReduceL2 in the graph, then squared on the
        # reduced tensor): the squared volume is never written, one pass over it fewer.
        w = x.shape[-1]
        squares = torch.linalg.vector_norm(centred, 2, dim=-1, keepdim=True).square() / w  # [N, C, ..., 1]
        return centred, torch.rsqrt(_mean(squares) + self.eps)


def _mean(x: torch.Tensor) -> torch.Tensor:
    """Mean over the spatial axes, one axis at a time ([N, C, 1, ..., 1]): the same number, but onnxruntime's
    ReduceMean adds up sequentially in fp32, and a running sum of 73,728 terms (48 x 32 x 48) loses ~1e-4 where
    sums of at most a few hundred do not."""
    for axis in range(x.dim() - 1, 1, -1):
        x = x.mean(axis, keepdim=True)
    return x
