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

    left, right: [N, C, H, W]; ``max_disp`` disparities at this resolution -> [N, G, D, H, W].
    Written as one left zero pad of the right features, then a loop over d of slice-multiply-sum, then a stack:
    this exports to a small ONNX graph that runs fast, unlike in-place slice assignment (thousands of nodes) or
    ``unfold`` (not exportable), and stays valid for any width, also W < D.
    The factor G / C multiplies the left features once rather than each of the D products: in an int8 QDQ graph
    the left features then reach the D Muls from that float Mul, not from a DequantizeLinear, which onnxruntime
    would copy once per consumer (D dequantisations of the feature map, 30 ms of 124 at 512x640).
    """
    if left.shape[1] % groups:
        raise ValueError(f"{left.shape[1]} feature channels do not split into {groups} groups")
    w = left.shape[-1]
    left = left * (groups / int(left.shape[1]))  # int(): a constant in the graph, not a Shape-Gather-Div chain
    right = F.pad(right, (max_disp - 1, 0))  # [N, C, H, W + D - 1]; the zeros give CV = 0 where x < d
    planes = [
        groupwise_correlation(left, right[..., max_disp - 1 - d : max_disp - 1 - d + w], groups)  # [N, G, H, W]
        for d in range(max_disp)
    ]
    return torch.stack(planes, 2)  # [N, G, D, H, W]
