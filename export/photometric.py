"""Photometric refinement: a fixed local block match around the network's disparity (beyond the paper).

The network's disparity comes from a cost volume at 1/4 resolution; its sub-pixel answer is a soft-argmin that
reaches full resolution only through an upsample and HFDO's residual. This stage goes back to the pixels: it warps
the right view by ``d + o`` for the integer offsets ``o`` in ``[-radius, radius]``, scores each offset
by an ``window`` x ``window`` mean of absolute differences of the grey images with their local mean removed
(zero-mean SAD, robust to the gain and colour differences between two endoscope cameras), optionally takes the least
such mean over the windows shifted by up to ``shift // 2`` px (shiftable windows), puts a parabola through
each offset's cost and its neighbours' and moves the disparity to the softmax-weighted mean of the parabolas'
vertices. No weights: average pools, gathers, reductions and exponentials, so the graph stays plain ONNX. Not in
the release, and not trained: it runs in eval mode only.

Why a softmax and not argmin plus one parabola (which scored within a few hundredths of a pixel of it): argmin
jumps between two distant offsets whose costs tie, so two runtimes whose upstream disparities differ by 1e-4 px gave
answers up to 7 px apart on 1 % of the pixels of a random pair. The softmax is continuous in the costs. Its
temperature follows each pixel's own cost spread (mean minus min), so a clear minimum decides, while a flat cost
(no texture: no evidence) spreads the weights evenly over the symmetric offsets and leaves the disparity as it was.
The vertices carry the sub-pixel part: a softmax over integer offsets alone pulls every answer towards an integer.

Shiftable windows (Scharstein and Szeliski 2002, Sec. 4) let a pixel near a depth edge be scored by a window that
lies on its own side of it, the classic remedy for foreground fattening; here they lowered the EPE mostly away from
edges (docs/accuracy.md). They are one MaxPool of the negated costs: plain ONNX, continuous in the costs.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# ITU-R BT.601 luma weights, for RGB input.
GREY_WEIGHTS = (0.299, 0.587, 0.114)


class BoxMean(nn.Module):
    """k x k mean with replicated borders (OpenCV's ``blur`` with BORDER_REPLICATE), as two 1-D average pools."""

    def __init__(self, size: int) -> None:
        super().__init__()
        if size < 1 or size % 2 == 0:
            raise ValueError(f"box size must be odd and >= 1, got {size}")
        self.size = size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        r = self.size // 2
        x = F.avg_pool2d(F.pad(x, (r, r, 0, 0), mode="replicate"), (1, self.size), stride=1)
        return F.avg_pool2d(F.pad(x, (0, 0, r, r), mode="replicate"), (self.size, 1), stride=1)


def shifted_samples(image: torch.Tensor, columns: torch.Tensor, shifts: range) -> dict[int, torch.Tensor]:
    """``image`` [N, 1, H, W] read at ``columns - j`` [N, 1, H, W] for every integer j in ``shifts``, linearly
    interpolated along the row, with positions outside the image reading its first or last column (GridSample's
    border mode). The shifts share one floor and one fraction, so each costs two GatherElements along W and two
    passes: the warp is horizontal only, and onnxruntime's CPU GridSample ran it 3-4x slower."""
    w = image.shape[-1]
    x0 = columns.floor()
    t = columns - x0  # [N, 1, H, W] in [0, 1)
    index = x0.long()
    taps = {j: image.gather(-1, (index - j).clamp(0, w - 1)) for j in range(shifts.start - 1, shifts.stop)}
    # Reading at x - j interpolates between the taps at floor(x) - j and floor(x) - j + 1; where both are clamped to
    # the same end column the read is that column, as the border mode has it.
    return {j: taps[j] * (1.0 - t) + taps[j - 1] * t for j in shifts}


class PhotometricRefinement(nn.Module):
    """[N, 3, H, W] left, right (RGB in [0, 1]) and [N, 1, H, W] disparity (px) -> refined [N, 1, H, W] disparity.

    Args:
        radius: the offsets are the integers -radius..radius (px) around the network's disparity; the soft-argmin
            interpolates between them.
        window: side of the square window the absolute differences are averaged over (odd).
        temperature: softmax temperature as a fraction of each pixel's cost spread (mean minus min over offsets).
        floor: added to the scaled spread (cost units: grey levels in [0, 1]) so that a flat cost gives even weights,
            and the least curvature a parabola may have. Where the spread is small the softmax is steep in the costs:
            at 1e-4 it turned onnxruntime's 2e-4 px rounding differences into 1.2e-3 px on 1 % of a random pair's
            pixels, at 1e-3 into 8.8e-4 (before ``presmooth``; docs/accuracy.md has what it costs).
        agreement_centre, agreement_width: the photometric agreement (:meth:`refine_with_agreement`) is
            ``sigmoid((centre - ratio) / width)`` of the residual ratio (numbers in docs/accuracy.md).
        texture_floor: grey level added to the window's texture before dividing by it: three 8-bit levels, about
            sensor noise, so that a window of noise alone (a bare instrument) neither agrees nor disagrees by it.
        presmooth: side of the box the grey views are smoothed by first (1: not at all). Pixel-scale texture makes
            the warped costs steep in the disparity, and the softmax turns that steepness into amplified rounding
            differences between runtimes: a 3x3 box took them from 1.4e-3 to 3.5e-4 px on a random pair (99th
            percentile); real frames, smooth at that scale, barely change (docs/accuracy.md).
        shift: side of the square of window centres around each pixel whose least cost each offset takes (odd; 1:
            the centred window only). The agreement still scores the centred window: a shifted one could step off a
            half-occlusion and hide its mismatch.
    """

    def __init__(self, radius: int = 4, window: int = 11, temperature: float = 0.2, floor: float = 1e-3,
                 agreement_centre: float = 1.0, agreement_width: float = 0.1, texture_floor: float = 3.0 / 255.0,
                 presmooth: int = 3, shift: int = 1) -> None:
        super().__init__()
        if radius < 1:
            raise ValueError("the refinement needs at least three offsets (radius >= 1)")
        self.shifts = range(-int(radius) - 1, int(radius) + 2)  # one beyond either end, for the parabolas
        self.temperature, self.floor = float(temperature), float(floor)
        self.agreement_centre, self.agreement_width = float(agreement_centre), float(agreement_width)
        self.texture_floor = float(texture_floor)
        if shift < 1 or shift % 2 == 0:
            raise ValueError(f"shift must be odd and >= 1, got {shift}")
        self.shift = int(shift)
        self.box = BoxMean(window)
        self.presmooth = BoxMean(presmooth)
        self.register_buffer("offsets", torch.tensor(list(self.shifts)[1:-1], dtype=torch.float32), persistent=False)
        self.register_buffer("grey", torch.tensor(GREY_WEIGHTS).view(1, 3, 1, 1), persistent=False)

    def zero_mean_grey(self, image: torch.Tensor) -> torch.Tensor:
        g = self.presmooth((image * self.grey).sum(1, keepdim=True))  # [N, 1, H, W]
        return g - self.box(g)

    def costs(self, left: torch.Tensor, right: torch.Tensor,
              disparity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """([N, K, H, W] windowed mean |left - right warped by disparity + offset_k| of the zero-mean grey views,
        [N, 1, H, W] the windowed mean |left| of the zero-mean grey left view: its texture)."""
        gl, gr = self.zero_mean_grey(left), self.zero_mean_grey(right)  # [N, 1, H, W]
        w = gl.shape[-1]
        columns = torch.arange(w, dtype=gl.dtype, device=gl.device).view(1, 1, 1, w) - disparity  # right-view x
        warped = shifted_samples(gr, columns, self.shifts)
        return self.box(torch.cat([(gl - warped[j]).abs() for j in self.shifts], 1)), self.box(gl.abs())

    def shifted_minimum(self, cost: torch.Tensor) -> torch.Tensor:
        """[N, K, H, W] centred-window costs -> the least over the ``shift`` x ``shift`` window centres around each
        pixel that lie in the image (MaxPool's padding never wins a max)."""
        if self.shift == 1:
            return cost
        return -F.max_pool2d(-cost, self.shift, stride=1, padding=self.shift // 2)

    def forward(self, left: torch.Tensor, right: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
        return self.refine_with_agreement(left, right, disparity)[0]

    def refine_with_agreement(self, left: torch.Tensor, right: torch.Tensor,
                              disparity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(refined disparity, photometric agreement) [N, 1, H, W] each. The agreement is near 1 where the views
        match at the refined disparity and near 0 where they do not (half-occlusions, gross errors): it scores the
        residual ratio, the softmax-weighted window cost over the window's texture, which does not depend on the
        image's contrast. A textureless window has no residual and no texture: it agrees, and the network's
        confidence decides there."""
        centred, texture = self.costs(left, right, disparity)  # [N, K + 2, H, W]: the offsets and one more either side
        cost = self.shifted_minimum(centred)
        c0, c1, c2 = cost[:, :-2], cost[:, 1:-1], cost[:, 2:]  # [N, K, H, W] each: neighbours of every offset
        # Vertex of the parabola through each offset's cost and its neighbours' (|vertex| <= 1/2 px).
        vertex = (0.5 * (c0 - c2) / (c0 - 2.0 * c1 + c2).clamp_min(self.floor)).clamp(-0.5, 0.5)
        lowest = c1.amin(1, keepdim=True)  # [N, 1, H, W]
        scale = self.temperature * (c1.mean(1, keepdim=True) - lowest) + self.floor
        # A softmax written out: onnxruntime's Softmax over a non-last axis transposes and ran 10x slower. The
        # exponents are <= 0 (the minimum is subtracted), so nothing overflows.
        weights = torch.exp((lowest - c1) / scale)  # [N, K, H, W]
        total = weights.sum(1, keepdim=True)
        position = self.offsets.view(1, -1, 1, 1) + vertex
        residual = (weights * centred[:, 1:-1]).sum(1, keepdim=True) / total  # expected centred cost, same weights
        ratio = residual / (texture + self.texture_floor)
        agreement = torch.sigmoid((self.agreement_centre - ratio) / self.agreement_width)
        return disparity + (weights * position).sum(1, keepdim=True) / total, agreement
