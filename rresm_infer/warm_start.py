"""Warm start for video: between network passes, the last network pass's disparity refined against the new pair.

Consecutive frames of an endoscope see nearly the same surface a little further on, so the last network pass's
disparity, moved along the optical flow from its left view to the new one, is already close to the new frame's, and
the cascade's refinement (``cascade.refine_up``) brings a close disparity to the images themselves at a fraction of
the network's time. Each warm frame starts from the network pass, not from the warm frame before it: refined again
and again, a disparity's sub-pixel noise wanders (docs/speed.md); a depth change since the pass beyond the
refinement's +-4 px is not followed.
What it cannot follow (a cut to another scene) shows as photometric disagreement: the frame's mean confidence
falls, and then the network runs on that frame after all. Slower errors (drift at moving edges) do not show there,
so the network also runs every ``every`` frames.
"""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import cv2
import numpy as np

from .alignment import RowFit
from .cascade import budget_size, pyramid
from .arguments import check_image_source
from .estimator import DepthEstimator, ImageSource
from .result import StereoResult
from .images import load_pair

log = logging.getLogger(__name__)

# A warm frame whose mean confidence falls below this share of its keyframe's is run through the network again.
# On the moving sequences of docs/speed.md warm frames kept 0.973-0.996 of it, even while drifting; the first
# frame after a cut to another scene fell to 0.88-0.935.
DEFAULT_TRIGGER = 0.95
# The first warm level as a fraction of the cascade's largest: with the flow followed, the input's own level was
# the more exact (a coarser start, 0.5, helps only without it, on smooth tissue: docs/speed.md).
DEFAULT_START_SCALE = 1.0


def follow_motion(previous_left: np.ndarray, left: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    """``disparity`` (on ``previous_left``'s pixels) moved onto ``left``'s by the optical flow between the two
    rectified left views (OpenCV's DIS, its fast preset): each pixel takes the disparity of the point it saw in the
    earlier frame, so that edges that moved (an instrument over tissue) are where the refinement looks."""
    grey = [cv2.cvtColor(v, cv2.COLOR_BGR2GRAY) if v.ndim == 3 else v for v in (left, previous_left)]
    flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST).calc(*grey, None)
    h, w = disparity.shape
    map_x = flow[..., 0] + np.arange(w, dtype=np.float32)[None, :]
    map_y = flow[..., 1] + np.arange(h, dtype=np.float32)[:, None]
    return cv2.remap(disparity, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


@dataclass(frozen=True)
class _Keyframe:
    size: tuple[int, int]  # (width, height) of the input
    confidence: np.ndarray | None  # the network pass's confidence at input size
    mean_confidence: float | None
    disparity: np.ndarray  # the network pass's, which every warm frame after it moves and refines
    rectified_left: np.ndarray  # its left view, where each warm frame's optical flow starts


class WarmStart:
    """Depth for the consecutive frames of one video through ``estimator``, the network at most every ``every``
    frames: ``predict`` as ``DepthEstimator.predict``, and ``result.source`` says "network" or "warm".

    Args:
        estimator: the estimator every frame goes through (its preset sets the pyramid the warm frames climb).
        every: a network pass on at least every ``every``-th frame (1: every frame, no warm start).
        trigger: a warm frame whose mean confidence is below this share of the last network pass's is run
            through the network instead; 0: never (only ``every``). Graphs without a confidence output: never.
        start_scale: the first warm level, as a fraction of the cascade's largest level, in (0, 1].
        motion: move the last network pass's disparity along the optical flow from its frame to this one first
            (:func:`follow_motion`; about 10 ms at 640 x 512); False: take it where it was.

    A warm frame's confidence is the last network pass's times the frame's own photometric agreement. Frames must
    come in order; a frame of another size, or :meth:`reset`, starts again with the network. One video at a time:
    calls are serialised.
    """

    def __init__(self, estimator: DepthEstimator, every: int, trigger: float = DEFAULT_TRIGGER,
                 start_scale: float = DEFAULT_START_SCALE, motion: bool = True) -> None:
        if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
            raise ValueError(f"every must be a positive integer (frames), got {every!r}")
        if not (isinstance(trigger, (int, float)) and 0.0 <= trigger <= 1.0):
            raise ValueError(f"trigger must be a number in [0, 1], got {trigger!r}")
        if not (isinstance(start_scale, (int, float)) and 0.0 < start_scale <= 1.0):
            raise ValueError(f"start_scale must be in (0, 1], got {start_scale!r}")
        self.estimator = estimator
        self.every = int(every)
        self.trigger = float(trigger)
        self.start_scale = float(start_scale)
        self.motion = bool(motion)
        self._keyframe: _Keyframe | None = None
        self._since_network = 0
        self._lock = threading.Lock()
        self.network_passes = 0
        self.warm_frames = 0
        self.triggered = 0
        self.last_ratio: float | None = None  # the last warm frame's mean confidence over its keyframe's

    def reset(self) -> None:
        """Forget the last frame: the next runs the network."""
        with self._lock:
            self._keyframe = None

    def levels(self, width: int, height: int) -> tuple[tuple[int, int], ...]:
        """(width, height) of the levels a warm frame of this input size refines at, coarsest first: the
        cascade's largest level times ``start_scale``, then the cascade's pyramid from there."""
        refine_pixels = self.estimator.preset_for(width, height).refine_pixels
        top = budget_size((width, height), refine_pixels)
        start = (max(1, round(top[0] * self.start_scale)), max(1, round(top[1] * self.start_scale)))
        if start == top:
            return (top,)
        return (start, *pyramid(start, (width, height), refine_pixels))

    def predict(self, left: ImageSource, right: ImageSource, *, rows: RowFit | None = None) -> StereoResult:
        """The pair's result, from the network or warm (``result.source``)."""
        # Decoded (or checked and converted, uint16 or grey arrays) here: a warm frame needs the pair's size, and
        # its flow the 8-bit left view, before the estimator sees them.
        for side, source in (("left", left), ("right", right)):
            check_image_source(source, side)
        left, right = load_pair(left, right, self.estimator.color_order, self.estimator.max_pixels)
        with self._lock:
            self.last_ratio = None
            result = self._warm(left, right, rows)
            if result is None:
                result = self._network(left, right, rows)
            return result

    def _warm(self, left: np.ndarray, right: np.ndarray, rows: RowFit | None) -> StereoResult | None:
        """The frame refined from the last network pass, or None where the network must run (no pass at this
        size, ``every`` reached, or the refined frame's confidence fell under the trigger)."""
        key = self._keyframe
        if key is None or self._since_network + 1 >= self.every:
            return None
        w, h = key.size
        if left.shape[:2] != (h, w):
            return None
        # The flow runs on the rectified left view predict makes anyway, not on one rectified for it here.
        disparity = ((lambda now: follow_motion(key.rectified_left, now, key.disparity)) if self.motion
                     else key.disparity)
        result = self.estimator.predict(left, right, rows=rows,
                                        initial=(disparity, key.confidence, self.levels(w, h)))
        if key.mean_confidence and result.confidence is not None:
            ratio = self.last_ratio = float(result.confidence.mean()) / key.mean_confidence
            if ratio < self.trigger:
                log.info("warm frame at %.2f of its keyframe's confidence (trigger %.2f): the network runs",
                         ratio, self.trigger)
                self.triggered += 1
                return None
        self._since_network += 1
        self.warm_frames += 1
        return result

    def _network(self, left: np.ndarray, right: np.ndarray, rows: RowFit | None) -> StereoResult:
        result = self.estimator.predict(left, right, rows=rows)
        h, w = result.disparity.shape
        mean = None if result.confidence is None else float(result.confidence.mean())
        self._keyframe = _Keyframe((w, h), result.confidence, mean, result.disparity, result.rectified_left)
        self._since_network = 0
        self.network_passes += 1
        return result
