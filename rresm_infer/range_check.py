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

from .photometric import RefinementSettings, zero_mean_grey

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


def matched_better(candidate: np.ndarray, probe_disparity: np.ndarray, disparity: np.ndarray, left: np.ndarray,
                   right: np.ndarray, color_order: str = "BGR") -> np.ndarray:
    """The regions of ``candidate`` (bool H x W) where the probe's disparity matches the rectified views better than
    the first pass's: their windowed mean absolute difference, zero-mean grey, as the photometric refinement takes
    it, lower at most of the region's pixels that both read inside the right view.

    The probe at a quarter of the size is sometimes as confidently wrong as the first pass beyond its range (a
    patch at twice the disparity, a repetition of the texture); the views themselves say which of the two is right.
    """
    if not candidate.any():
        return candidate
    settings = RefinementSettings()
    gl, gr = (zero_mean_grey(v, settings, color_order) for v in (left, right))
    probe_cost, first_cost = (_matching_cost(gl, gr, d, settings.window) for d in (probe_disparity, disparity))
    count, labels = cv2.connectedComponents(candidate.astype(np.uint8), connectivity=8)
    both = np.isfinite(probe_cost) & np.isfinite(first_cost)  # NaN compares False: the pixel is not counted
    # Per region at once (a noisy probe makes hundreds): how many of its pixels compare, how many the probe wins.
    compared = np.bincount(labels[both], minlength=count)
    won = np.bincount(labels[both & (probe_cost < first_cost)], minlength=count)
    # Where only the probe's match leaves the view, nothing can be compared: its region stays beyond.
    keep = (compared == 0) | (2 * won > compared)
    keep[0] = False
    return keep[labels]


def _matching_cost(left: np.ndarray, right: np.ndarray, disparity: np.ndarray, window: int) -> np.ndarray:
    """Windowed mean |left - right at x - d| over the window's pixels that read inside the right view (float32
    H x W), NaN where x - d itself leaves it. (A NaN inside cv2.blur's running sums would spread along the row.)"""
    h, w = disparity.shape
    xs = np.arange(w, dtype=np.float32)[None, :] - disparity.astype(np.float32)
    ys = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w))
    warped = cv2.remap(right, xs, np.ascontiguousarray(ys), cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    inside = ((xs >= 0) & (xs <= w - 1)).astype(np.float32)
    share = cv2.blur(inside, (window, window))
    cost = cv2.blur(np.abs(left - warped) * inside, (window, window)) / np.maximum(share, 1e-6)
    cost[inside == 0] = np.nan
    return cost


def reaching_scale(disparity: np.ndarray, max_disparity: float, network_share: float, enlargement: float) -> float:
    """The ``scale=`` whose network puts ``disparity`` (input px: the pixels beyond the range) at most a tenth of
    the range under TOP_OF_RANGE, so that they do not set off this check again. The range is ``max_disparity``
    input px where the network is ``network_share`` of the input's width; ``scale`` multiplies the width after
    ``min_network_side``'s ``enlargement`` (``padding.network_size``)."""
    model_range = max_disparity * network_share  # the network's own pixels
    share = (TOP_OF_RANGE - 0.1) * model_range / float(np.percentile(disparity, 90))
    return max(0.05, min(1.0, share / enlargement))


def beyond_range_warning(beyond: np.ndarray, probe_disparity: np.ndarray, max_disparity: float,
                         network_share: float = 1.0, enlargement: float = 1.0) -> str | None:
    """The one-line warning for the pixels ``beyond`` the range, None where there are none; it names the scale that
    reaches them (:func:`reaching_scale`)."""
    count = int(np.count_nonzero(beyond))
    if count == 0:
        return None
    seen = probe_disparity[beyond]
    scale = reaching_scale(seen, max_disparity, network_share, enlargement)
    return (f"{count} pixels ({count / beyond.size:.1%}) lie beyond the network's {max_disparity:.0f} px range "
            f"(a pass at a smaller size puts them near {float(np.median(seen)):.0f} px): not valid; the scene is too "
            f"close for this baseline at this size (scale={scale:.2f}, --scale {scale:.2f}, reaches them)")
