import cv2
import numpy as np
import pytest

from rresm_infer.errors import ImageError
from rresm_infer.stream import iter_stereo_video, split_stacked

W, H = 32, 24


def frame(i, shade):
    """Flat frames: MJPG keeps flat areas within a few grey levels, so the values can be checked."""
    return np.full((H, W, 3), (shade + 20 * i) % 256, dtype=np.uint8)


def write_video(path, frames):
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h))
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()
    return path


def test_vertical_stack_left_on_top(tmp_path):
    p = write_video(tmp_path / "v.avi", [np.vstack([frame(i, 40), frame(i, 160)]) for i in range(4)])
    got = list(iter_stereo_video(p, stacked="vertical"))
    assert [i for i, _, _ in got] == [0, 1, 2, 3]
    for i, l, r in got:
        assert l.shape == (H, W, 3) and r.shape == (H, W, 3)
        assert abs(float(l.mean()) - (40 + 20 * i)) < 3 and abs(float(r.mean()) - (160 + 20 * i)) < 3


def test_side_by_side(tmp_path):
    p = write_video(tmp_path / "h.avi", [np.hstack([frame(i, 40), frame(i, 160)]) for i in range(3)])
    got = list(iter_stereo_video(p, stacked="horizontal"))
    assert len(got) == 3
    assert abs(float(got[2][1].mean()) - 80) < 3 and abs(float(got[2][2].mean()) - 200) < 3


def test_two_files_and_length_mismatch(tmp_path):
    lp = write_video(tmp_path / "l.avi", [frame(i, 10) for i in range(3)])
    rp = write_video(tmp_path / "r.avi", [frame(i, 100) for i in range(3)])
    got = list(iter_stereo_video(lp, rp))
    assert len(got) == 3 and abs(float(got[1][2].mean()) - 120) < 3
    short = write_video(tmp_path / "s.avi", [frame(i, 100) for i in range(2)])
    seen = []
    with pytest.raises(ImageError, match="differ in length"):
        for item in iter_stereo_video(lp, short):
            seen.append(item[0])
    assert seen == [0, 1]


def test_errors(tmp_path):
    with pytest.raises(ImageError, match="not found"):
        list(iter_stereo_video(tmp_path / "none.avi", stacked="vertical"))
    (tmp_path / "bad.avi").write_bytes(b"not a video")
    with pytest.raises(ImageError):
        list(iter_stereo_video(tmp_path / "bad.avi", stacked="vertical"))
    with pytest.raises(ImageError, match="even height"):
        split_stacked(np.zeros((5, 4, 3), np.uint8), "vertical")
    with pytest.raises(ValueError):
        list(iter_stereo_video(tmp_path / "x.avi"))


def test_a_fifo_named_like_a_video_is_named_as_what_it_is(tmp_path):
    import os

    fifo = tmp_path / "v.mp4"
    os.mkfifo(fifo)
    with pytest.raises(ImageError, match="video is a FIFO"):
        list(iter_stereo_video(fifo, stacked="vertical"))
    with pytest.raises(ImageError, match="video file not found"):
        list(iter_stereo_video(tmp_path / "missing.mp4", stacked="vertical"))
