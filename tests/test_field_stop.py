"""Issue 31, item 1: the laparoscope's field stop found from the image (its own noise floor), never valid.

The rendered pair has a field stop of sensor noise at grey 9-11, above ``depth.DARK_LEVEL``: before, the network
drew a confident depth over about a tenth of it. The shared real frames lose no tissue pixel to the search.
"""
from __future__ import annotations

import json
import subprocess
import sys
from unittest import mock

import cv2
import numpy as np
import pytest

import rresm_infer.estimator as estimator_module
from export.synthetic import ENDOSCOPIC, render_pair
from rresm_infer import DepthEstimator
from rresm_infer.depth import DARK_LEVEL
from rresm_infer.field_stop import RIM_DIAGONAL, RIM_PX, find_field_stop

from test_swapped_views import hamlyn_calibration

H, W = 576, 720  # a PAL laparoscope frame


def stopped_pair(seed: int = 4, radius: float = 330.0, edge: float = 3.0):
    """A rendered endoscopic pair seen through a circular field stop whose outside is noise at grey 9-11 (fresh
    in each view), with a soft edge of ``edge`` px; also the stop (bool H x W: outside the radius), where it is
    noise alone (outside the soft edge) and the pair's geometry."""
    pair = render_pair(seed, H, W, look=ENDOSCOPIC, max_instruments=1)
    yy, xx = np.mgrid[0:H, 0:W]
    r = np.hypot(xx - (W - 1) / 2, yy - (H - 1) / 2)
    inside = np.clip((radius - r) / edge + 0.5, 0, 1)[..., None]
    rng = np.random.default_rng(seed)
    views = []
    for view in (pair.left, pair.right):
        noise = rng.integers(9, 12, (H, W, 1)).repeat(3, 2).astype(np.float32)
        views.append(np.round(inside * view + (1 - inside) * noise).astype(np.uint8))
    return views[0], views[1], r > radius, r >= radius + edge / 2, pair


def reach(shape) -> int:
    return RIM_PX + int(round(RIM_DIAGONAL * np.hypot(*shape)))


def test_noisy_field_stop_is_found_and_never_valid():
    left, right, truth, noise, pair = stopped_pair()
    assert left[noise].min() > DARK_LEVEL  # what the fixed level alone lets through
    est = DepthEstimator(focal_px=pair.focal_px, baseline_mm=pair.baseline_mm)
    result = est.predict(left, right)
    assert abs(result.field_stop_fraction - truth.mean()) < 0.01
    assert not (result.valid & noise).any()
    assert np.isnan(result.depth[noise]).all()
    assert result.valid.mean() > 0.3 and "field_stop" in result.timings
    # Without the search the network's depth there is valid (the issue: 9 % of the stop at confidence 0.8-0.97).
    with mock.patch.object(estimator_module, "find_field_stop", lambda *args: None):
        before = est.predict(left, right)
    assert (before.valid & noise).sum() > 0.01 * noise.sum()


def test_noisy_field_stop_in_the_command_json(tmp_path):
    left, right, truth, _, pair = stopped_pair()
    cv2.imwrite(str(tmp_path / "left.png"), left)
    cv2.imwrite(str(tmp_path / "right.png"), right)
    proc = subprocess.run(
        [sys.executable, "-m", "rresm_infer", tmp_path / "left.png", tmp_path / "right.png", "-o", tmp_path / "out",
         "--json", "--preset", "fast", "--focal-px", str(pair.focal_px), "--baseline-mm", str(pair.baseline_mm)],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    entry = json.loads(proc.stdout)["pairs"][0]
    assert abs(entry["field_stop_fraction"] - truth.mean()) < 0.01
    assert "field_stop" in entry["timings_ms"]


def scene(shape=(200, 240), seed=0) -> np.ndarray:
    """Smooth random tissue-like brightness 40-220 (uint8 H x W)."""
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 3.0)
    return cv2.normalize(noise, None, 40, 220, cv2.NORM_MINMAX).astype(np.uint8)


def with_stop(image: np.ndarray, outside: np.ndarray, floor: int, sigma: float, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = image.copy()
    out[outside] = np.clip(np.round(rng.normal(floor, sigma, outside.sum())), 0, 255).astype(np.uint8)
    return out


def disc_outside(shape, radius_fraction=0.95) -> np.ndarray:
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    return np.hypot(xx - (w - 1) / 2, yy - (h - 1) / 2) > radius_fraction * min(h, w) / 2 * 1.2


@pytest.mark.parametrize("floor, sigma", [(0, 0.0), (10, 1.0), (20, 1.6)])
def test_the_stop_is_its_floor_plus_a_bounded_rim(floor, sigma):
    image = scene()
    truth = disc_outside(image.shape)
    found = find_field_stop(with_stop(image, truth, floor, sigma))
    assert found is not None and found[truth].all()
    # What it adds lies within the rim's reach of the stop (a square: distance along rows and columns).
    grown = cv2.dilate(truth.astype(np.uint8), np.ones((2 * reach(truth.shape) + 1,) * 2, np.uint8)).astype(bool)
    assert not (found & ~grown).any()


def test_an_unlit_cavity_inside_the_image_is_not_the_stop():
    image = scene()
    truth = disc_outside(image.shape)
    cavity = np.zeros_like(truth)
    cavity[80:120, 100:140] = True
    dark = with_stop(image, truth | cavity, 10, 1.0)
    found = find_field_stop(dark)
    assert found is not None and not found[90:110, 110:130].any()
    assert find_field_stop(with_stop(image, cavity, 10, 1.0)) is None


def test_a_textured_or_small_dark_border_is_not_a_stop():
    image = scene()
    truth = disc_outside(image.shape)
    assert find_field_stop(with_stop(image, truth, 12, 6.0)) is None  # dark tissue, not a noise floor
    assert find_field_stop(image) is None
    patch = np.zeros_like(truth)
    patch[:12, :20] = True  # 20 of the top band's columns: under 5 % of the whole band
    assert find_field_stop(with_stop(image, patch, 10, 1.0)) is None
    patch[:12, :60] = True
    assert find_field_stop(with_stop(image, patch, 10, 1.0)) is not None


def test_the_rectified_window_edge_is_a_border():
    image = scene()
    window = np.zeros(image.shape, bool)
    window[20:-20, 30:-30] = True
    image[~window] = 0
    ring = window & ~cv2.erode(window.astype(np.uint8), np.ones((25, 25), np.uint8)).astype(bool)
    found = find_field_stop(with_stop(image, ring, 11, 1.2), window)
    assert found is not None and found[ring].all() and not found[~window].any()


# ---------------------------------------------------------------------------------------------------------------
# The shared real frames: no tissue pixel lost.

def real_frames(root):
    s1, f50, s5 = (root / "scared_d1k1_raw_rectified", root / "scared_d1k1_f50_rectified",
                   root / "scared_d5k1_toolkit_depth")
    hamlyn, moto, kitti = (root / "hamlyn_phantom_f7_0100", root / "middlebury2014_motorcycle_Q",
                           root / "kitti2015_000005_10")
    return {
        "scared_d1k1_raw": ({"calibration": s1 / "endoscope_calibration_RECONSTRUCTED.yaml"},
                            s1 / "raw" / "Left_Image.png", s1 / "raw" / "Right_Image.png"),
        "scared_f50": ({"focal_px": 1035.03, "baseline_mm": 4.14}, f50 / "left_finalpass_frame_data000050.png",
                       f50 / "right_finalpass_frame_data000050.png"),
        "scared_d5k1": ({"calibration": s5 / "endoscope_calibration_RECONSTRUCTED.yaml"}, s5 / "left_51.png",
                        s5 / "right_51.png"),
        "hamlyn_f7": ({"calibration": hamlyn_calibration(hamlyn)}, hamlyn / "f7_dynamic_deint_L_0100.png",
                      hamlyn / "f7_dynamic_deint_R_0100.png"),
        "motorcycle": ({"calibration": moto / "calib.txt"}, moto / "im0.png", moto / "im1.png"),
        "kitti": ({"focal_px": 721.5377, "baseline_mm": 537.0}, kitti / "stereo_left.png",
                  kitti / "stereo_right.png"),
    }


@pytest.mark.parametrize("name", ["scared_d1k1_raw", "scared_f50", "scared_d5k1", "hamlyn_f7", "motorcycle",
                                  "kitti"])
def test_real_frames_lose_no_tissue(shared_data, name):
    kwargs, left, right = real_frames(shared_data)[name]
    # The row fit left out: its features are looked for in the content, so a stop moves it by a thousandth of a
    # pixel and flips a few pixels at the confidence threshold either way, which is not the search losing tissue.
    est = DepthEstimator(preset="fast", align_rows=False, **kwargs)
    result = est.predict(left, right)
    with mock.patch.object(estimator_module, "find_field_stop", lambda *args: None):
        without = est.predict(left, right)
    lost = without.valid & ~result.valid
    if name != "scared_f50":
        assert result.field_stop_fraction == 0.0 and not lost.any()
        return
    # Passed rectified, with the rectification's black border: that border is the stop, and what is lost is its
    # interpolated rim, within the rim's reach of black pixels.
    black = (result.rectified_left.max(axis=2) <= DARK_LEVEL).astype(np.uint8)
    near_black = cv2.dilate(black, np.ones((2 * reach(black.shape) + 1,) * 2, np.uint8)).astype(bool)
    assert 0.02 < result.field_stop_fraction < 0.06
    assert not (lost & ~near_black).any() and lost.sum() < 0.002 * lost.size
