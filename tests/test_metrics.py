"""Metrics on hand-made maps whose answers are worked out by hand in the comments."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rresm_infer.evaluation.metrics import (
    band_epe,
    boundary_mask,
    depth_coverage,
    depth_mae,
    disparity_metrics,
    disparity_report,
    ground_truth_mask,
    keyframe_means,
    scared_mae,
)

NAN = np.nan


def test_perfect_prediction_scores_zero():
    gt = np.array([[10.0, 20.0], [30.0, 40.0]])
    m = disparity_metrics(gt, gt)
    assert (m.n_gt, m.coverage, m.epe, m.rms, m.bad1, m.bad3, m.d1) == (4, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_known_errors():
    # errors 0.5, 1.5, 2.5, 4.0 -> EPE 8.5/4, RMS sqrt((0.25+2.25+6.25+16)/4), Bad-1 3/4, Bad-2 2/4, Bad-3 1/4
    gt = np.array([[10.0, 10.0, 10.0, 10.0]])
    pred = gt + np.array([[0.5, -1.5, 2.5, -4.0]])
    m = disparity_metrics(pred, gt)
    assert m.epe == pytest.approx(2.125)
    assert m.rms == pytest.approx(math.sqrt(24.75 / 4))
    assert (m.bad1, m.bad2, m.bad3) == pytest.approx((75.0, 50.0, 25.0))
    # 4 px error on a 10 px GT: > 3 px and > 0.5 px (5 %) -> D1 error
    assert m.d1 == pytest.approx(25.0)


def test_d1_needs_both_conditions():
    # err 4 on gt 100: > 3 px but only 4 % -> not D1; err 6 on gt 100: 6 % -> D1;
    # err 2 on gt 10: 20 % but <= 3 px -> not D1.
    gt = np.array([[100.0, 100.0, 10.0]])
    pred = np.array([[104.0, 106.0, 12.0]])
    m = disparity_metrics(pred, gt)
    assert m.d1 == pytest.approx(100.0 / 3)
    assert m.bad3 == pytest.approx(200.0 / 3)


def test_missing_prediction_counts_as_zero_and_as_error():
    # GT 0.5 everywhere; pred: one exact, one NaN, one 0, one negative.
    # The three missing count as disparity 0 -> error 0.5 each: EPE 1.5/4, and always Bad/D1 errors
    # (although 0.5 px < 1 px): Bad-1 = D1 = 75 %. Coverage 1/4; EPE over valid = 0.
    gt = np.full((1, 4), 0.5)
    pred = np.array([[0.5, NAN, 0.0, -3.0]])
    m = disparity_metrics(pred, gt)
    assert m.coverage == pytest.approx(0.25)
    assert m.epe == pytest.approx(0.375)
    assert m.epe_valid == 0.0
    assert m.rms == pytest.approx(math.sqrt(3 * 0.25 / 4))
    assert (m.bad1, m.bad2, m.bad3, m.d1) == pytest.approx((75.0, 75.0, 75.0, 75.0))


def test_only_gt_pixels_are_evaluated():
    # GT unknown (NaN, inf, 0, negative) and GT >= max_disparity are not scored, whatever the prediction.
    gt = np.array([[NAN, np.inf, 0.0, -1.0, 192.0, 250.0, 20.0]])
    pred = np.array([[5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 21.0]])
    m = disparity_metrics(pred, gt)
    assert m.n_gt == 1 and m.epe == pytest.approx(1.0)
    assert disparity_metrics(pred, gt, max_disparity=300).n_gt == 3  # 192 and 250 now count
    assert ground_truth_mask(gt).tolist() == [[False] * 6 + [True]]


def test_all_and_noc_report():
    # Left pixel occluded with a 10 px error; right pixel exact.
    gt = np.array([[30.0, 40.0]])
    pred = np.array([[40.0, 40.0]])
    noc = np.array([[False, True]])
    report = disparity_report(pred, gt, noc)
    assert report["all"].epe == pytest.approx(5.0) and report["all"].n_gt == 2
    assert report["noc"].epe == 0.0 and report["noc"].n_gt == 1
    assert set(disparity_report(pred, gt)) == {"all"}


def test_empty_gt_gives_nan():
    m = disparity_metrics(np.ones((2, 2)), np.full((2, 2), NAN))
    assert m.n_gt == 0 and math.isnan(m.epe) and math.isnan(m.coverage) and math.isnan(m.d1)
    assert math.isnan(disparity_metrics(np.full((1, 2), NAN), np.ones((1, 2))).epe_valid)


def test_shape_mismatch_is_refused():
    with pytest.raises(ValueError):
        disparity_metrics(np.ones((2, 2)), np.ones((2, 3)))


def test_depth_mae_known_value():
    # 10 pixels, GT on 2 of them (20 % coverage): |52 - 50| and a missing prediction costing its GT 60 -> (2+60)/2
    gt = np.full((2, 5), NAN)
    gt[0, 0], gt[1, 4] = 50.0, 60.0
    pred = np.full((2, 5), 55.0)
    pred[0, 0], pred[1, 4] = 52.0, NAN
    assert depth_mae(pred, gt) == pytest.approx(31.0)


def test_depth_mae_skips_frames_under_ten_percent_gt():
    gt = np.zeros((10, 10))  # 0 = unknown, as in the SCARED PNGs
    gt.flat[:9] = 40.0  # 9 % of the frame
    pred = np.full((10, 10), 41.0)
    assert depth_mae(pred, gt) is None
    gt.flat[9] = 40.0  # exactly 10 %: kept
    assert depth_mae(pred, gt) == pytest.approx(1.0)
    assert depth_mae(pred, np.zeros((10, 10)), min_gt_coverage=0.0) is None


def test_scared_mae_means_frames_per_keyframe_then_keyframes():
    # keyframe A: frames 1, 3 (+ a skipped frame) -> 2; keyframe B: one frame 10 -> 10;
    # keyframe C: only skipped frames -> absent. Score = (2 + 10) / 2 = 6, not the frame mean 14/3.
    frames = [("A", 1.0), ("A", None), ("A", 3.0), ("B", 10.0), ("C", None), ("C", math.nan)]
    assert keyframe_means(frames) == {"A": 2.0, "B": 10.0}
    assert scared_mae(frames) == pytest.approx(6.0)
    assert math.isnan(scared_mae([("A", None)]))


def test_depth_coverage_counts_gt_pixels_with_a_depth():
    # GT on the 4 pixels of row 0 (NaN and 0 unknown); predictions there: 30, NaN, -1, inf -> 1 depth of 4.
    # Row 1's predictions lie where there is no GT and do not count.
    gt = np.array([[40.0, 40.0, 40.0, 40.0], [NAN, 0.0, NAN, NAN]])
    pred = np.array([[30.0, NAN, -1.0, np.inf], [5.0, 5.0, 5.0, 5.0]])
    assert depth_coverage(pred, gt) == pytest.approx(0.25)
    assert math.isnan(depth_coverage(pred, np.full((2, 4), NAN)))


def test_band_epe_is_the_mean_error_of_each_band_by_a_pixel_loop():
    rng = np.random.default_rng(3)
    gt = rng.uniform(1, 120, (30, 40))
    gt[rng.random(gt.shape) < 0.1] = NAN
    pred = gt + rng.normal(0, 2, gt.shape)
    pred[rng.random(gt.shape) < 0.05] = NAN  # missing (as is <= 0): counts as disparity 0
    got = band_epe(pred, gt)
    bands = [(0, 8), (8, 16), (16, 32), (32, 64), (64, math.inf)]
    for (lo, hi), key in zip(bands, ["epe_d0_8", "epe_d8_16", "epe_d16_32", "epe_d32_64", "epe_d64_"]):
        errors = [abs((p if np.isfinite(p) and p > 0 else 0.0) - g) for p, g in zip(pred.ravel(), gt.ravel())
                  if np.isfinite(g) and lo <= g < hi and g < 192]
        assert got[key] == pytest.approx(sum(errors) / len(errors), rel=1e-12)


def test_band_without_pixels_is_nan():
    gt = np.full((4, 5), 20.0)
    assert math.isnan(band_epe(gt, gt)["epe_d0_8"]) and band_epe(gt, gt)["epe_d16_32"] == 0.0


def test_boundary_mask_by_a_pixel_loop():
    rng = np.random.default_rng(4)
    gt = np.where(rng.random((12, 15)) < 0.3, 30.0, 10.0) + rng.uniform(0, 0.5, (12, 15))
    gt[2, 3] = NAN
    want = np.zeros(gt.shape, bool)
    jumps = []
    for y in range(12):
        for x in range(15):
            for ny, nx in ((y, x + 1), (y + 1, x)):
                if ny < 12 and nx < 15 and np.isfinite(gt[y, x]) and np.isfinite(gt[ny, nx]) and abs(gt[y, x] - gt[ny, nx]) > 1:
                    jumps += [(y, x), (ny, nx)]
    for y, x in jumps:
        want[max(0, y - 2):y + 3, max(0, x - 2):x + 3] = True
    np.testing.assert_array_equal(boundary_mask(gt), want)
    assert not boundary_mask(np.full((6, 6), 5.0)).any()
