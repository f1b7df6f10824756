"""A latency budget (``DepthEstimator(latency_ms=...)``) turned into a speed preset, by measuring this machine.

The network's time on a CPU depends on the machine, its load and the input size, so the budget is not converted by
a formula: each rung of ``cascade.LATENCY_LADDER`` (fastest first) runs the whole ``predict`` on a synthetic pair of
the input's size until one is too slow, and the last that fitted is kept for that size.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable

import cv2
import numpy as np

from .cascade import LATENCY_LADDER, Preset, budget_size

log = logging.getLogger(__name__)


def choose_preset(run: Callable[[np.ndarray, np.ndarray, tuple[int, int], Preset], object], width: int, height: int,
                  full: tuple[int, int], budget_ms: float) -> Preset:
    """The largest rung whose ``run(left, right, network size, rung)`` on a ``width`` x ``height`` textured pair
    takes at most ``budget_ms``; the smallest, with a warning, where none does. ``full``: the network size with no
    bound (the ladder stops there)."""
    left, right = textured_pair(width, height)
    chosen = LATENCY_LADDER[0]
    for rung in LATENCY_LADDER:
        size = budget_size(full, rung.network_pixels)
        run(left, right, size, rung)  # the first run at a shape pays onnxruntime's set-up
        start = time.perf_counter()
        run(left, right, size, rung)
        ms = (time.perf_counter() - start) * 1e3
        log.info("latency: %dx%d network for %dx%d pairs takes %.0f ms", *size, width, height, ms)
        if ms > budget_ms:
            break
        chosen = rung
        if size == full:
            break  # already the full network
    if chosen == LATENCY_LADDER[0] and ms > budget_ms:
        log.warning("latency_ms %g: even the smallest network takes %.0f ms per %dx%d pair; using it",
                    budget_ms, ms, width, height)
    return chosen


def textured_pair(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """A BGR pair of smoothed noise, the right view the left moved 16 px: the latency measurement's input, textured
    so that the row fit and the refinement take their usual paths."""
    rng = np.random.default_rng(0)
    noise = cv2.GaussianBlur(rng.random((height, width + 16)).astype(np.float32), (0, 0), 2.0)
    grey = cv2.normalize(noise, None, 40, 215, cv2.NORM_MINMAX).astype(np.uint8)
    left, right = grey[:, 16:], grey[:, :-16]
    return (np.ascontiguousarray(np.repeat(left[..., None], 3, 2)),
            np.ascontiguousarray(np.repeat(right[..., None], 3, 2)))
