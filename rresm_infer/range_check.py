"""Disparities beyond the network's range: found by a second, smaller pass, and kept out of ``valid``.

The network's disparity ends at ``max_disparity`` (its cost volume's last plane). A scene nearer than that does not
pile up at the top: the network matches each pixel to some repetition of the texture within its range and can be
confident about it, so the "at max_disparity" warning stays silent and the wrong depth looks right. What the first
pass does show is a symptom: much of the content under the confidence threshold, or a share of it near the top of
the range. Only then does a pass at a quarter of the network's size run, where the same planes reach four times as
far; the pixels it puts at or beyond the first pass's range, with its own confidence, are not valid.
"""
from __future__ import annotations

import cv2
import numpy as np

# The symptoms: over this share of the content under min_confidence ...
LOW_CONFIDENCE_SHARE = 0.15
# ... or over this share at TOP_OF_RANGE of the range or above.
TOP_SHARE = 0.01
TOP_OF_RANGE = 0.9
# The probe runs at the network's size divided by this (its range in input pixels is that many times the first's),
# but no smaller than PROBE_MIN_SIDE on its shorter side; where that leaves it under MIN_REACH times the first
# pass's range, it is not worth running.
PROBE_SHRINK = 4
PROBE_MIN_SIDE = 64
MIN_REACH = 1.5


def range_symptom(disparity: np.ndarray, confidence: np.ndarray, content: np.ndarray, max_disparity: float,
                  min_confidence: float) -> bool:
    """Whether the first pass looks like a scene partly beyond its range (see the module's docstring)."""
    n = int(np.count_nonzero(content))
    if n == 0:
        return False
    low = np.count_nonzero(content & (confidence < min_confidence))
    top = np.count_nonzero(content & (disparity >= TOP_OF_RANGE * max_disparity))
    return low > LOW_CONFIDENCE_SHARE * n or top > TOP_SHARE * n


def probe_size(net_size: tuple[int, int]) -> tuple[int, int] | None:
    """(width, height) of the probe for a network run at ``net_size``, or None where it would not reach
    MIN_REACH times as far."""
    nw, nh = net_size
    shrink = min(float(PROBE_SHRINK), min(nw, nh) / PROBE_MIN_SIDE)
    if shrink < MIN_REACH:
        return None
    return max(1, int(round(nw / shrink))), max(1, int(round(nh / shrink)))


def beyond_range(probe_disparity: np.ndarray, probe_confidence: np.ndarray, max_disparity: float,
                 min_confidence: float) -> np.ndarray:
    """Pixels the probe (disparity and confidence on the input grid) puts at or beyond ``max_disparity``, the
    first pass's range in input pixels (bool H x W): each connected region of them where the probe is confident
    somewhere (``min_confidence``). A hysteresis: at a quarter of the size the probe is less sure of each pixel
    than of the region, and a region it is nowhere sure of (a badly calibrated pair's noise) stays."""
    weak = (probe_disparity >= max_disparity).astype(np.uint8)
    strong = weak.astype(bool) & (probe_confidence >= min_confidence)
    if not strong.any():
        return strong
    count, labels = cv2.connectedComponents(weak, connectivity=8)
    keep = np.zeros(count, bool)
    keep[np.unique(labels[strong])] = True
    keep[0] = False
    return keep[labels]


def beyond_range_warning(beyond: np.ndarray, probe_disparity: np.ndarray, max_disparity: float) -> str | None:
    count = int(np.count_nonzero(beyond))
    if count == 0:
        return None
    median = float(np.median(probe_disparity[beyond]))
    return (f"{count} pixels ({count / beyond.size:.1%}) lie beyond the network's {max_disparity:.0f} px range "
            f"(a pass at a smaller size puts them near {median:.0f} px): not valid; the scene is too close for this "
            "baseline at this size")
