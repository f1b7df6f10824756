"""Classical reference matcher: OpenCV semi-global block matching (StereoSGBM, 3-way mode).

It gives the evaluation a model-free yardstick on the same pairs. Output is float32 disparity in pixels of the left
image with NaN where SGBM declines to answer; ``fill_holes`` makes it dense for a like-for-like comparison with a
dense network.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import ImageError, RRESMError

SGBM_FIXED_POINT = 16.0  # StereoSGBM returns int16 disparity * 16


@dataclass(frozen=True)
class SGBMConfig:
    """StereoSGBM settings. P1/P2 follow the OpenCV sample: 8 and 32 x channels x block_size^2."""

    num_disparities: int = 192
    block_size: int = 5
    uniqueness_ratio: int = 10  # % margin the best cost must beat the second best by
    speckle_window_size: int = 100  # connected blobs smaller than this (px) are invalidated ...
    speckle_range: int = 2  # ... where disparity varies by at most this (px) inside the blob
    disp12_max_diff: int = 1  # left-right consistency check tolerance (px)
    pre_filter_cap: int = 63

    def __post_init__(self) -> None:
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise RRESMError(f"SGBM num_disparities must be a positive multiple of 16, got {self.num_disparities}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise RRESMError(f"SGBM block_size must be odd and >= 1, got {self.block_size}")


def create_sgbm(config: SGBMConfig, channels: int) -> cv2.StereoSGBM:
    """A StereoSGBM matcher in MODE_SGBM_3WAY with P1 = 8*c*b^2, P2 = 32*c*b^2 (c channels, b block size)."""
    area = channels * config.block_size**2
    return cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=config.num_disparities,
        blockSize=config.block_size,
        P1=8 * area,
        P2=32 * area,
        disp12MaxDiff=config.disp12_max_diff,
        preFilterCap=config.pre_filter_cap,
        uniquenessRatio=config.uniqueness_ratio,
        speckleWindowSize=config.speckle_window_size,
        speckleRange=config.speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )


def _check_pair(left: np.ndarray, right: np.ndarray) -> int:
    """Number of channels of a valid uint8 pair (grey HxW or BGR HxWx3 of equal shape)."""
    if left.shape != right.shape:
        raise ImageError(f"left and right images differ in shape: {left.shape} vs {right.shape}")
    if left.dtype != np.uint8 or right.dtype != np.uint8:
        raise ImageError(f"SGBM needs 8-bit images, got {left.dtype} and {right.dtype}")
    if left.ndim == 2:
        return 1
    if left.ndim == 3 and left.shape[2] == 3:
        return 3
    raise ImageError(f"expected a grey or 3-channel image, got shape {left.shape}")


def fill_holes(disparity: np.ndarray) -> np.ndarray:
    """Fill invalid pixels (NaN, inf, <= 0) row by row from the nearest valid pixels left and right.

    Each hole gets min(d_left, d_right) of its two nearest valid neighbours on the same row, or the one that exists at
    a row end: holes are mostly occlusions, which belong to the farther (smaller-disparity) surface. Rows without any
    valid pixel stay NaN. Vectorised: running max/min of valid column indices give the neighbours.
    """
    d = np.asarray(disparity, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"fill_holes takes a single-channel map, got shape {d.shape}")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
    h, w = d.shape
    cols = np.arange(w)
    # Index of the nearest valid pixel at or left of each column (-1: none), and at or right of it (w: none).
    left_idx = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)
    right_idx = np.minimum.accumulate(np.where(valid, cols, w)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    from_left = np.where(left_idx >= 0, d[rows, np.clip(left_idx, 0, w - 1)], np.nan)
    from_right = np.where(right_idx < w, d[rows, np.clip(right_idx, 0, w - 1)], np.nan)
    return np.where(valid, d, np.fmin(from_left, from_right)).astype(np.float32)  # fmin ignores a NaN side


def sgbm_disparity(
    left: np.ndarray,
    right: np.ndarray,
    config: SGBMConfig = SGBMConfig(),
    fill: bool = False,
) -> np.ndarray:
    """Left-view disparity (px, float32) of a rectified uint8 pair by StereoSGBM; NaN = no answer (unless ``fill``).

    The pair is padded on the left by ``num_disparities`` columns before matching and cropped back after: OpenCV
    leaves the leftmost ``num_disparities`` columns invalid, which at 192 would be a quarter of a 741 px image.
    Replicated border columns give those pixels something to match; pixels whose true match lies outside the right
    image remain the occlusions they are.
    """
    channels = _check_pair(left, right)
    pad = config.num_disparities
    padded = [cv2.copyMakeBorder(img, 0, 0, pad, 0, cv2.BORDER_REPLICATE) for img in (left, right)]
    raw = create_sgbm(config, channels).compute(*padded)[:, pad:]
    disparity = raw.astype(np.float32) / np.float32(SGBM_FIXED_POINT)
    disparity[raw <= 0] = np.nan  # invalid is (minDisparity - 1) * 16; 0 means no measurable shift
    return fill_holes(disparity) if fill else disparity


def right_view_disparity(left: np.ndarray, right: np.ndarray, config: SGBMConfig = SGBMConfig()) -> np.ndarray:
    """Right-view disparity (px, NaN = no answer) by StereoSGBM on the mirrored pair: mirrored, the right view is a
    left view whose matches lie to its left, so the same matcher answers for it."""
    return sgbm_disparity(right[:, ::-1].copy(), left[:, ::-1].copy(), config)[:, ::-1].copy()


def left_right_confidence(disparity: np.ndarray, right_disparity: np.ndarray) -> np.ndarray:
    """SGBM's left-right check as a confidence in [0, 1]: 0 where the left disparity is missing (raw SGBM declined:
    its uniqueness ratio, its own left-right check or the speckle filter), else 1 / (1 + |d_L(x) - d_R(x - d_L)|)
    with d_R read at the nearest column, 0 where that column is outside the image or has no right disparity.
    The ranking inside the kept pixels is the consistency itself: two independent matches that agree to 0.1 px
    are more trustworthy than two that agree to 1 px."""
    d = np.asarray(disparity, dtype=np.float32)
    h, w = d.shape
    with np.errstate(invalid="ignore"):
        kept = np.isfinite(d) & (d > 0)
    cols = np.round(np.arange(w, dtype=np.float32)[None] - np.where(kept, d, 0)).astype(np.int64)
    inside = kept & (cols >= 0) & (cols < w)
    seen = right_disparity[np.arange(h)[:, None], np.clip(cols, 0, w - 1)]
    diff = np.abs(d - seen)
    with np.errstate(invalid="ignore"):
        ok = inside & np.isfinite(diff)
    return np.where(ok, 1.0 / (1.0 + np.where(ok, diff, 0.0)), 0.0).astype(np.float32)


def sgbm_with_confidence(
    left: np.ndarray, right: np.ndarray, config: SGBMConfig = SGBMConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """(SGBM disparity with holes filled, :func:`left_right_confidence`): the classical reference of a dense map
    with a confidence, for the sparsification curves of ``rresm-eval``."""
    raw = sgbm_disparity(left, right, config)
    return fill_holes(raw), left_right_confidence(raw, right_view_disparity(left, right, config))
