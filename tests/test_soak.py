"""Long runs: frames through the stream helper, the estimator and the writers must not leak memory or files.

CI runs RRESM_SOAK_FRAMES (default 300) frames; the ``slow`` test runs 1000. Resident memory (VmRSS) is read after a
warm-up, when caches, the rectifier maps and onnxruntime's arena have reached their steady size.
"""
from __future__ import annotations

import gc
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from rresm_infer import DepthEstimator
from rresm_infer.stream import iter_stereo_video
from rresm_infer.writers import encode_outputs, write_outputs

WARMUP = 50
MAX_GROWTH_MB = 50.0
H, W = 96, 128  # per view; the video frame stacks two


def rss_mb() -> float:
    with open("/proc/self/status", encoding="ascii") as f:
        kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    return kb / 1024.0


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def stacked_video(path: Path, frames: int) -> Path:
    """Left on top, right below: the left texture shifted by 6 px, as a rectified stereo pair would be."""
    rng = np.random.default_rng(0)
    bases = []
    for _ in range(8):
        noise = rng.random((H // 4 + 1, W // 4 + 1, 3)).astype(np.float32)
        left = (cv2.resize(noise, (W, H), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)
        right = cv2.warpAffine(left, np.float32([[1, 0, -6], [0, 1, 0]]), (W, H), borderMode=cv2.BORDER_REFLECT)
        bases.append(np.vstack([left, right]))
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, (W, 2 * H))
    assert vw.isOpened()
    for i in range(frames):
        vw.write(bases[i % len(bases)])
    vw.release()
    return path


def soak(tmp_path: Path, model: Path, frames: int) -> dict[str, float]:
    K = np.array([[120.0, 0, 63.5], [0, 120.0, 47.5], [0, 0, 1]])
    from rresm_infer.calibration import StereoCalibration

    calib = StereoCalibration(K1=K, D1=np.zeros(5), K2=K, D2=np.zeros(5), R=np.eye(3), T=np.array([-4.0, 0, 0]))
    est = DepthEstimator(model, calib, intra_op_threads=1)
    video = stacked_video(tmp_path / "soak.avi", frames)
    out = tmp_path / "out"
    seen, base_rss, base_fds = 0, None, open_fds()  # before the video is opened: after the run all must be closed
    for index, left, right in iter_stereo_video(video, stacked="vertical"):
        result = est.predict(left, right)
        assert np.isfinite(result.depth[result.valid]).all()
        if index % 10 == 0:
            write_outputs(result, out, "frame", ply=True)  # same names: atomic replace over and over
        else:
            encode_outputs(result, "frame", ply=True)
        seen += 1
        if seen == WARMUP:
            gc.collect()
            base_rss = rss_mb()
    gc.collect()
    assert seen == frames
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["frame_depth.png", "frame_depth.tiff", "frame_disparity.png", "frame_depth_color.png", "frame.ply"])
    return {"frames": seen, "rss_growth_mb": rss_mb() - base_rss, "fd_growth": open_fds() - base_fds,
            "rss_mb": rss_mb()}


def _check(stats: dict[str, float]) -> None:
    print(f"soak: {stats}")
    assert stats["rss_growth_mb"] < MAX_GROWTH_MB, stats
    # Every video handle and temp file closed: none more open than before (fewer: an earlier test's, closed since).
    assert stats["fd_growth"] <= 0, stats


def test_soak(tmp_path, red_model):
    _check(soak(tmp_path, red_model, int(os.environ.get("RRESM_SOAK_FRAMES", "300"))))


@pytest.mark.slow
def test_soak_1000_frames(tmp_path, red_model):
    _check(soak(tmp_path, red_model, 1000))
