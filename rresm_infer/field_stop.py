"""The field stop of a laparoscope: the dark frame outside its circular image, found from the image itself.

A fixed grey level (``depth.DARK_LEVEL``) cannot serve every camera: an analogue PAL laparoscope's stop is sensor
noise at grey 9-11, and the network, seeing the same dark frame in both views, draws a confident depth there. Here
the stop is the region connected to the image border (or to the edge of the rectified window) whose 5 x 5 median
brightness stays within the noise of the border's most common dark level, measured from the border itself. It is
taken for a stop only where that floor is flat, dark against the scene and holds a share of the border; then its
rim, the soft edge of the optics (which sits at the same pixels in both views, so it matches at disparity 0), is
added where it is still dim.
"""
from __future__ import annotations

import cv2
import numpy as np

# Width of the band along the border (or the window's edge) that the floor is measured in, px.
BAND_PX = 4
# A stop's floor has the sensor's noise and nothing else: robust sigma (1.4826 MAD) of its grey levels at most this.
MAX_FLOOR_SIGMA = 2.0
# ... is at most this fraction of the scene's median brightness ...
MAX_FLOOR_RATIO = 0.2
# ... and covers at least this share of the border band (a dark corner of tissue does not make a stop).
MIN_BAND_SHARE = 0.05
# Levels either side of the floor that its robust sigma is measured over: wide enough for any noise it accepts.
_SIGMA_WINDOW = 10
# The rim: always this many px beyond the floor, then up to RIM_DIAGONAL of the image diagonal into dim pixels,
# those under RIM_DIM of the way from the floor to the scene's median.
RIM_PX = 2
RIM_DIAGONAL = 0.01
RIM_DIM = 0.25


def brightness(image: np.ndarray) -> np.ndarray:
    """The brightest channel of a uint8 H x W (x C) image, as ``depth.image_evidence`` judges darkness."""
    if image.ndim == 2:
        return image
    return np.maximum.reduce([image[..., c] for c in range(image.shape[2])])


def _band(shape: tuple[int, int], window: np.ndarray | None) -> np.ndarray:
    """Pixels within BAND_PX of the image border or of the window's edge, inside the window (bool H x W)."""
    band = np.zeros(shape, bool)
    band[:BAND_PX], band[-BAND_PX:], band[:, :BAND_PX], band[:, -BAND_PX:] = True, True, True, True
    if window is None:
        return band
    inner = cv2.erode(window.astype(np.uint8), np.ones((2 * BAND_PX + 1,) * 2, np.uint8),
                      borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return window & (band | ~inner.astype(bool))


def _floor(grey: np.ndarray, band: np.ndarray, scene_median: float) -> tuple[int, float] | None:
    """(floor level, its robust sigma) of the band's most common dark level, or None where the band has no flat
    dark floor dark against the scene and covering MIN_BAND_SHARE of it."""
    values = grey[band]
    if values.size == 0:
        return None
    darkest = int(MAX_FLOOR_RATIO * scene_median)
    hist = np.bincount(values, minlength=256)[: darkest + 1]
    if hist.size == 0 or hist.sum() == 0:
        return None
    floor = int(np.argmax(hist))
    near = values[np.abs(values.astype(np.int16) - floor) <= _SIGMA_WINDOW]
    if near.size < MIN_BAND_SHARE * values.size:
        return None
    sigma = 1.4826 * float(np.median(np.abs(near.astype(np.float32) - np.median(near))))
    if sigma > MAX_FLOOR_SIGMA:
        return None
    return floor, sigma


def find_field_stop(image: np.ndarray, window: np.ndarray | None = None) -> np.ndarray | None:
    """The field stop of a uint8 view (bool H x W), None where the view has none.

    ``window``: the rectified window (pixels with a source pixel); its edge counts as the border, and the stop is
    looked for inside it only.
    """
    grey = brightness(np.asarray(image))
    h, w = grey.shape
    band = _band((h, w), window)
    # Every fourth row and column: the median of a million pixels would cost more than the rest of the search.
    sample = grey[::4, ::4] if window is None else grey[::4, ::4][window[::4, ::4]]
    scene_median = float(np.median(sample)) if sample.size else 0.0
    found = _floor(grey, band, scene_median)
    if found is None:
        return None
    floor, sigma = found
    tolerance = max(1.0, 2.0 * sigma)
    median = cv2.medianBlur(grey, 5)
    level = cv2.inRange(median, max(0, int(np.ceil(floor - tolerance))), int(floor + tolerance))
    if window is not None:
        level[~window] = 0
    # Only the parts of that floor reached from the border are the stop; an unlit cavity inside the image is not.
    count, labels = cv2.connectedComponents(level, connectivity=8)
    touching = np.unique(labels[band])
    touching = touching[touching != 0]
    if touching.size == 0:
        return None
    if touching.size == 1:
        stop = labels == touching[0]
    else:
        keep = np.zeros(count, bool)
        keep[touching] = True
        stop = keep[labels]
    if np.count_nonzero(stop & band) < MIN_BAND_SHARE * np.count_nonzero(band):
        return None
    stop = _with_rim(stop, median, floor + tolerance, floor + RIM_DIM * max(scene_median - floor, 0.0))
    return stop if window is None else stop & window


def _with_rim(stop: np.ndarray, median: np.ndarray, floor_top: float, dim_top: float) -> np.ndarray:
    """``stop`` grown by RIM_PX, and by up to RIM_DIAGONAL of the diagonal (along rows and columns: a square
    dilates in a millisecond where a disc takes twenty) into pixels at most ``dim_top``."""
    h, w = stop.shape
    reach = RIM_PX + int(round(RIM_DIAGONAL * np.hypot(h, w)))
    mask = stop.astype(np.uint8)
    near = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * RIM_PX + 1,) * 2)).astype(bool)
    far = cv2.dilate(mask, np.ones((2 * reach + 1,) * 2, np.uint8)).astype(bool)
    return near | (far & (median <= max(dim_top, floor_top)))
