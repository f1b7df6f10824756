import cv2
import numpy as np
import pytest

from rresm_infer.depth import (
    depth_from_disparity, depth_statistics, points_from_disparity, q_matrix, valid_disparity,
)

F, B = 1035.033, 4.1435  # SCARED dataset 1 rectified focal (px) and baseline (mm)


def test_depth_is_fb_over_d_with_invalid_as_nan():
    d = np.full((2, 200), np.nan, dtype=np.float32)
    d[0, 100:104] = [10.0, 42.9, 0.0, -3.0]
    d[1, 196:200] = [np.inf, 191.9, 192.0, 1.0]
    d[1, 5] = 6.0  # x - d < 0: the match would lie left of the right image
    d[1, 6] = 6.0  # x - d = 0: the first column of the right image, still inside
    valid = valid_disparity(d, max_disparity=192)
    expected = np.zeros_like(valid)
    expected[0, 100] = expected[0, 101] = expected[1, 197] = expected[1, 199] = expected[1, 6] = True
    np.testing.assert_array_equal(valid, expected)
    z = depth_from_disparity(d, F, B, valid)
    assert z.dtype == np.float32
    assert z[0, 100] == pytest.approx(F * B / 10.0, rel=1e-7)
    assert z[0, 101] == pytest.approx(F * B / np.float64(np.float32(42.9)), rel=1e-7)
    assert np.isnan(z[~valid]).all()


def test_reference_loop_matches():
    rng = np.random.default_rng(3)
    d = rng.uniform(-5, 250, size=(20, 300)).astype(np.float32)
    d[rng.random(d.shape) < 0.05] = np.nan
    window = rng.random(d.shape) > 0.1
    valid = valid_disparity(d, max_disparity=192, window=window)
    z = depth_from_disparity(d, F, B, valid)
    for y in range(d.shape[0]):
        for x in range(d.shape[1]):
            v = float(d[y, x])
            ok = np.isfinite(v) and 0 < v < 192 and x - v >= 0 and window[y, x]
            assert valid[y, x] == ok
            if ok:
                assert abs(z[y, x] - F * B / v) <= 1e-6 * F * B / v
            else:
                assert np.isnan(z[y, x])


def test_points_match_float64_q_reprojection():
    rng = np.random.default_rng(4)
    h, w = 30, 40
    d = rng.uniform(1, 30, size=(h, w)).astype(np.float32)
    Q = q_matrix(F, B, cx=19.5, cy=14.5)
    valid = valid_disparity(d, 192)
    pts = points_from_disparity(d, Q, valid)
    ys, xs = np.nonzero(valid)
    hom = np.stack([xs, ys, d[ys, xs].astype(np.float64), np.ones_like(xs, dtype=np.float64)], axis=1) @ Q.T
    ref = hom[:, :3] / hom[:, 3:]
    np.testing.assert_allclose(pts, ref, rtol=1e-5)
    # Z from the points is the same depth as f*B/d.
    np.testing.assert_allclose(pts[:, 2], depth_from_disparity(d, F, B, valid)[valid], rtol=1e-5)


def test_q_matrix_equals_stereo_rectify():
    K = np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]])
    *_, P1, P2, Q, _, _ = cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), (640, 480), np.eye(3),
                                            np.array([[-4.0], [0.0], [0.0]]), flags=cv2.CALIB_ZERO_DISPARITY, alpha=-1)
    ours = q_matrix(P1[0, 0], -P2[0, 3] / P2[0, 0], P1[0, 2], P1[1, 2])
    np.testing.assert_allclose(ours, Q, atol=1e-9)


def test_depth_statistics():
    z = np.array([[np.nan, 10.0], [20.0, 40.0]], dtype=np.float32)
    assert depth_statistics(z) == {"min": 10.0, "median": 20.0, "max": 40.0, "valid_fraction": 0.75}
    assert depth_statistics(np.full((2, 2), np.nan))["median"] is None
    assert depth_statistics(None)["valid_fraction"] == 0.0


def test_image_evidence_is_each_pixels_channel_rule():
    """Against a loop over pixels: evidence = some channel below SATURATED_LEVEL and some above DARK_LEVEL."""
    from rresm_infer.depth import DARK_LEVEL, SATURATED_LEVEL, image_evidence

    rng = np.random.default_rng(5)
    img = rng.choice(np.array([0, 5, 8, 9, 128, 249, 250, 255], np.uint8), (12, 10, 3))
    want = np.array([[min(p) < SATURATED_LEVEL and max(p) > DARK_LEVEL for p in row] for row in img.tolist()])
    np.testing.assert_array_equal(image_evidence(img), want)
    grey = img[..., 0]
    np.testing.assert_array_equal(image_evidence(grey), (grey < SATURATED_LEVEL) & (grey > DARK_LEVEL))
