"""Live stereo: depth for the newest pair of a source, never for a queue of old ones.

A reader thread takes frames from the source as they come (a camera's rate, or a file's own frame rate) and keeps
only the newest in a one-frame slot; the estimator takes from the slot whenever it is free. While a pair is being
computed, newer frames replace older ones, so a result is at most one frame behind the camera and memory stays
flat however slow the estimator is; every replaced frame is counted as dropped. Each result carries its source
frame's index and the wall-clock times it was captured and published, so an application can measure its own
latency.
"""
from __future__ import annotations

import logging
import statistics
import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .alignment import RowFit
from .errors import ImageError
from .estimator import DepthEstimator
from .result import StereoResult
from .stream import frame_rate, is_video, iter_stereo_video, split_stacked
from .warm_start import WarmStart

log = logging.getLogger(__name__)
# How many recent latencies the statistics keep: enough for a stable median, a fixed amount of memory.
LATENCY_WINDOW = 256
# How long ``close`` waits for the reader: one frame's decode, with room for a loaded machine.
READER_JOIN_S = 5.0


@dataclass(frozen=True)
class Frame:
    index: int  # the source's frame number, from 0
    left: np.ndarray  # BGR uint8
    right: np.ndarray
    captured: float  # time.time() when the reader had it


@dataclass(frozen=True)
class LiveResult:
    index: int  # the source frame this depth is of
    captured: float  # time.time() when that frame was read
    published: float  # time.time() when its result was ready
    result: StereoResult

    @property
    def latency_ms(self) -> float:
        return (self.published - self.captured) * 1e3


class LatestFrame:
    """A one-frame slot between a reader and a consumer: ``put`` replaces what is there (counted as dropped),
    ``take`` waits for a frame and empties the slot, and returns None once the reader has closed it and it is empty.
    A reader's error is raised by the ``take`` that finds the slot closed."""

    def __init__(self) -> None:
        self._ready = threading.Condition()
        self._frame: Frame | None = None
        self._closed = False
        self._error: BaseException | None = None
        self.read = 0
        self.dropped = 0

    def put(self, frame: Frame) -> None:
        with self._ready:
            if self._frame is not None:
                self.dropped += 1
            self._frame = frame
            self.read += 1
            self._ready.notify()

    def close(self, error: BaseException | None = None) -> None:
        with self._ready:
            self._closed, self._error = True, error
            self._ready.notify_all()

    def take(self, timeout: float | None = None) -> Frame | None:
        """The newest frame (the slot is emptied), or None when the source has ended or ``timeout`` s passed."""
        with self._ready:
            self._ready.wait_for(lambda: self._frame is not None or self._closed, timeout)
            frame, self._frame = self._frame, None
            if frame is None and self._error is not None:
                raise self._error
            return frame


def source_frames(left: str | Path | int, right: str | Path | int | None = None,
                  stacked: str | None = None) -> tuple[Iterator[tuple[int, np.ndarray, np.ndarray]], float | None]:
    """(frames as (index, left, right) BGR uint8, the source's frame rate where a file says it, else None).

    Sources: two video files, or one with both views stacked (``stacked``); two camera indices, or one side-by-side
    camera (``stacked="horizontal"``); two folders of images paired by name (``cli.pair_by_name``).
    """
    if isinstance(left, int) or str(left).isdigit():
        return _camera_frames(int(left), None if right is None else int(right), stacked), None
    left = Path(left)
    if left.is_dir():
        if right is None or not Path(right).is_dir():
            raise ImageError("is a folder: give a second folder of right views", left)
        return _folder_frames(left, Path(right)), None
    if not is_video(left):
        raise ImageError("is neither a video, a folder nor a camera index", left)
    return iter_stereo_video(left, right, stacked), frame_rate(left)


def _camera_frames(left: int, right: int | None, stacked: str | None) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    if (right is None) == (stacked is None):
        raise ValueError("give two camera indices, or one side-by-side camera with stacked='horizontal'")
    caps = [cv2.VideoCapture(i) for i in ([left] if right is None else [left, right])]
    try:
        for i, cap in zip((left, right), caps):
            if not cap.isOpened():
                raise ImageError(f"camera {i} cannot be opened")
        index = 0
        while True:
            grabbed = [cap.read() for cap in caps]
            if not all(ok for ok, _ in grabbed):
                return
            if stacked is not None:
                l, r = split_stacked(grabbed[0][1], stacked)
            else:
                l, r = grabbed[0][1], grabbed[1][1]
            yield index, np.ascontiguousarray(l), np.ascontiguousarray(r)
            index += 1
    finally:
        for cap in caps:
            cap.release()


def _folder_frames(left: Path, right: Path) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    from .cli import folder_pairs
    from .images import load_image

    pairs, skipped = folder_pairs(left, right)
    for path, why in skipped:
        log.warning("skipped %s: %s", path, why)
    for index, (l, r) in enumerate(pairs):
        yield index, load_image(l), load_image(r)


class LiveDepth:
    """Depth from a live source with latest-frame semantics: iterate for :class:`LiveResult` objects.

    Args:
        estimator: the ``DepthEstimator`` every pair goes through (built once; its maps and session reused).
        frames: (index, left, right) as :func:`source_frames` yields them.
        fps: read at most this many frames per second, as a camera would deliver them (a file's own rate);
            None or 0: as fast as the source gives them.
        max_frames: stop after computing this many pairs; None: at the end of the source.
        reuse_rows: apply the first pair's row fit (``result.rows``) to every later pair of its size instead of
            fitting again: the rows' offset belongs to the cameras and their calibration, not to the scene.
        warm_start: the network on at least every this many computed pairs, the pairs between refined from the
            last network pass's disparity (``warm_start.WarmStart``; ``result.source``); None: the network on
            every pair.
            Pairs are computed newest first, so a slow estimator's consecutive pairs lie further apart.
    """

    def __init__(self, estimator: DepthEstimator, frames: Iterable[tuple[int, np.ndarray, np.ndarray]],
                 fps: float | None = None, max_frames: int | None = None, reuse_rows: bool = True,
                 warm_start: int | None = None) -> None:
        self.estimator = estimator
        self._predict = estimator.predict if warm_start is None else WarmStart(estimator, warm_start).predict
        self.reuse_rows = reuse_rows
        self.rows: RowFit | None = None  # the fit applied to later pairs, once one pair had it
        self._frames = frames
        self._period = 1.0 / fps if fps else 0.0
        self.max_frames = max_frames
        self.slot = LatestFrame()
        self.computed = 0
        self._latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read, name="rresm-live-reader", daemon=True)

    def _read(self) -> None:
        error: BaseException | None = None
        start = time.monotonic()
        try:
            for count, (index, left, right) in enumerate(self._frames):
                if self._stop.is_set():
                    break
                if self._period:  # a file played at its own rate, as the camera gave it
                    delay = start + count * self._period - time.monotonic()
                    if delay > 0 and self._stop.wait(delay):
                        break
                self.slot.put(Frame(index, left, right, time.time()))
        except BaseException as e:  # handed to the consumer, which raises it in its own thread
            error = e
        finally:
            close = getattr(self._frames, "close", None)
            if close is not None:  # a generator over a video: its capture is released here, not at exit
                close()
            self.slot.close(error)

    def __iter__(self) -> Iterator[LiveResult]:
        self._reader.start()
        try:
            while self.max_frames is None or self.computed < self.max_frames:
                frame = self.slot.take()
                if frame is None:
                    return
                result = self._predict(frame.left, frame.right, rows=self._rows_for(frame))
                if self.reuse_rows and self.rows is None:
                    self.rows = getattr(result, "rows", None)
                live = LiveResult(frame.index, frame.captured, time.time(), result)
                self.computed += 1
                self._latencies.append(live.latency_ms)
                yield live
        finally:
            self.close()

    def _rows_for(self, frame: Frame) -> RowFit | None:
        fit = self.rows
        if fit is None or (fit.width, fit.height) != (frame.left.shape[1], frame.left.shape[0]):
            return None
        return fit

    def close(self) -> None:
        """Stop the reader and wait for it to end (at its next frame; at most ``READER_JOIN_S``): a reader thread
        still inside a video decoder while the interpreter exits can abort the process."""
        self._stop.set()
        if self._reader.is_alive() and self._reader is not threading.current_thread():
            self._reader.join(READER_JOIN_S)

    @property
    def median_latency_ms(self) -> float | None:
        return statistics.median(self._latencies) if self._latencies else None

    def status(self) -> str:
        """One line: frames in, computed, dropped, median latency."""
        median = self.median_latency_ms
        latency = "-" if median is None else f"{median:.0f} ms"
        return (f"frames in {self.slot.read}, computed {self.computed}, dropped {self.slot.dropped}, "
                f"median latency {latency}")
