"""Disparity (px) -> depth (mm) and 3-D points in the rectified-left camera frame.

Z = f * B / (d + doffs) with f the rectified focal length in pixels, B the baseline in mm (SCARED: f*B ~ 4289 mm px)
and doffs the x-difference of the rectified principal points, cx1 - cx0: 0 for pairs rectified with OpenCV's
CALIB_ZERO_DISPARITY (the SCARED recipe), Middlebury's ``doffs`` for its pairs.
"""
from __future__ import annotations

import cv2
import numpy as np

from .calibration import doffs_problem, geometry_problem

# Image evidence: a pixel of the rectified left view whose every channel is at least SATURATED_LEVEL is a specular
# highlight or blown-out tissue, and one whose brightest channel is at most DARK_LEVEL is the black vignette around a
# laparoscope's circular image (or an unlit cavity). Neither has texture to match, so whatever disparity the network
# draws there is interpolated from the neighbours, not measured; on a vignetted frame it reported near depth in the
# black border. 250 and 8 leave the sensor's noise floor and its last few levels of headroom to real content.
SATURATED_LEVEL = 250
DARK_LEVEL = 8


def image_evidence(image: np.ndarray) -> np.ndarray:
    """Pixels of a uint8 image (H x W or H x W x C) that are neither saturated nor near-black (bool H x W)."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[..., None]
    # Channel by channel: numpy's min and max over a short last axis are many times slower.
    channels = [img[..., c] for c in range(img.shape[2])]
    return (np.minimum.reduce(channels) < SATURATED_LEVEL) & (np.maximum.reduce(channels) > DARK_LEVEL)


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


def depth_from_disparity(
    disparity: np.ndarray, focal_px: float, baseline_mm: float, valid: np.ndarray, doffs_px: float = 0.0
) -> np.ndarray:
    """float32 depth in mm, NaN where ``valid`` is False. Computed in float64 so f*B/(d + doffs) loses nothing to
    rounding."""
    return depth_and_valid(disparity, focal_px, baseline_mm, valid, doffs_px)[0]


def depth_and_valid(
    disparity: np.ndarray, focal_px: float, baseline_mm: float, valid: np.ndarray, doffs_px: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """(float32 depth in mm, NaN where invalid; ``valid`` narrowed to the pixels whose depth is finite and > 0).

    A focal length or baseline that is not plausible geometry (NaN, inf, <= 0, 1e-300) is a ValueError: it would
    give NaN, inf or 0 mm on every pixel that ``valid`` still vouches for. The narrowing catches what is left, a
    float32 overflow of f*B/d, and d + doffs <= 0 (a negative doffs can put a match at or beyond infinity), so
    ``valid`` never holds a depth that is not a number of millimetres.
    """
    problem = geometry_problem(focal_px, baseline_mm) or doffs_problem(doffs_px)
    if problem is not None:
        raise ValueError(problem)
    d = np.asarray(disparity, dtype=np.float64) + float(doffs_px)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        z = ((float(focal_px) * float(baseline_mm)) / d).astype(np.float32)
        ok = np.asarray(valid, dtype=bool) & np.isfinite(z) & (z > 0)
    return np.where(ok, z, np.float32(np.nan)), ok


def q_matrix(focal_px: float, baseline_mm: float, cx: float, cy: float, doffs_px: float = 0.0) -> np.ndarray:
    """The reprojection matrix cv2.stereoRectify gives for a rectified pair whose right principal point lies
    ``doffs_px`` right of the left one: Q[3, 3] = (cx0 - cx1) / Tx = doffs / B, so Z = f * B / (d + doffs)."""
    return np.array(
        [
            [1.0, 0.0, 0.0, -cx],
            [0.0, 1.0, 0.0, -cy],
            [0.0, 0.0, 0.0, focal_px],
            [0.0, 0.0, 1.0 / baseline_mm, doffs_px / baseline_mm],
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
