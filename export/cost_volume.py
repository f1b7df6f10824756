"""Cost volume computation (paper Sec. 3.2): group-wise correlation (GwcNet)."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def groupwise_correlation(left: torch.Tensor, right: torch.Tensor, groups: int) -> torch.Tensor:
    """Per-group channel sum of left * right: [N, C, H, W] x2 -> [N, G, H, W] (a mean when left carries G / C)."""
    n, c, h, w = left.shape
    return (left * right).view(n, groups, c // groups, h, w).sum(2)


def build_gwc_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int, groups: int) -> torch.Tensor:
    """Eq. (1): CV(g, d, y, x) = (G / C) <F_l^g(y, x), F_r^g(y, x - d)>, zero where x < d.

    left, right: [N, C, H, W]; ``max_disp`` disparities at this resolution -> [N, G, D, H, W]. One left zero pad of
    the right features, a slice-multiply-sum per d, a stack: valid for any width, also W < D.
    """
    if left.shape[1] % groups:
        raise ValueError(f"{left.shape[1]} feature channels do not split into {groups} groups")
    # NOTE: this form exports to a small, fast ONNX graph, where in-place slice assignment gives thousands of nodes
    # and unfold does not export. The factor G / C goes on the left features once, not on each of the D products: in
    # an int8 QDQ graph they then reach the D Muls from a float Mul, not from a DequantizeLinear that onnxruntime
    # would copy once per consumer (docs/speed.md).
    w = left.shape[-1]
    left = left * (groups / int(left.shape[1]))  # int(): a constant in the graph, not a Shape-Gather-Div chain
    right = F.pad(right, (max_disp - 1, 0))  # [N, C, H, W + D - 1]; the zeros give CV = 0 where x < d
    planes = [
        groupwise_correlation(left, right[..., max_disp - 1 - d : max_disp - 1 - d + w], groups)  # [N, G, H, W]
        for d in range(max_disp)
    ]
    return torch.stack(planes, 2)  # [N, G, D, H, W]
