"""Stereo video: two files (left, right), or one file with both views stacked in each frame.

SCARED's ``rgb.mp4`` stacks them vertically, left on top. Frames come out as OpenCV decodes them (BGR uint8).
"""
from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

from .errors import ImageError
from .formats import c_stderr_captured, library_said, require_regular_file

STACKINGS = ("vertical", "horizontal")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".wmv")


def is_video(path: str | Path) -> bool:
    return Path(path).suffix.lower() in VIDEO_SUFFIXES


def _capture(path: Path) -> tuple[cv2.VideoCapture, str]:
    """The opened (or not) capture and what FFmpeg and OpenCV printed meanwhile ("moov atom not found"): one
    line of ours says why a video cannot be read, not theirs before it."""
    with c_stderr_captured() as said:
        cap = cv2.VideoCapture(str(path))
    return cap, library_said("".join(said))


@contextmanager
def _open(path: Path) -> Iterator[cv2.VideoCapture]:
    st = require_regular_file(path, ImageError, "video")  # a FIFO or /dev/zero named v.mp4: said so, never opened
    if st.st_size == 0:
        raise ImageError("video file is empty", path)
    cap, said = _capture(path)
    try:
        if not cap.isOpened():
            raise ImageError(f"not a readable video{f' (the decoder said: {said})' if said else ''}", path)
        yield cap
    finally:
        cap.release()


def check_video(path: str | Path) -> None:
    """An ImageError naming ``path`` unless it is a video OpenCV can open."""
    with _open(Path(path)):
        pass


def _container_says(path: str | Path, prop: int) -> float:
    """A property the video's container states (0 where it states none, or the file is no regular file, which
    reading it then reports)."""
    path = Path(path)
    if not path.is_file() or path.stat().st_size == 0:
        return 0.0
    cap, _ = _capture(path)  # a file that cannot be read is reported when it is read
    try:
        return float(cap.get(prop)) if cap.isOpened() else 0.0
    finally:
        cap.release()


def frame_count(path: str | Path) -> int | None:
    """The number of frames the container says it holds (for a progress bar's total), or None."""
    count = int(_container_says(path, cv2.CAP_PROP_FRAME_COUNT))
    return count if count > 0 else None


def frame_rate(path: str | Path) -> float | None:
    """The frame rate the container states (a file played as its camera gave it), or None."""
    fps = _container_says(path, cv2.CAP_PROP_FPS)
    return fps if 0 < fps < 1000 else None


def split_stacked(frame: np.ndarray, stacked: str) -> tuple[np.ndarray, np.ndarray]:
    """One frame holding both views -> (left, right); vertical = left on top, horizontal = left on the left."""
    h, w = frame.shape[:2]
    if stacked == "vertical":
        if h % 2:
            raise ImageError(f"a vertically stacked frame needs an even height, got {h}")
        return frame[: h // 2], frame[h // 2 :]
    if stacked == "horizontal":
        if w % 2:
            raise ImageError(f"a side-by-side frame needs an even width, got {w}")
        return frame[:, : w // 2], frame[:, w // 2 :]
    raise ValueError(f"stacked must be one of {STACKINGS}, got {stacked!r}")


def iter_stereo_video(
    left: str | Path, right: str | Path | None = None, stacked: str | None = None
) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """Yield (frame index, left, right). Give ``right`` for two files, or ``stacked`` for one file.

    With two files of different lengths, the common frames are yielded and then ImageError is raised: a
    silently dropped tail would hide a sync problem.
    """
    left = Path(left)
    if (right is None) == (stacked is None):
        raise ValueError("give either a right video or stacked='vertical'|'horizontal'")
    if stacked is not None:
        if stacked not in STACKINGS:
            raise ValueError(f"stacked must be one of {STACKINGS}, got {stacked!r}")
        with _open(left) as cap:
            index = 0
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                l, r = split_stacked(frame, stacked)
                yield index, np.ascontiguousarray(l), np.ascontiguousarray(r)
                index += 1
        if index == 0:
            raise ImageError("video has no frames", left)
        return
    right = Path(right)  # type: ignore[arg-type]
    with _open(left) as cap_l, _open(right) as cap_r:
        index = 0
        while True:
            ok_l, frame_l = cap_l.read()
            ok_r, frame_r = cap_r.read()
            if not ok_l or not ok_r:
                break
            yield index, frame_l, frame_r
            index += 1
        if ok_l != ok_r:
            longer = left if ok_l else right
            raise ImageError(f"the two videos differ in length; the other one ended after {index} frames", longer)
    if index == 0:
        raise ImageError("video has no frames", left)
