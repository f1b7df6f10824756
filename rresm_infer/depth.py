"""Disparity (px) -> depth (mm) and 3-D points in the rectified-left camera frame.

Z = f * B / d with f the rectified focal length in pixels and B the baseline in mm (SCARED: f*B ~ 4289 mm px).
"""
from __future__ import annotations

import cv2
import numpy as np


def valid_disparity(
    disparity: np.ndarray,
    max_disparity: float | None = None,
    window: np.ndarray | None = None,
) -> np.ndarray:
    """Pixels whose disparity can be turned into a depth (bool H x W).

    Invalid: non-finite, d <= 0 (at or beyond infinity), d >= max_disparity (the network's range is open at the top,
    values there are saturated guesses), outside ``window`` (e.g. rectified pixels with no source pixel), and
    x - d < 0, where the match would lie left of the right image: nothing there to have matched.
    """
    d = np.asarray(disparity)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d > 0)
        if max_disparity is not None:
            ok &= d < max_disparity
        x = np.arange(d.shape[-1], dtype=np.float64)
        ok &= (x - np.where(ok, d, 0)) >= 0
    if window is not None:
        if window.shape != d.shape:
            raise ValueError(f"window {window.shape} and disparity {d.shape} differ in shape")
        ok &= window.astype(bool)
    return ok


def depth_from_disparity(disparity: np.ndarray, focal_px: float, baseline_mm: float, valid: np.ndarray) -> np.ndarray:
    """float32 depth in mm, NaN where ``valid`` is False. Computed in float64 so f*B/d loses nothing to rounding."""
    d = np.asarray(disparity, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (float(focal_px) * float(baseline_mm)) / d
    return np.where(valid, z, np.nan).astype(np.float32)


def q_matrix(focal_px: float, baseline_mm: float, cx: float, cy: float) -> np.ndarray:
    """The reprojection matrix cv2.stereoRectify would give for a rectified pair with equal principal points."""
    return np.array(
        [
            [1.0, 0.0, 0.0, -cx],
            [0.0, 1.0, 0.0, -cy],
            [0.0, 0.0, 0.0, focal_px],
            [0.0, 0.0, 1.0 / baseline_mm, 0.0],
        ],
        dtype=np.float64,
    )


def points_from_disparity(disparity: np.ndarray, Q: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """N x 3 float32 points (mm, rectified-left frame) of the valid pixels, in row-major pixel order."""
    xyz = cv2.reprojectImageTo3D(np.asarray(disparity, dtype=np.float32), Q.astype(np.float64))
    return np.ascontiguousarray(xyz[valid], dtype=np.float32)


def depth_statistics(depth: np.ndarray | None) -> dict[str, float | None]:
    """min / median / max (mm) of the finite depths and the fraction of pixels that have one."""
    if depth is None or depth.size == 0:
        return {"min": None, "median": None, "max": None, "valid_fraction": 0.0}
    finite = depth[np.isfinite(depth)]
    if finite.size == 0:
        return {"min": None, "median": None, "max": None, "valid_fraction": 0.0}
    return {
        "min": float(finite.min()),
        "median": float(np.median(finite)),
        "max": float(finite.max()),
        "valid_fraction": float(finite.size / depth.size),
    }
