"""What ``DepthEstimator.predict`` returns: one pair's maps, their geometry, and how they were made."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from .alignment import AlignmentCheck, RowFit
from .depth import points_from_disparity
from .errors import CalibrationError
from .images import convert_color_order
from .rectification import StereoRectifier


def frozen(a: np.ndarray | None) -> np.ndarray | None:
    """``a`` made read-only in place (None stays None): a result's arrays are not the caller's to change."""
    if a is not None:
        a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class StereoResult:
    """One pair's output. Arrays are read-only; every map is on the rectified-left grid at input resolution."""

    disparity: np.ndarray  # float32 px, left view
    depth: np.ndarray | None  # float32 mm, NaN where invalid; None without calibration or focal/baseline
    valid: np.ndarray  # bool, where depth (or disparity, without depth) can be trusted
    rectified_left: np.ndarray  # uint8 H x W x 3 in the estimator's colour order
    rectified_right: np.ndarray
    Q: np.ndarray | None  # 4 x 4 reprojection matrix, None when depth is None
    focal_px: float | None  # depth = focal_px * baseline_mm / (disparity + doffs_px)
    baseline_mm: float | None
    providers: tuple[str, ...]
    timings: Mapping[str, float]  # ms per stage: rectify, field_stop, alignment and rows (when on), preprocess,
    # inference, depth; range_check where it ran
    warnings: tuple[str, ...]
    color_order: str = "BGR"
    alignment: AlignmentCheck | None = None  # None when the estimator was built with alignment_check=False
    confidence: np.ndarray | None = None  # float32 in [0, 1] like disparity; None from a graph without that output
    network_size: tuple[int, int] | None = None  # (width, height) the network ran at, after scale and enlarging
    doffs_px: float = 0.0  # x-difference of the rectified principal points (Middlebury's doffs); 0 once rectified
    rows: RowFit | None = None  # the rows' fitted vertical offset; None with align_rows=False or too few features
    rows_realigned: bool = False  # whether rectified_right (what the network saw) was resampled by ``rows``
    preset: str | None = None  # the speed preset that chose network_size; None for an explicit scale
    levels: tuple[tuple[int, int], ...] = ()  # (width, height) of each refinement level above the network, if any
    field_stop_fraction: float = 0.0  # share of the frame found to be the scope's field stop (never valid)
    beyond_range_fraction: float | None = None  # share of the frame found beyond max_disparity; None: not checked
    source: str = "network"  # "warm": refined from an earlier frame's disparity (``initial``), the network not run
    _rectifier: StereoRectifier | None = field(default=None, repr=False)

    def depth_original(self) -> np.ndarray | None:
        """Depth (Z of the original left camera, mm) resampled onto the original distorted left pixel grid.

        This is the grid the SCARED ground truth is on. Without a calibration the input grid is the rectified one,
        so this is ``depth`` itself.
        """
        if self.depth is None:
            return None
        if self._rectifier is None:
            return self.depth.copy()
        return self._rectifier.depth_to_original(self.depth)

    def points(self) -> np.ndarray:
        """N x 3 float32 points in mm (rectified-left camera frame) of the valid pixels, row-major order."""
        if self.Q is None:
            raise CalibrationError("no calibration and no focal_px/baseline_mm given: there is no 3-D geometry")
        return points_from_disparity(self.disparity, self.Q, self.valid)

    def point_colors(self) -> np.ndarray:
        """N x 3 uint8 RGB colours matching :meth:`points`."""
        rgb = convert_color_order(self.rectified_left, self.color_order, "RGB")
        return np.ascontiguousarray(rgb[self.valid])
