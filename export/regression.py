"""Disparity regression: a 3D head per stage, then the soft-argmin expectation over disparities."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .aggregation import convbn3d

# Half-width (full-resolution px) of the confidence window: +-8 px is +-2 planes at 1/4 resolution, +-8 planes in
# "full" mode. Chosen by AUSE against +-4 and +-12 px, the normalised entropy, the peak probability and the spread
# (numbers in docs/accuracy.md).
CONFIDENCE_RADIUS_PX = 8.0
QUARTER_PLANE_PX = 4.0  # the cost volume has max_disparity / 4 planes (rresm.py): 4 px apart
HEAD_CONFIDENCE_DEFINITION = (
    "largest softmax mass of the network's disparity distribution (pred1 head, before HFDO and the photometric "
    "refinement) within any window of +-8 px (+-2 planes at 1/4 resolution), bilinearly upsampled; 1 = one sharp "
    "peak, low = flat or two-peaked"
)


class DisparityHead(nn.Module):
    """[N, c, D, h, w] cost features -> [N, 1, H, W] disparity in pixels of the full-resolution input.

    mode "full" (the release): trilinear upsample of the cost to [max_disp, H, W], softmax over all max_disp
    disparities, expectation over d = 0..max_disp-1. Memory: max_disp x H x W floats (1 GB at 1024x1280).
    mode "quarter": softmax over the D = max_disp/4 planes at 1/4, expectation of 4 d, a fixed [1 2 1] / 4 blur in H
    and W, then the upsampling of the disparity map; 16 x less memory and work, at the cost of sub-quarter-pixel
    detail that HFDO is there to restore.
    """

    def __init__(self, c: int, max_disp: int, mode: str = "full", window: int = 0, sharpness: float = 20.0,
                 upsample: nn.Module | None = None) -> None:
        """
        Args:
            c: channels of the cost features.
            max_disp: disparities 0..max_disp-1 in full-resolution pixels.
            mode: "full" or "quarter" (above).
            window: 0 = the expectation over every plane; r > 0 = :func:`mode_window_expectation` over windows of
                2 r + 1 planes ("quarter" mode only).
            sharpness: how hard the window choice is (``mode_window_expectation``'s beta).
            upsample: "quarter" mode's 1/4 -> full step, given (disparity, context); None = bilinear.
        """
        super().__init__()
        if mode not in ("full", "quarter"):
            raise ValueError(f"unknown regression mode {mode!r}")
        if (window or upsample is not None) and mode != "quarter":
            raise ValueError("a regression window or a learned upsampling needs mode 'quarter'")
        self.max_disp, self.mode, self.window, self.sharpness = max_disp, mode, window, float(sharpness)
        self.upsample = upsample
        self.head = nn.Sequential(convbn3d(c, c), nn.Conv3d(c, 1, 3, 1, 1, bias=False))
        taps = torch.tensor([1.0, 2.0, 1.0]) / 4.0
        # NOTE: the hourglass's last stride-2 ConvTranspose3d (k3) gives even and odd 1/4 positions different tap
        # counts, and trained models keep that period-2 checkerboard; this blur has its zero at the 1/4 grid's
        # Nyquist frequency and removes it (docs/model.md has what it measured). Not in the state dict: a fixed
        # filter, like HFDO's Haar kernels, that no checkpoint needs to carry.
        self.register_buffer("smooth", (taps[:, None] * taps[None, :])[None, None], persistent=False)

    def forward(self, cost: torch.Tensor, size: tuple[int, int], context: torch.Tensor | None = None) -> torch.Tensor:
        centred, offset = self.centred(cost, size, context)
        return centred + offset  # [N, 1, H, W]

    def centred(self, cost: torch.Tensor, size: tuple[int, int],
                context: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The disparity as (D - m, m), m its per-image mean [N, 1, 1, 1]: the same map, carried centred.

        The blur and the bilinear upsample have weights that sum to one, so they pass a constant through and
        commute with subtracting it: exact in real arithmetic. Why: a runtime that runs this tail in bf16 (OpenVINO
        on AMX) rounds each value to 8 bits of mantissa, a step of 0.5 px at 64-128 px but 1/16 px within 8 px of the
        mean; HFDO adds m back last (measured, OpenVINO bf16: mean disparity change 0.065 / 0.133 px -> 0.047 /
        0.042 px on Middlebury / SCARED d1k1; onnxruntime f32 moved by at most 2.3e-5 px).
        """
        return self.regress(self.probabilities(cost, size), size, context)

    def centred_with_confidence(
        self, cost: torch.Tensor, size: tuple[int, int], context: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`centred` and the confidence [N, 1, H, W] of the same softmax: one head pass for both."""
        prob = self.probabilities(cost, size)
        centred, offset = self.regress(prob, size, context)
        return centred, offset, self.confidence(prob, size)

    def probabilities(self, cost: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """The softmax over disparity planes: [N, max_disp, H, W] in "full" mode, [N, D, h, w] in "quarter"."""
        logits = self.head(cost)  # [N, 1, D, h, w]
        if self.mode == "full":
            logits = F.interpolate(logits, size=(self.max_disp, *size), mode="trilinear", align_corners=False)
        return channel_softmax(logits[:, 0])

    def regress(self, prob: torch.Tensor, size: tuple[int, int],
                context: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The soft-argmin of ``prob``, centred as :meth:`centred` returns it; ``context`` [N, C, h, w] feeds a
        learned upsampling (its weights sum to one too, so centring still commutes with it)."""
        if self.mode == "full":
            values = torch.arange(self.max_disp, dtype=prob.dtype, device=prob.device)
            disp = (prob * values.view(1, -1, 1, 1)).sum(1, keepdim=True)  # [N, 1, H, W]
            offset = disp.mean((2, 3), keepdim=True)  # [N, 1, 1, 1]
            return disp - offset, offset
        scale = self.max_disp / prob.shape[1]
        values = torch.arange(prob.shape[1], dtype=prob.dtype, device=prob.device).view(1, -1, 1, 1) * scale
        if self.window:
            disp = mode_window_expectation(prob, values, self.window, self.sharpness)  # [N, 1, h, w]
        else:
            disp = (prob * values).sum(1, keepdim=True)  # [N, 1, h, w], full-resolution pixels
        offset = disp.mean((2, 3), keepdim=True)  # [N, 1, 1, 1]
        disp = F.conv2d(F.pad(disp - offset, (1, 1, 1, 1), mode="replicate"), self.smooth)  # [N, 1, h, w]
        if self.upsample is not None:
            if context is None:
                raise ValueError("this head's learned upsampling needs the context feature")
            return self.upsample(disp, context), offset  # [N, 1, H, W]
        return F.interpolate(disp, size=size, mode="bilinear", align_corners=False), offset  # [N, 1, H, W]

    def confidence(self, prob: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """[N, 1, H, W] in [0, 1]: :func:`window_mass` within +-CONFIDENCE_RADIUS_PX, bilinearly upsampled (weights
        summing to one keep it in [0, 1]; the clamp only absorbs rounding)."""
        spacing = 1.0 if self.mode == "full" else QUARTER_PLANE_PX  # a Python number: the window is the graph's
        mass = window_mass(prob, max(1, round(CONFIDENCE_RADIUS_PX / spacing)))  # [N, 1, h, w]
        if tuple(mass.shape[-2:]) != tuple(size):
            mass = F.interpolate(mass, size=size, mode="bilinear", align_corners=False)  # [N, 1, H, W]
        return mass.clamp(0.0, 1.0)


def channel_softmax(x: torch.Tensor) -> torch.Tensor:
    """Softmax over axis 1, written out: onnxruntime's Softmax over a non-last axis transposes, and took 10x the
    time of these elementwise ops and reductions on [1, 48, 256, 320]. The exponents are <= 0: nothing overflows.
    Half-precision input (training under autocast) is computed in float32, as autocast runs torch.softmax on CUDA:
    sums of 48 probabilities in bf16 would blur the sub-pixel expectation."""
    if x.dtype in (torch.float16, torch.bfloat16):
        x = x.float()
    e = torch.exp(x - x.amax(1, keepdim=True))
    return e / e.sum(1, keepdim=True)


def window_mass(prob: torch.Tensor, radius: int) -> torch.Tensor:
    """[N, P, h, w] distribution over planes -> [N, 1, h, w]: the largest probability mass in any window of
    2 radius + 1 neighbouring planes.

    Why the largest window and not the window around the argmax: the two agree wherever the distribution has one
    peak, and where two peaks tie (a fuzzy boundary, a repeated texture) the argmax jumps between them under
    rounding noise, while this stays continuous in the probabilities, so two runtimes agree to float precision.
    A flat or two-peaked distribution gives a low mass, one sharp peak a mass near 1. Plain ops: an AveragePool
    along the planes and a ReduceMax.
    """
    return window_sums(prob, radius).amax(1, keepdim=True)  # [N, 1, h, w]


def window_sums(x: torch.Tensor, radius: int) -> torch.Tensor:
    """[N, P, h, w] -> [N, P, h, w]: the sum over the 2 radius + 1 planes centred on each plane (zeros beyond the
    ends); one AveragePool along the planes."""
    k = 2 * radius + 1
    return F.avg_pool3d(x[:, None], (k, 1, 1), stride=1, padding=(radius, 0, 0), count_include_pad=True)[:, 0] * k


def mode_window_expectation(prob: torch.Tensor, values: torch.Tensor, radius: int, sharpness: float) -> torch.Tensor:
    """[N, P, h, w] distribution, [1, P, 1, 1] plane values -> [N, 1, h, w]: the expectation within the window of
    2 radius + 1 planes that holds the most mass, the choice made soft.

    Why: the expectation over every plane is pulled towards the middle of the range by the tails (a + bias at small
    disparities) and lands between the two peaks of a fuzzy boundary, on neither surface. Each window (centred on
    a plane) is chosen with weight softmax(sharpness x its mass), each plane weighted by how much of the chosen
    windows covers it, and the expectation taken under prob x that cover: one window's own expectation where one
    holds clearly more, a smooth blend where two tie, so the map stays continuous in the probabilities and two
    runtimes agree to float precision (a hard ArgMax would jump between the peaks). One division, by at least
    the chosen window's mass: no small denominators.
    """
    choice = channel_softmax(sharpness * window_sums(prob, radius))  # [N, P, h, w] over window centres
    weighted = prob * window_sums(choice, radius)  # [N, P, h, w]: the window is symmetric, its cover the same sum
    return (weighted * values).sum(1, keepdim=True) / weighted.sum(1, keepdim=True)
