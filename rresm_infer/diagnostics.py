"""The warnings a result carries: what about the pair or its disparity suggests the depth should not be trusted.

Each is one line in ``result.warnings`` (and the log, and the command's stderr); none stops the pair.
"""
from __future__ import annotations

import numpy as np

from .alignment import identical_views_warning

# Below this share of the pixels with image content (inside the rectified window, neither saturated nor black)
# having a valid disparity, the result is more likely a failure (wrong calibration, swapped cameras, lens covered)
# than a scene. The model gives 0.96-0.97 on real pairs (SCARED d1k1 0.97, the sample 0.96); what a real scene may
# lose is the strip x < d at the left edge, up to max_disparity / width (30 % at 640 px), so below 0.6 more than that
# strip is missing.
LOW_VALID_FRACTION = 0.6
# The network is known to handle inputs whose shorter side is at least this many pixels (it was trained on 224 x 448
# crops). Smaller, fine structure falls under the quarter-resolution cost volume: the sample run at scale 0.25
# (160 x 128) gave a median of 44.7 mm against ~83 with the 5500-step model (82.6 mm with the 6000-step one, which
# saw disparities from ~3 px, but its small-scale errors are larger: docs/accuracy.md).
MIN_NETWORK_SIDE_PX = 256
# The smallest disparity (input pixels) at which a median depth is still a measurement: at 2 px a 0.25 px error is a
# 12 % depth error. With max_disparity this bounds the plausible median depth: f*B/max_disparity .. f*B/2.
MIN_DISPARITY_PX = 2.0
NO_DEPTH_WARNING = "no calibration and no focal_px/baseline_mm: depth not computed, disparity only"


def input_warnings(
    left: np.ndarray, right: np.ndarray, net_size: tuple[int, int], scale: float, cascade: bool = False
) -> list[str]:
    """Warnings about the pair itself, before the network runs: the same picture twice, an input too small (not
    where the network runs small on purpose and its disparity is refined up to the input: ``cascade``)."""
    small = None if cascade else _small_input_warning(left.shape[1], left.shape[0], net_size, scale)
    found = [identical_views_warning(left, right), small]
    return [w for w in found if w is not None]


def _small_input_warning(w: int, h: int, net_size: tuple[int, int], scale: float) -> str | None:
    nw, nh = net_size
    if min(nw, nh) >= MIN_NETWORK_SIDE_PX:
        return None
    how = f" (scale {scale:g} of {w}x{h})" if scale < 1 else ""
    advice = "; use a larger scale" if min(w, h) >= MIN_NETWORK_SIDE_PX else ""
    return (
        f"the network runs at {nw}x{nh} px{how}, under the {MIN_NETWORK_SIDE_PX} px shorter side it is known to "
        f"handle: depth is unreliable{advice}"
    )


def output_warnings(
    disparity: np.ndarray, valid: np.ndarray, content: np.ndarray,
    max_disp: float, focal: float | None, baseline: float | None, doffs: float = 0.0,
) -> list[str]:
    """Warnings about what came out: too little valid, a median depth the rig cannot measure, saturation. (What the
    depth PNG cannot hold is the writer's: ``writers.depth_png_warning``.)"""
    found = [_low_valid_warning(valid, content)]
    if focal is None:
        found.append(NO_DEPTH_WARNING)
    else:
        fb = focal * baseline  # type: ignore[operator]
        found.append(_median_depth_warning(disparity, content, max_disp, fb, doffs))
    saturated = float(np.mean(disparity >= max_disp))
    if saturated > 0.01:
        found.append(f"{saturated:.1%} of disparities reach max_disparity {max_disp:g} px: scene too close")
    return [w for w in found if w is not None]


def _low_valid_warning(valid: np.ndarray, content: np.ndarray) -> str | None:
    if not content.any():
        return "no pixel of the left view has image content (all black, saturated or outside the rectified image)"
    fraction = float(valid.sum() / content.sum())
    if fraction >= LOW_VALID_FRACTION:
        return None
    return (
        f"only {fraction:.0%} of the pixels with image content have a valid disparity (real pairs: over 90 %); "
        "check the calibration and the left/right order"
    )


def _median_depth_warning(
    disparity: np.ndarray, content: np.ndarray, max_disp: float, fb: float, doffs: float = 0.0
) -> str | None:
    """The median over every content pixel, valid or not, so a scene mostly beyond max_disparity shows too.

    The bounds are on the network's disparity d (its range and precision); the depths quoted add ``doffs``.
    """
    if not content.any():
        return None
    median = float(np.median(disparity[content]))
    if MIN_DISPARITY_PX <= median < max_disp:
        return None
    depth = f"{fb / (median + doffs):.1f} mm" if median + doffs > 0 else "beyond infinity"
    # A negative doffs (rare) can put either end at or beyond infinity.
    near = f"{fb / (max_disp + doffs):.1f}" if max_disp + doffs > 0 else "infinity"
    far = f"{fb / (MIN_DISPARITY_PX + doffs):.0f} mm" if MIN_DISPARITY_PX + doffs > 0 else "infinity"
    return (
        f"median depth {depth} (disparity {median:.2f} px) is outside what this calibration measures, "
        f"{near}..{far} (disparities {MIN_DISPARITY_PX:g}..{max_disp:g} px): "
        "check the focal length, baseline and left/right order"
    )
