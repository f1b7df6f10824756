"""Sizing images for the network: pad to the graph's multiple, downscaling, enlarging small inputs and small
disparities. Pure functions.

Padding goes at the bottom and the right only, and replicates the edge pixels. Keeping the top-left corner fixed
means pixel (x, y) of the padded input is pixel (x, y) of the original, so disparities need no shift; replicating
(rather than zeros) avoids a hard artificial edge that the matcher would respond to.
"""
from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np


class Padding(NamedTuple):
    bottom: int
    right: int


def padding_for(height: int, width: int, multiple: int) -> Padding:
    if multiple < 1:
        raise ValueError(f"multiple must be >= 1, got {multiple}")
    return Padding(bottom=-height % multiple, right=-width % multiple)


def pad_to_multiple(batch: np.ndarray, multiple: int) -> tuple[np.ndarray, Padding]:
    """Edge-pad an N x C x H x W array at the bottom/right so H and W are multiples of ``multiple``."""
    if batch.ndim != 4:
        raise ValueError(f"expected an N x C x H x W array, got shape {batch.shape}")
    pad = padding_for(batch.shape[2], batch.shape[3], multiple)
    if pad == (0, 0):
        return batch, pad
    return np.pad(batch, ((0, 0), (0, 0), (0, pad.bottom), (0, pad.right)), mode="edge"), pad


def unpad(batch: np.ndarray, pad: Padding) -> np.ndarray:
    """Undo :func:`pad_to_multiple` on an N x C x H x W array."""
    h, w = batch.shape[2], batch.shape[3]
    return batch[:, :, : h - pad.bottom, : w - pad.right]


def scaled_size(width: int, height: int, scale: float) -> tuple[int, int]:
    """(width, height) after scaling by ``scale``, each at least 1 pixel."""
    if not (0 < scale <= 1):
        raise ValueError(f"scale must be in (0, 1], got {scale}")
    return max(1, int(round(width * scale))), max(1, int(round(height * scale)))


# The most a small input is enlarged for the network (network_size).
MAX_UPSCALE = 4.0


def network_size(width: int, height: int, scale: float, min_side: int = 0) -> tuple[int, int]:
    """(width, height) the network runs at: an input image whose shorter side is under ``min_side`` (0: never) is
    enlarged to reach it, at most MAX_UPSCALE times, and then scaled by ``scale``. A small camera gets the network's
    best; an explicit ``scale`` below 1 (a request for speed) still shrinks from there."""
    if not (0 < scale <= 1):
        raise ValueError(f"scale must be in (0, 1], got {scale}")
    factor = 1.0
    if min_side > 0 and min(width, height) < min_side:
        factor = min(min_side / min(width, height), MAX_UPSCALE)
    return max(1, int(round(width * factor * scale))), max(1, int(round(height * factor * scale)))


# A second pass enlarges the network's input by at most this much more (what docs/accuracy.md measured, up to 1.5x),
# and to at most this many pixels: the graph needs about 1.3 KB of memory a pixel (memory.py).
MAX_DISPARITY_ENLARGEMENT = 1.5
MAX_ENLARGED_PIXELS = 1920 * 1080
# The share of a first pass's disparities that a second pass brings up to its target: its upper tail, so that one
# near object does not hide a far scene's small disparities, nor a few outliers push the scene past max_disparity.
TARGET_QUANTILE = 99.0


def disparity_enlargement(disparity: np.ndarray, target_px: float, size: tuple[int, int],
                          max_factor: float = MAX_DISPARITY_ENLARGEMENT,
                          max_pixels: int = MAX_ENLARGED_PIXELS) -> float:
    """How much larger (>= 1) the network should run than ``size`` (width, height), given the ``disparity`` it
    found there (network px), for the 99th percentile of that disparity to reach ``target_px``: the model is less
    exact on small disparities, and enlarging the pair scales them up. At most ``max_factor``, and only up to
    ``max_pixels`` network pixels; 1.0 where the disparities are already large enough, or none is finite and
    positive."""
    if not (target_px > 0 and max_factor >= 1):
        raise ValueError(f"target_px must be > 0 and max_factor >= 1, got {target_px}, {max_factor}")
    finite = disparity[np.isfinite(disparity)]
    if finite.size == 0:
        return 1.0
    top = float(np.percentile(finite, TARGET_QUANTILE))
    if top <= 0:  # no positive disparity (identical views, a blank frame): enlarging would only cost time
        return 1.0
    wanted = target_px / top
    room = float(np.sqrt(max_pixels / (size[0] * size[1])))
    return max(1.0, min(wanted, max_factor, room))


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize an H x W (x C) image to (width, height): INTER_AREA down (the alias-free way), INTER_CUBIC up."""
    if (image.shape[1], image.shape[0]) == tuple(size):
        return image
    shrink = size[0] * size[1] < image.shape[0] * image.shape[1]
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC)


def resize_disparity(disparity: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize an H x W disparity map to (width, height), multiplying values by the width ratio.

    Disparity is a horizontal distance in pixels, so it scales with the width. Bilinear up, as stereo networks
    themselves upsample their disparity.
    """
    h, w = disparity.shape
    if (w, h) == tuple(size):
        return disparity
    # Down from an enlarged network input: area averaging, not bilinear's sampling of every other pixel.
    interpolation = cv2.INTER_AREA if size[0] * size[1] < w * h else cv2.INTER_LINEAR
    out = cv2.resize(disparity.astype(np.float32), size, interpolation=interpolation)
    return out * np.float32(size[0] / w)
