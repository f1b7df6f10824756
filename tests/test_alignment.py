"""The rectified-row check: synthetic shifts of known size, and the two real SCARED cases (misfit and good fit)."""
import json
import logging
import time

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from rresm_infer import DepthEstimator
from rresm_infer.alignment import (DEFAULT_THRESHOLD_PX, MIN_ROW_CORRECTION_PX, RowFit, aligned_right, check_alignment,
                                  fit_rows, realign_rows)
from rresm_infer.cli import main
from rresm_infer.errors import ImageError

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


# Row re-alignment: the fitted plane of vertical offsets, the resampling, and where the estimator and rresm-eval use it.

def planar(x, y, w, h, offset, tilt, stretch):
    return offset + tilt * (x - w / 2) / w + stretch * (y - h / 2) / h


def right_view(left, dx, offset=0.0, tilt=0.0, stretch=0.0):
    """The right view of ``left`` with disparity ``dx`` and rows that lie dy(x, y) (the plane) above the left's:
    a left feature at (x, y) is at (x - dx, y - dy) in it. dy is evaluated at the right view's pixel, which differs
    from the left's by under 0.01 px for these planes."""
    h, w = left.shape[:2]
    x, y = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    map_y = y + planar(x + dx, y, w, h, offset, tilt, stretch)
    return cv2.remap(left, x + dx, map_y.astype(np.float32), cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def test_row_fit_recovers_a_known_plane():
    left = texture(480, 640, seed=4)
    fit = fit_rows(left, right_view(left, 12, offset=0.4, tilt=0.3, stretch=-0.2))
    assert fit is not None and fit.inliers >= 100
    assert fit.offset_px == pytest.approx(0.4, abs=0.03)
    assert fit.tilt_px == pytest.approx(0.3, abs=0.06) and fit.stretch_px == pytest.approx(-0.2, abs=0.06)
    assert fit.largest_px == pytest.approx(0.4 + 0.15 + 0.1, abs=0.06) and fit.corrects()


def test_realigned_rows_meet_the_left():
    left = texture(480, 640, seed=5)
    right = right_view(left, 12, offset=-0.6, tilt=0.2)
    fit, aligned = aligned_right(left, right)
    assert aligned is not right and fit.offset_px == pytest.approx(-0.6, abs=0.03)
    again = fit_rows(left, aligned)
    assert again.largest_px < 0.06 and not again.corrects()


def test_realign_rows_resamples_a_ramp():
    """On a ramp that rises 1 level a row each output row must read y - dy(x, y): OpenCV's bicubic kernel
    (a = -0.75) is off a linear ramp by at most 0.048 px (measured over shifts 0-1 px in steps of 0.05), so 0.06
    levels; a wrong sign or term in the map is off by 0.3 px or more."""
    h, w = 64, 96
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    ramp = (y + 0.25 * x).astype(np.float32)
    fit = RowFit(offset_px=0.3, tilt_px=0.5, stretch_px=-0.4, width=w, height=h, inliers=100, residual_px=0.0)
    out = realign_rows(ramp, fit)
    expected = y - planar(x, y, w, h, 0.3, 0.5, -0.4) + 0.25 * x
    inner = (slice(3, -3), slice(3, -3))  # the replicated border bends the ramp
    np.testing.assert_allclose(out[inner], expected[inner], atol=0.06)


def test_exact_rows_and_misfits_are_left_alone():
    left = texture(480, 640, seed=6)
    exact = shifted(left, -12, 0)
    fit, aligned = aligned_right(left, exact)
    assert fit.largest_px < MIN_ROW_CORRECTION_PX and aligned is exact
    far = shifted(left, -12, 3.0)  # beyond the 2 px threshold: the calibration does not fit, nothing is hidden
    fit, aligned = aligned_right(left, far)
    assert fit.offset_px == pytest.approx(-3.0, abs=0.05) and aligned is far
    assert fit_rows(np.full((48, 64), 128, np.uint8), np.full((48, 64), 128, np.uint8)) is None


def test_estimator_realigns_and_says_so(model_factory, caplog):
    """The toy graph returns 100 x the right view's red channel, so the disparity shows which right view ran."""
    grey = texture(256, 320, seed=7)
    left = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    right = cv2.cvtColor(right_view(grey, 10, offset=0.5), cv2.COLOR_GRAY2BGR)
    model = model_factory(b=100.0)
    caplog.set_level(logging.INFO, logger="rresm_infer")
    r = DepthEstimator(model, min_network_side=0).predict(left, right)
    assert r.rows_realigned and r.rows.offset_px == pytest.approx(0.5, abs=0.03) and "rows" in r.timings
    np.testing.assert_array_equal(r.rectified_right, realign_rows(right, r.rows))
    np.testing.assert_allclose(r.disparity, r.rectified_right[..., 2] * (100.0 / 255.0), atol=1e-3)
    assert any("rows re-aligned" in rec.getMessage() for rec in caplog.records)
    off = DepthEstimator(model, min_network_side=0, align_rows=False).predict(left, right)
    assert off.rows is None and not off.rows_realigned and "rows" not in off.timings
    np.testing.assert_array_equal(off.rectified_right, right)


def test_a_given_row_fit_is_applied_without_fitting_again(model_factory, monkeypatch):
    """align_rows=<a result's rows>: the same right view as the fit made from that pair, with no tracking at all."""
    import rresm_infer.alignment as alignment

    grey = texture(256, 320, seed=9)
    left = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    right = cv2.cvtColor(right_view(grey, 10, offset=0.5, tilt=0.3), cv2.COLOR_GRAY2BGR)
    model = model_factory(b=100.0)
    fitted = DepthEstimator(model, min_network_side=0).predict(left, right)
    assert fitted.rows_realigned

    def no_fit(*args, **kwargs):
        raise AssertionError("fit_rows ran although a fit was given")

    monkeypatch.setattr(alignment, "fit_rows", no_fit)
    fixed = DepthEstimator(model, min_network_side=0, align_rows=fitted.rows)
    again = fixed.predict(left, right)
    assert again.rows is fitted.rows and again.rows_realigned and "rows" in again.timings
    np.testing.assert_array_equal(again.rectified_right, fitted.rectified_right)
    np.testing.assert_array_equal(again.disparity, fitted.disparity)
    # The same for one pair: predict(rows=...) on an estimator that fits by default.
    once = DepthEstimator(model, min_network_side=0).predict(left, right, rows=fitted.rows)
    assert once.rows is fitted.rows
    np.testing.assert_array_equal(once.rectified_right, fitted.rectified_right)
    # A fit that moves nothing (under 0.1 px) is carried but not applied.
    small = RowFit(offset_px=0.05, tilt_px=0.0, stretch_px=0.0, width=320, height=256, inliers=50, residual_px=0.1)
    r = DepthEstimator(model, min_network_side=0, align_rows=small).predict(left, right)
    assert r.rows is small and not r.rows_realigned
    np.testing.assert_array_equal(r.rectified_right, right)


def test_a_given_row_fit_of_another_size_or_a_wrong_type_is_refused(model_factory, tmp_path):
    grey = texture(256, 320, seed=10)
    cv2.imwrite(str(tmp_path / "l.png"), grey)
    cv2.imwrite(str(tmp_path / "r.png"), grey)
    fit = RowFit(offset_px=0.5, tilt_px=0.0, stretch_px=0.0, width=640, height=512, inliers=50, residual_px=0.1)
    model = model_factory()
    with pytest.raises(ImageError, match=r"l\.png.*images are 320x256 but the row fit given is for "
                                         r"640x512"):
        DepthEstimator(model, align_rows=fit).predict(tmp_path / "l.png", tmp_path / "r.png")
    with pytest.raises(ImageError, match=r"images are 320x256 but the row fit given is for 640x512"):
        DepthEstimator(model).predict(tmp_path / "l.png", tmp_path / "r.png", rows=fit)
    with pytest.raises(ValueError, match="rows must be a RowFit"):
        DepthEstimator(model).predict(tmp_path / "l.png", tmp_path / "r.png", rows=fit.as_dict())
    with pytest.raises(ValueError, match="align_rows must be True, False, None or a RowFit"):
        DepthEstimator(model, align_rows=fit.as_dict())
    assert DepthEstimator(model, align_rows=np.bool_(False)).align_rows is False


def test_cli_json_reports_the_rows(model_factory, tmp_path):
    grey = texture(256, 320, seed=8)
    cv2.imwrite(str(tmp_path / "l.png"), grey)
    cv2.imwrite(str(tmp_path / "r.png"), right_view(grey, 10, offset=-0.4))
    args = [str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", str(model_factory(c=10.0)), "--json",
            "--focal-px", "500", "--baseline-mm", "5"]
    res = CliRunner().invoke(main, args + ["-o", str(tmp_path / "a")])
    assert res.exit_code == 0, res.output
    (pair,) = json.loads(res.stdout)["pairs"]
    assert pair["rows"]["realigned"] is True and pair["rows"]["offset_px"] == pytest.approx(-0.4, abs=0.03)
    res = CliRunner().invoke(main, args + ["-o", str(tmp_path / "b"), "--no-align-rows"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["pairs"][0]["rows"] is None


def test_eval_gives_sgbm_the_same_realigned_pair():
    from rresm_infer.depth import image_evidence
    from rresm_infer.evaluation.baseline import SGBMConfig, sgbm_disparity
    from rresm_infer.evaluation.evaluate import sgbm_predictors

    left = cv2.cvtColor(texture(240, 320, seed=9), cv2.COLOR_GRAY2RGB)
    right = right_view(left, 8, offset=0.7)
    config = SGBMConfig(num_disparities=32)
    np.testing.assert_array_equal(sgbm_predictors(config)["sgbm_raw"](left, right),
                                  sgbm_disparity(left, aligned_right(left, right, image_evidence(left))[1], config))
    assert not np.array_equal(aligned_right(left, right)[1], right)  # the pair was re-aligned
    np.testing.assert_array_equal(sgbm_predictors(config, align_rows=False)["sgbm_raw"](left, right),
                                  sgbm_disparity(left, right, config))


def test_motorcycle_rows_and_what_realigning_them_gives_sgbm(shared_data):
    """Middlebury Motorcycle Q's right view lies ~0.3 px high (the model's EPE was lowest with it moved down by
    0.25-0.5 px, docs/accuracy.md); re-aligned, SGBM's EPE against the GT falls (1.53 -> 1.47 px measured)."""
    from rresm_infer.evaluation.baseline import SGBMConfig, sgbm_with_confidence
    from rresm_infer.evaluation.evaluate import load_sample, select_pairs
    from rresm_infer.evaluation.metrics import disparity_metrics

    s = load_sample(select_pairs(shared_data / "middlebury2014_motorcycle_Q")[0])
    fit, aligned = aligned_right(s.left, s.right)
    assert 0.2 < fit.offset_px < 0.45 and aligned is not s.right
    before = disparity_metrics(sgbm_with_confidence(s.left, s.right, SGBMConfig())[0], s.gt).epe
    after = disparity_metrics(sgbm_with_confidence(s.left, aligned, SGBMConfig())[0], s.gt).epe
    assert after < before - 0.03


@pytest.mark.parametrize("fit, message", [
    (RowFit(offset_px=5.0, tilt_px=0.0, stretch_px=0.0, width=320, height=256, inliers=50, residual_px=0.1),
     "reaches 5.00 px, beyond the 2 px"),
    (RowFit(offset_px=float("nan"), tilt_px=0.0, stretch_px=0.0, width=320, height=256, inliers=50, residual_px=0.1),
     "terms must be finite"),
])
def test_a_row_fit_that_would_not_be_applied_is_refused_not_ignored(model_factory, fit, message):
    """A given fit of 5 px or NaN used to be carried and silently not applied."""
    model = model_factory()
    with pytest.raises(ValueError, match=f"align_rows: the row fit.*{message}" if "reaches" in message
                       else f"align_rows: .*{message}"):
        DepthEstimator(model, align_rows=fit)
    grey = texture(256, 320, seed=11)
    with pytest.raises(ValueError, match=f"rows: .*{message}"):
        DepthEstimator(model, min_network_side=0).predict(grey, grey, rows=fit)


def test_align_rows_none_fits_every_pair(model_factory):
    """None is what result.rows is after a pair with too few features: passed on, it means fit each pair."""
    est = DepthEstimator(model_factory(), align_rows=None)
    assert est.align_rows is True and est.fixed_rows is None


@pytest.mark.parametrize("kwargs, name", [
    ({"min_confidence": "0.5"}, "min_confidence"), ({"min_confidence": None}, "min_confidence"),
    ({"target_disparity": float("inf")}, "target_disparity"),
])
def test_bad_constructor_values_are_value_errors_naming_the_argument(model_factory, kwargs, name):
    with pytest.raises(ValueError, match=name):
        DepthEstimator(model_factory(), **kwargs)
