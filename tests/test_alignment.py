"""The rectified-row check: synthetic shifts of known size, and the two real SCARED cases (misfit and good fit)."""
import json
import logging
import time

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from rresm_infer import DepthEstimator
from rresm_infer.alignment import DEFAULT_THRESHOLD_PX, check_alignment
from rresm_infer.cli import main

D5K1 = "scared_d5k1_toolkit_depth"
D1K1 = "scared_d1k1_raw_rectified"


def texture(h=240, w=320, seed=0):
    """Smooth random texture: corners everywhere, and LK can follow it."""
    noise = np.random.default_rng(seed).random((h // 4, w // 4)).astype(np.float32)
    img = cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def shifted(img, dx, dy):
    """The view content moved right by dx and down by dy (a point at (x, y) appears at (x + dx, y + dy))."""
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(img, m, img.shape[::-1], borderMode=cv2.BORDER_REFLECT)


def test_horizontal_disparity_only_passes():
    left = texture()
    check = check_alignment(left, shifted(left, -12, 0))
    assert check.misaligned is False and check.warning() is None
    assert check.matches >= 50 and abs(check.median_dy_px) < 0.3


@pytest.mark.parametrize("dy", [-6.0, 3.0])
def test_vertical_offset_is_measured_and_warned(dy):
    left = texture(seed=1)
    check = check_alignment(left, shifted(left, -12, dy))
    assert check.misaligned is True
    assert check.median_dy_px == pytest.approx(-dy, abs=0.5)  # dy = y_left - y_right
    assert "rectified rows disagree" in check.warning() and f"threshold {DEFAULT_THRESHOLD_PX:g} px" in check.warning()


def test_a_tilt_is_caught_by_the_absolute_median():
    """A rotation about the optical axis leaves the signed median near 0; |dy| sees it."""
    left = texture(seed=2)
    m = cv2.getRotationMatrix2D((160, 120), 2.0, 1.0)
    check = check_alignment(left, cv2.warpAffine(left, m, (320, 240), borderMode=cv2.BORDER_REFLECT))
    assert abs(check.median_dy_px) < 1.5 and check.misaligned is True


def test_too_few_features_is_no_verdict():
    flat = np.full((48, 64, 3), 128, np.uint8)
    check = check_alignment(flat, flat)
    assert check.misaligned is None and check.matches == 0 and check.warning() is None
    noise = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    # Two unrelated noise images: nothing survives the forward-backward check, so no false alarm.
    assert check_alignment(noise, noise[::-1].copy()).misaligned is None


def test_valid_mask_keeps_features_off_the_black_border():
    left = texture(seed=3)
    valid = np.zeros(left.shape, bool)
    valid[:, :160] = True
    check = check_alignment(left, shifted(left, -5, 0), valid)
    assert check.misaligned is False


def estimator(model_factory, root, calib):
    return DepthEstimator(model_factory(c=10.0), root / calib, scale=0.25)


def test_scared_misfit_warns(shared_data, model_factory, caplog):
    root = shared_data / D5K1
    est = estimator(model_factory, root, "endoscope_calibration_RECONSTRUCTED.yaml")
    caplog.set_level(logging.WARNING, logger="rresm_infer")
    r = est.predict(root / "left_51.png", root / "right_51.png")
    assert r.alignment.misaligned is True
    assert r.alignment.median_dy_px == pytest.approx(-16.0, abs=3.0)  # README: median SIFT dy -15.9 px
    assert any("rectified rows disagree" in w for w in r.warnings)
    assert any("rectified rows disagree" in rec.getMessage() and "left_51.png" in rec.getMessage()
               for rec in caplog.records)


def test_scared_good_calibration_does_not_warn(shared_data, model_factory):
    root = shared_data / D1K1
    est = estimator(model_factory, root, "endoscope_calibration_RECONSTRUCTED.yaml")
    r = est.predict(root / "raw" / "Left_Image.png", root / "raw" / "Right_Image.png")
    assert r.alignment.misaligned is False and r.alignment.matches >= 50
    assert r.alignment.median_abs_dy_px < 1.0  # README: 0.35 px median SIFT dy
    assert not any("rectified rows" in w for w in r.warnings)


def test_scared_misfit_in_the_cli_json(shared_data, model_factory, tmp_path):
    root = shared_data / D5K1
    res = CliRunner().invoke(main, [str(root / "left_51.png"), str(root / "right_51.png"), "--calib",
                                    str(root / "endoscope_calibration_RECONSTRUCTED.yaml"), "--model",
                                    str(model_factory(c=10.0)), "--scale", "0.25", "-o", str(tmp_path), "--json"])
    assert res.exit_code == 0, res.output
    (pair,) = json.loads(res.stdout)["pairs"]
    assert pair["alignment"]["misaligned"] is True and pair["alignment"]["median_dy_px"] < -10
    assert any("rectified rows disagree" in w for w in pair["warnings"])
    assert res.stderr == ""  # the warning is in the JSON, not printed twice


def test_switched_off(shared_data, model_factory):
    root = shared_data / D5K1
    est = DepthEstimator(model_factory(c=10.0), root / "endoscope_calibration_RECONSTRUCTED.yaml", scale=0.25,
                         alignment_check=False)
    r = est.predict(root / "left_51.png", root / "right_51.png")
    assert r.alignment is None and "alignment" not in r.timings and r.warnings == ()


def test_cost_is_a_few_milliseconds(shared_data):
    """1280 x 1024 rectified SCARED pair; measured ~5 ms on a loaded 2-core box, asserted with a wide margin."""
    from rresm_infer.calibration import StereoCalibration
    from rresm_infer.images import load_pair
    from rresm_infer.rectification import StereoRectifier

    root = shared_data / D1K1
    rect = StereoRectifier(StereoCalibration.from_file(root / "endoscope_calibration_RECONSTRUCTED.yaml"), (1280, 1024))
    left, right = rect.rectify(*load_pair(root / "raw" / "Left_Image.png", root / "raw" / "Right_Image.png"))
    valid = rect.valid_left()
    times = []
    for _ in range(15):
        t = time.perf_counter()
        check_alignment(left, right, valid)
        times.append(time.perf_counter() - t)
    assert min(times) < 0.025
