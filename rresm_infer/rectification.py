"""Stereo rectification with OpenCV, and the inverse mapping back onto the original (distorted) left pixel grid.

Same recipe as the SCARED toolkit: ``stereoRectify`` (CALIB_ZERO_DISPARITY) then ``initUndistortRectifyMap`` and
``remap(INTER_LINEAR)``. Maps are built lazily, once, under a lock, so one rectifier can serve many threads.
"""
from __future__ import annotations

import threading

import cv2
import numpy as np

from .calibration import StereoCalibration
from .errors import CalibrationError, ImageError


# Rectifiers (maps for one image size, ~24 bytes a pixel once built) a DepthEstimator keeps, least recently used
# dropped first: a stream has one size, a folder of mixed sizes would otherwise keep the maps of every size.
MAX_CACHED_RECTIFIERS = 8

# A real camera's principal point lies near the image centre; outside the middle half of the image in either axis
# the calibration was made at another resolution (a half-size video against a full-size calibration: cx/w ~ 0.93).
_PRINCIPAL_POINT_RANGE = (0.25, 0.75)


def _check_principal_point(calibration: StereoCalibration, width: int, height: int) -> None:
    lo, hi = _PRINCIPAL_POINT_RANGE
    for name in ("K1", "K2"):
        K = getattr(calibration, name)
        fx, fy = K[0, 2] / width, K[1, 2] / height
        if not (lo <= fx <= hi and lo <= fy <= hi):
            raise ImageError(
                f"images are {width}x{height} but the calibration's {name} principal point "
                f"({K[0, 2]:.0f}, {K[1, 2]:.0f}) lies at ({fx:.0%}, {fy:.0%}) of them: the calibration is for "
                "another image size",
                calibration.source,
            )
    _check_not_resized(calibration, width, height)


# A resized image moves the principal point off centre by the same factor in both axes: cx / ((w - 1) / 2) and
# cy / ((h - 1) / 2) both equal 1/s. A real sensor's offset is a few percent and differs between the axes, so both
# ratios beyond 1 +- _RESIZE_MIN_OFFSET and within _RESIZE_AGREEMENT of each other mean resized images.
_RESIZE_MIN_OFFSET = 0.1
_RESIZE_AGREEMENT = 0.03


def _check_not_resized(calibration: StereoCalibration, width: int, height: int) -> None:
    """Images resized (e.g. to 0.8x) against a calibration that records no size rectify without complaint but
    give wrong depths; the principal point of both cameras gives the resize away."""
    scales = []
    for K in (calibration.K1, calibration.K2):
        rx, ry = K[0, 2] / ((width - 1) / 2), K[1, 2] / ((height - 1) / 2)
        if abs(rx - ry) > _RESIZE_AGREEMENT * max(rx, ry) or min(abs(rx - 1), abs(ry - 1)) < _RESIZE_MIN_OFFSET:
            return
        scales.append(2 / (rx + ry))
    scale = sum(scales) / len(scales)
    cw, ch = round(width / scale), round(height / scale)
    raise CalibrationError(
        f"images are {width}x{height} but both principal points sit where a {cw}x{ch} image has its centre: the "
        f"images look resized ({scale:.2f}x); give them at the calibration's size",
        calibration.source,
    )


class StereoRectifier:
    """Rectifies pairs of one image size. ``alpha`` is stereoRectify's: -1 default scaling, 0 crop, 1 keep all."""

    def __init__(self, calibration: StereoCalibration, image_size: tuple[int, int], alpha: float = -1.0) -> None:
        width, height = int(image_size[0]), int(image_size[1])
        if width < 1 or height < 1:
            raise ImageError(f"image size must be positive, got {width}x{height}")
        if calibration.image_size is not None and calibration.image_size != (width, height):
            cw, ch = calibration.image_size
            raise ImageError(
                f"images are {width}x{height} but the calibration was made for {cw}x{ch}", calibration.source
            )
        _check_principal_point(calibration, width, height)
        self.calibration = calibration
        self.image_size = (width, height)
        self.alpha = float(alpha)
        c = calibration
        self.R1, self.R2, self.P1, self.P2, self.Q, self.roi1, self.roi2 = cv2.stereoRectify(
            c.K1, c.D1, c.K2, c.D2, self.image_size, c.R, c.T,
            flags=cv2.CALIB_ZERO_DISPARITY, alpha=self.alpha,
        )
        if abs(self.P2[1, 3]) > abs(self.P2[0, 3]):
            raise CalibrationError(
                "the cameras are stacked vertically; only side-by-side stereo is supported", c.source
            )
        if self.P2[0, 3] >= 0:
            # A positive Tx means the "right" camera sits to the left: disparities would come out negative.
            raise CalibrationError("T points left: the left and right cameras look swapped", c.source)
        self._lock = threading.Lock()
        self._maps: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._inverse: tuple[np.ndarray, np.ndarray] | None = None
        self._valid_left: np.ndarray | None = None

    @property
    def focal_px(self) -> float:
        return float(self.P1[0, 0])

    @property
    def baseline_mm(self) -> float:
        return float(-self.P2[0, 3] / self.P2[0, 0])

    def _rectify_maps(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        with self._lock:
            if self._maps is None:
                c = self.calibration
                m1x, m1y = cv2.initUndistortRectifyMap(c.K1, c.D1, self.R1, self.P1, self.image_size, cv2.CV_32FC1)
                m2x, m2y = cv2.initUndistortRectifyMap(c.K2, c.D2, self.R2, self.P2, self.image_size, cv2.CV_32FC1)
                self._maps = (m1x, m1y, m2x, m2y)
            return self._maps

    def _check(self, image: np.ndarray, which: str) -> None:
        h, w = image.shape[:2]
        if (w, h) != self.image_size:
            bw, bh = self.image_size
            raise ImageError(f"{which} image is {w}x{h}, the rectifier was built for {bw}x{bh}")

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rectified (left, right), same size and dtype as the inputs; pixels from outside the image are 0."""
        self._check(left, "left")
        self._check(right, "right")
        m1x, m1y, m2x, m2y = self._rectify_maps()
        return (
            cv2.remap(left, m1x, m1y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
            cv2.remap(right, m2x, m2y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
        )

    def valid_left(self) -> np.ndarray:
        """Rectified-left pixels whose source lies inside the original left image (bool HxW)."""
        m1x, m1y, _, _ = self._rectify_maps()
        with self._lock:
            if self._valid_left is None:
                w, h = self.image_size
                self._valid_left = (m1x >= 0) & (m1x <= w - 1) & (m1y >= 0) & (m1y <= h - 1)
            return self._valid_left

    def inverse_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """For every original left pixel, where it lands in the rectified left image (float32 map_x, map_y)."""
        with self._lock:
            if self._inverse is None:
                w, h = self.image_size
                u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
                pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
                c = self.calibration
                rect = cv2.undistortPoints(pts, c.K1, c.D1, R=self.R1, P=self.P1).reshape(h, w, 2)
                self._inverse = (
                    np.ascontiguousarray(rect[..., 0], dtype=np.float32),
                    np.ascontiguousarray(rect[..., 1], dtype=np.float32),
                )
            return self._inverse

    def to_original(self, rectified_map: np.ndarray, interpolation: int = cv2.INTER_NEAREST) -> np.ndarray:
        """Resample a float map from the rectified-left grid onto the original left grid; NaN where it has no value.

        Nearest is the default because linear blending across a depth edge invents depths that are on neither side.
        """
        map_x, map_y = self.inverse_maps()
        src = np.asarray(rectified_map, dtype=np.float32)
        return cv2.remap(src, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))

    def depth_to_original(self, depth: np.ndarray) -> np.ndarray:
        """Rectified-left depth (Z along the rectified axis) -> Z of the original left camera on its own grid.

        The rectified camera is the original one rotated by R1, so the point's Z changes by the rotation too:
        Z_orig = Z_rect * (R1^T ray)_z with ray = ((x - cx) / f, (y - cy) / f, 1).
        """
        h, w = depth.shape
        f, cx, cy = self.P1[0, 0], self.P1[0, 2], self.P1[1, 2]
        x, y = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        factor = self.R1[0, 2] * (x - cx) / f + self.R1[1, 2] * (y - cy) / f + self.R1[2, 2]
        return self.to_original((depth * factor).astype(np.float32))
