"""The graph's edge snap (``export/edge_snap.py``) in numpy, for the cascade's last level.

A disparity brought up from a smaller network ramps across depth edges over as many pixels as the network's pixels
were larger. The snap moves a pixel to the mode of its neighbours' disparities weighted by how alike their colours
are to its own (a few mean-shift steps with a shrinking kernel), which picks one side of an edge. It runs only where
the disparity bends by more than ``min_spread`` px (:func:`edge_pixels`): elsewhere the mode is the pixel's own
value to within that, and the work (25 candidates, four weighted means) is paid only at the edges. At those pixels
the arithmetic is the graph module's (``tests/test_edge_snap_runtime.py``).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .photometric import run_parallel

# Edge pixels per chunk of work: a chunk's candidates (25 x n float32, several of them) stay within the caches.
_CHUNK = 16384


@dataclass(frozen=True)
class SnapSettings:
    """The snap's constants; the defaults are the shipped graph's (``rresm_small``'s ``snap_*``).

    Args:
        radius: candidates at offsets -radius..radius px on both axes, in steps of ``step``.
        step: spacing of the candidate grid (px); radius must be a multiple of it.
        sigma: RGB distance (in [0, 1]) at which a candidate's colour weight is exp(-1/2) of the pixel's own.
        bandwidths: the disparity kernel's width (px) per mean-shift step, widest first.
        min_spread: pixels whose disparity bends by at most this (px, :func:`edge_pixels`) are left as they are.
    """

    radius: int = 12
    step: int = 6
    sigma: float = 0.1
    bandwidths: tuple[float, ...] = (8.0, 4.0, 2.0)
    min_spread: float = 0.5

    def __post_init__(self) -> None:
        if self.radius < 1 or self.step < 1 or self.radius % self.step:
            raise ValueError(f"radius must be a positive multiple of step, got {self.radius}, {self.step}")
        if not self.bandwidths or min(self.bandwidths) <= 0:
            raise ValueError(f"bandwidths must be positive, got {self.bandwidths}")

    @property
    def offsets(self) -> list[tuple[int, int]]:
        r, s = self.radius, self.step
        return [(dy, dx) for dy in range(-r, r + 1, s) for dx in range(-r, r + 1, s)]


def edge_pixels(disparity: np.ndarray, settings: SnapSettings = SnapSettings()) -> np.ndarray:
    """Boolean H x W: where the disparity bends, more than ``min_spread`` px away from the mean of its two
    neighbours ``step`` or ``radius`` px away along a row or a column (replicated borders). A plane, however steep,
    does not bend; a depth edge within the candidate grid does, and only there can the mode differ from the pixel's
    own value by more than the bend."""
    r = settings.radius
    padded = cv2.copyMakeBorder(disparity, r, r, r, r, cv2.BORDER_REPLICATE)
    h, w = disparity.shape
    centre = padded[r:r + h, r:r + w]
    bend = np.zeros((h, w), np.float32)
    for k in sorted({settings.step, r}):
        across = 0.5 * (padded[r:r + h, r - k:r - k + w] + padded[r:r + h, r + k:r + k + w])
        down = 0.5 * (padded[r - k:r - k + h, r:r + w] + padded[r + k:r + k + h, r:r + w])
        np.maximum(bend, np.abs(centre - across), out=bend)
        np.maximum(bend, np.abs(centre - down), out=bend)
    return bend > settings.min_spread


def snap(disparity: np.ndarray, image: np.ndarray, settings: SnapSettings = SnapSettings(),
         threads: int | None = None) -> np.ndarray:
    """``disparity`` (H x W px) with its edge pixels (:func:`edge_pixels`) moved to the colour-weighted mode of
    their neighbours' disparities in ``image`` (uint8 H x W x 3, either colour order: the weights depend on RGB
    distances alone), in chunks of pixels on ``threads`` threads (None: OpenCV's thread count)."""
    if image.shape[:2] != disparity.shape or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"snap needs an H x W disparity and an H x W x 3 image, got {disparity.shape}, {image.shape}")
    d = np.ascontiguousarray(disparity, dtype=np.float32)
    out = d.copy()
    ys, xs = np.nonzero(edge_pixels(d, settings))
    if ys.size == 0:
        return out
    r = settings.radius
    colours = cv2.copyMakeBorder(image, r, r, r, r, cv2.BORDER_REPLICATE).astype(np.float32) / np.float32(255.0)
    padded = cv2.copyMakeBorder(d, r, r, r, r, cv2.BORDER_REPLICATE)
    chunks = [slice(a, a + _CHUNK) for a in range(0, ys.size, _CHUNK)]

    def run(chunk: slice) -> None:
        y, x = ys[chunk] + r, xs[chunk] + r
        out[y - r, x - r] = _mode(padded, colours, y, x, settings)

    run_parallel(run, chunks, threads)
    return out


def _mode(padded: np.ndarray, colours: np.ndarray, y: np.ndarray, x: np.ndarray, s: SnapSettings) -> np.ndarray:
    """The colour-weighted mode of the candidates around the padded pixels (y, x): n values, px."""
    own = colours[y, x]  # n x 3
    candidates = np.stack([padded[y + dy, x + dx] for dy, dx in s.offsets])  # K x n
    distance = np.stack([np.square(colours[y + dy, x + dx] - own).sum(-1) for dy, dx in s.offsets])
    colour = np.exp(distance * np.float32(-0.5 / s.sigma ** 2))  # K x n; the pixel's own weight is 1
    mode = (colour * candidates).sum(0) / colour.sum(0)
    for b in s.bandwidths:
        offset = candidates - mode
        # The floor keeps the division defined where every candidate is far from the mode.
        weight = colour * np.exp(offset * offset * np.float32(-0.5 / b ** 2)) + np.float32(1e-12)
        mode = (weight * candidates).sum(0) / weight.sum(0)
    return mode
