import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rresm_infer.padding import (
    Padding, disparity_enlargement, network_size, pad_to_multiple, padding_for, resize_disparity, resize_image,
    scaled_size, unpad,
)


@settings(max_examples=60, deadline=None)
@given(h=st.integers(1, 70), w=st.integers(1, 70), m=st.sampled_from([1, 4, 8, 32]))
def test_pad_unpad_round_trip(h, w, m):
    x = np.random.default_rng(h * 100 + w).random((1, 3, h, w)).astype(np.float32)
    padded, pad = pad_to_multiple(x, m)
    assert padded.shape[2] % m == 0 and padded.shape[3] % m == 0
    assert padded.shape[2] - h < m and padded.shape[3] - w < m
    np.testing.assert_array_equal(padded[:, :, :h, :w], x)  # top-left stays put
    np.testing.assert_array_equal(unpad(padded, pad), x)


def test_padding_replicates_the_edge():
    x = np.arange(2 * 3, dtype=np.float32).reshape(1, 1, 2, 3)
    padded, pad = pad_to_multiple(x, 4)
    assert pad == Padding(bottom=2, right=1)
    expected = np.array([[0, 1, 2, 2], [3, 4, 5, 5], [3, 4, 5, 5], [3, 4, 5, 5]], dtype=np.float32)
    np.testing.assert_array_equal(padded[0, 0], expected)


def test_padding_for_values():
    assert padding_for(1024, 1280, 32) == Padding(0, 0)
    assert padding_for(1025, 1279, 32) == Padding(31, 1)
    with pytest.raises(ValueError):
        padding_for(10, 10, 0)


def test_scaled_size_and_resize():
    assert scaled_size(1280, 1024, 0.5) == (640, 512)
    assert scaled_size(3, 3, 0.1) == (1, 1)
    with pytest.raises(ValueError):
        scaled_size(10, 10, 1.5)
    img = np.zeros((8, 8, 3), np.uint8)
    img[:4] = 200
    small = resize_image(img, (4, 4))
    np.testing.assert_array_equal(small[:2], 200)  # INTER_AREA = block means
    np.testing.assert_array_equal(small[2:], 0)


def test_resize_disparity_multiplies_by_width_ratio():
    d = np.full((4, 5), 7.0, dtype=np.float32)
    up = resize_disparity(d, (10, 8))
    assert up.shape == (8, 10)
    np.testing.assert_allclose(up, 14.0)
    # Only the width ratio counts: disparity is horizontal.
    np.testing.assert_allclose(resize_disparity(d, (15, 4)), 21.0)
    assert resize_disparity(d, (5, 4)) is d


def test_network_size_enlarges_small_cameras_only():
    assert network_size(1280, 1024, 1.0, 512) == (1280, 1024)
    assert network_size(360, 288, 1.0, 512) == (640, 512)  # the Hamlyn phantom's camera
    assert network_size(100, 80, 1.0, 512) == (400, 320)  # at most 4x
    assert network_size(360, 288, 1.0, 0) == (360, 288)  # off
    # An explicit scale is a request for speed: it shrinks from the (possibly enlarged) size.
    assert network_size(640, 512, 0.25, 512) == (160, 128)
    assert network_size(320, 256, 0.5, 512) == (320, 256)
    with pytest.raises(ValueError):
        network_size(10, 10, 1.5, 512)


def test_enlarged_image_is_cubic_and_its_disparity_comes_back_by_area():
    img = np.zeros((4, 4), np.uint8)
    img[:, 2:] = 200
    big = resize_image(img, (8, 8))
    assert big.shape == (8, 8) and 0 < big[0, 3] < 200  # interpolated, not replicated blocks
    d = np.tile(np.array([10, 10, 10, 20], np.float32), (8, 2))  # 8 x 8, a 4-column period
    small = resize_disparity(d, (2, 2))
    np.testing.assert_allclose(small, 12.5 * 2 / 8)  # the mean of each 4 x 4 block, times the width ratio


def test_disparity_enlargement_brings_the_99th_percentile_to_the_target():
    # 0.00 .. 99.99 px: the 99th percentile by linear interpolation between order statistics 9899 and 9900 (of
    # 0 .. 9999, position 0.99 * 9999 = 9899.01) is 98.9901 px.
    disparity = (np.arange(10000, dtype=np.float64) / 100.0).reshape(100, 100)
    disparity = np.random.default_rng(0).permutation(disparity.ravel()).reshape(100, 100)  # order does not matter
    q99 = 9899 / 100 + 0.01 * (9900 - 9899) / 100
    assert disparity_enlargement(disparity, 120.0, (640, 512)) == pytest.approx(120.0 / q99, rel=1e-12)
    assert disparity_enlargement(disparity, 300.0, (640, 512)) == 1.5  # at most MAX_DISPARITY_ENLARGEMENT
    assert disparity_enlargement(disparity, 300.0, (640, 512), max_factor=2.0) == 2.0
    assert disparity_enlargement(disparity, 50.0, (640, 512)) == 1.0  # already large enough: never smaller
    # The pixel budget: 2000 x 1000 may grow to 1920 x 1080 pixels, sqrt(2073600 / 2000000) = 1.01823.
    assert disparity_enlargement(disparity, 300.0, (2000, 1000)) == pytest.approx((2073600 / 2e6) ** 0.5)
    assert disparity_enlargement(disparity, 300.0, (4000, 2000)) == 1.0


def test_disparity_enlargement_ignores_non_finite_values_and_refuses_bad_targets():
    d = np.full((10, 10), np.nan, np.float32)
    assert disparity_enlargement(d, 70.0, (640, 512)) == 1.0  # nothing to go by
    d[:, :5] = 35.0  # the finite half alone counts: 70 / 35 = 2, capped at 1.5
    assert disparity_enlargement(d, 70.0, (640, 512)) == 1.5
    assert disparity_enlargement(d, 42.0, (640, 512)) == pytest.approx(1.2)
    assert disparity_enlargement(np.zeros((4, 4)), 70.0, (640, 512)) == 1.0  # no positive disparity: nothing to scale
    for target in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="target_px"):
            disparity_enlargement(d, target, (640, 512))
    with pytest.raises(ValueError, match="max_factor"):
        disparity_enlargement(d, 70.0, (640, 512), max_factor=0.5)


@settings(max_examples=80, deadline=None)
@given(values=st.lists(st.floats(-5, 300, allow_nan=False), min_size=1, max_size=60),
       target=st.floats(1, 400), w=st.integers(1, 3000), h=st.integers(1, 3000))
def test_disparity_enlargement_stays_in_bounds_and_never_overshoots(values, target, w, h):
    d = np.array(values, dtype=np.float32)
    factor = disparity_enlargement(d, target, (w, h))
    assert 1.0 <= factor <= 1.5
    assert w * h * factor * factor <= max(w * h, 1920 * 1080) * (1 + 1e-9)
    top = float(np.percentile(d, 99))
    if factor > 1.0:
        assert top > 0 and top * factor <= target * (1 + 1e-9)  # enlarged only as far as the target
    assert disparity_enlargement(d, target * 2, (w, h)) >= factor  # a higher target never enlarges less
