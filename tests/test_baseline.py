"""StereoSGBM reference: hole filling by hand, and the Middlebury Motorcycle check from the data README."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from rresm_infer.evaluation.baseline import SGBMConfig, fill_holes, sgbm_disparity
from rresm_infer.errors import ImageError, RRESMError
from rresm_infer.formats import read_disparity
from rresm_infer.evaluation.metrics import disparity_metrics, valid_prediction_mask

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
MOTORCYCLE = SHARED_DATA / "middlebury2014_motorcycle_Q"
NAN = np.nan


def test_fill_holes_takes_the_smaller_neighbour():
    d = np.array(
        [
            [NAN, 5.0, NAN, NAN, 9.0, NAN],  # row-end holes copy the only neighbour; inner ones min(5, 9)
            [7.0, 0.0, -1.0, 3.0, np.inf, 4.0],  # 0, negative and inf are holes too
            [NAN] * 6,  # nothing to fill from: stays NaN
        ],
        dtype=np.float32,
    )
    out = fill_holes(d)
    np.testing.assert_array_equal(out[0], [5, 5, 5, 5, 9, 9])
    np.testing.assert_array_equal(out[1], [7, 3, 3, 3, 3, 4])
    assert np.isnan(out[2]).all()
    assert out.dtype == np.float32
    assert np.isnan(d[0, 0])  # input untouched


def test_fill_holes_leaves_a_dense_map_alone():
    d = np.arange(1, 13, dtype=np.float32).reshape(3, 4)
    np.testing.assert_array_equal(fill_holes(d), d)


def test_bad_inputs_are_refused():
    grey = np.zeros((8, 32), np.uint8)
    with pytest.raises(ImageError):
        sgbm_disparity(grey, np.zeros((8, 33), np.uint8))
    with pytest.raises(ImageError):
        sgbm_disparity(grey.astype(np.float32), grey.astype(np.float32))
    with pytest.raises(RRESMError):
        SGBMConfig(num_disparities=100)
    with pytest.raises(RRESMError):
        SGBMConfig(block_size=4)


def test_constant_shift_is_recovered():
    # A random texture shifted by 7 px: right(x - 7) = left(x), the right camera sees each point 7 px further left.
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (64, 200), dtype=np.uint8), (3, 3), 0)
    left, right = texture[:, :-7], texture[:, 7:]
    d = sgbm_disparity(left, right, SGBMConfig(num_disparities=32), fill=True)
    inner = d[8:-8, 16:-8]
    assert np.isfinite(inner).all()
    assert np.abs(inner - 7.0).max() < 0.25


@pytest.mark.skipif(not MOTORCYCLE.is_dir(), reason=f"shared test data not found at {MOTORCYCLE}")
def test_middlebury_motorcycle_matches_the_data_readme():
    # README: "SGBM on non-occluded pixels EPE 0.65 px, bad3 2.9%" -- the usual SGBM figure, over the pixels where
    # SGBM answers. Default settings (block 5, uniqueness 10, speckle 100/2, LR check 1, 192 disparities, left padding)
    # measured 0.635 px and 2.99 % over 96.8 % of the non-occluded GT; dense after hole filling 0.84 px.
    left = cv2.imread(str(MOTORCYCLE / "im0.png"))
    right = cv2.imread(str(MOTORCYCLE / "im1.png"))
    gt = read_disparity(MOTORCYCLE / "disp0GT.pfm")
    noc = cv2.imread(str(MOTORCYCLE / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE) == 255

    raw = sgbm_disparity(left, right)
    m = disparity_metrics(raw, gt, noc)
    on_answered = disparity_metrics(raw, np.where(valid_prediction_mask(raw), gt, NAN), noc)
    assert m.epe_valid == pytest.approx(0.65, abs=0.08)
    assert on_answered.epe == pytest.approx(m.epe_valid)
    assert on_answered.bad3 == pytest.approx(2.9, abs=0.6)
    assert m.coverage > 0.95  # the left padding keeps the leftmost 192 columns

    filled = disparity_metrics(sgbm_disparity(left, right, fill=True), gt, noc)
    assert filled.coverage == 1.0
    assert filled.epe < 1.0
