"""Disparity regression: a 3D head per stage, then the soft-argmin expectation over disparities."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .aggregation import convbn3d


class DisparityHead(nn.Module):
    """[N, c, D, h, w] cost features -> [N, 1, H, W] disparity in pixels of the full-resolution input.

    mode "full" (the release): trilinear upsample of the cost to [max_disp, H, W], softmax over all max_disp
    disparities, expectation over d = 0..max_disp-1. Memory: max_disp x H x W floats (1 GB at 1024x1280).
    mode "quarter": softmax over the D = max_disp/4 planes at 1/4, expectation of 4 d, a fixed [1 2 1] / 4 blur in H
    and W, bilinear upsample of the disparity map; 16 x less memory and work, at the cost of sub-quarter-pixel detail
    that HFDO is there to restore. The blur has a zero at the 1/4 grid's Nyquist frequency: the hourglass's last
    stride-2 ConvTranspose3d (k3, the release's) gives even and odd 1/4 positions different tap counts, and trained
    models keep a period-2 checkerboard there that "full" mode's trilinear upsample of the cost hides but a bilinear
    upsample of the disparity shows as a period-8 grid of about +-1 px (measured: the blur alone, added to a
    1200-step model without retraining, took its EPE on four held-out synthetic pairs from 1.88 to 1.70 px).
    """

    def __init__(self, c: int, max_disp: int, mode: str = "full") -> None:
        super().__init__()
        if mode not in ("full", "quarter"):
            raise ValueError(f"unknown regression mode {mode!r}")
        self.max_disp, self.mode = max_disp, mode
        self.head = nn.Sequential(convbn3d(c, c), nn.Conv3d(c, 1, 3, 1, 1, bias=False))
        taps = torch.tensor([1.0, 2.0, 1.0]) / 4.0
        # Not in the state dict: a fixed filter, like HFDO's Haar kernels, but nothing a checkpoint needs to carry.
        self.register_buffer("smooth", (taps[:, None] * taps[None, :])[None, None], persistent=False)

    def forward(self, cost: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        centred, offset = self.centred(cost, size)
        return centred + offset  # [N, 1, H, W]

    def centred(self, cost: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """The disparity as (D - m, m), m its per-image mean [N, 1, 1, 1]: the same map, carried centred.

        The blur and the bilinear upsample have weights that sum to one, so they pass a constant through and
        commute with subtracting it: exact in real arithmetic. Why: a runtime that runs this tail in bf16 (OpenVINO
        on AMX) rounds each value to 8 bits of mantissa, a step of 0.5 px at 64-128 px but 1/16 px within 8 px of the
        mean; HFDO adds m back last (measured, OpenVINO bf16: mean disparity change 0.065 / 0.133 px -> 0.047 /
        0.042 px on Middlebury / SCARED d1k1; onnxruntime f32 moved by at most 2.3e-5 px).
        """
        logits = self.head(cost)  # [N, 1, D, h, w]
        if self.mode == "full":
            logits = F.interpolate(logits, size=(self.max_disp, *size), mode="trilinear", align_corners=False)
            prob = torch.softmax(logits[:, 0], 1)  # [N, max_disp, H, W]
            values = torch.arange(self.max_disp, dtype=prob.dtype, device=prob.device)
            disp = (prob * values.view(1, -1, 1, 1)).sum(1, keepdim=True)  # [N, 1, H, W]
            offset = disp.mean((2, 3), keepdim=True)  # [N, 1, 1, 1]
            return disp - offset, offset
        prob = torch.softmax(logits[:, 0], 1)  # [N, D, h, w]
        scale = self.max_disp / prob.shape[1]
        values = torch.arange(prob.shape[1], dtype=prob.dtype, device=prob.device) * scale
        disp = (prob * values.view(1, -1, 1, 1)).sum(1, keepdim=True)  # [N, 1, h, w], full-resolution pixels
        offset = disp.mean((2, 3), keepdim=True)  # [N, 1, 1, 1]
        disp = F.conv2d(F.pad(disp - offset, (1, 1, 1, 1), mode="replicate"), self.smooth)  # [N, 1, h, w]
        return F.interpolate(disp, size=size, mode="bilinear", align_corners=False), offset  # [N, 1, H, W]
