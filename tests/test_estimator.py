import threading

import cv2
import numpy as np
import pytest

from rresm_infer import DepthEstimator, StereoResult
from rresm_infer.errors import ImageError, InferenceError, ModelError
from rresm_infer.rectification import StereoRectifier


def image(seed, h=48, w=64):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_rectified_input_depth_is_fb_over_d(constant_model):
    est = DepthEstimator(constant_model, focal_px=500.0, baseline_mm=4.0)
    r = est.predict(image(0, 30, 50), image(1, 30, 50))  # 30x50: padded to 32x56 and cropped back
    assert isinstance(r, StereoResult)
    assert r.disparity.shape == (30, 50)
    np.testing.assert_array_equal(r.disparity, 10.0)
    # x - d < 0 in the first 10 columns; everything else is 500*4/10 = 200 mm exactly.
    np.testing.assert_array_equal(r.valid[:, :10], False)
    np.testing.assert_array_equal(r.depth[:, 10:], np.float32(200.0))
    assert np.isnan(r.depth[:, :10]).all()
    assert set(r.timings) == {"rectify", "preprocess", "inference", "depth"}
    assert r.providers == ("CPUExecutionProvider",)
    np.testing.assert_array_equal(r.depth_original(), r.depth, strict=False)


def test_padding_and_colour_order_are_exact(red_model):
    """disparity = 100 * red / 255, pixel for pixel: checks RGB feeding, [0, 1] scaling and crop alignment."""
    left = image(2, 37, 53)
    r = DepthEstimator(red_model).predict(left, image(3, 37, 53))
    np.testing.assert_allclose(r.disparity, 100.0 * left[..., 2] / 255.0, rtol=1e-6)
    assert r.depth is None and any("depth not computed" in w for w in r.warnings)
    rgb = DepthEstimator(red_model, color_order="RGB").predict(left, left)
    np.testing.assert_allclose(rgb.disparity, 100.0 * left[..., 0] / 255.0, rtol=1e-6)


def test_paths_and_arrays_agree(red_model, tmp_path):
    left, right = image(4), image(5)
    cv2.imwrite(str(tmp_path / "l.png"), left)
    cv2.imwrite(str(tmp_path / "r.png"), right)
    est = DepthEstimator(red_model)
    np.testing.assert_array_equal(est.predict(tmp_path / "l.png", str(tmp_path / "r.png")).disparity,
                                  est.predict(left, right).disparity)


def test_scale_rescales_disparity(constant_model):
    r = DepthEstimator(constant_model, scale=0.5, focal_px=500.0, baseline_mm=4.0).predict(image(0), image(1))
    assert r.disparity.shape == (48, 64)
    np.testing.assert_allclose(r.disparity, 20.0)  # 10 px at half width = 20 px at full width
    np.testing.assert_allclose(r.depth[r.valid], 100.0)


def test_calibrated_pipeline(constant_model, toy_calibration):
    est = DepthEstimator(constant_model, toy_calibration)
    left, right = image(6), image(7)
    r = est.predict(left, right)
    rect = StereoRectifier(toy_calibration, (64, 48))
    ref_l, ref_r = rect.rectify(left, right)
    np.testing.assert_array_equal(r.rectified_left, ref_l)
    np.testing.assert_array_equal(r.rectified_right, ref_r)
    fb = rect.P1[0, 0] * (-rect.P2[0, 3] / rect.P2[0, 0])
    assert r.focal_px * r.baseline_mm == pytest.approx(fb)
    np.testing.assert_allclose(r.depth[r.valid], fb / 10.0, rtol=1e-6)
    # Outside the rectified image's source window (and x < d) depth is NaN.
    window = rect.valid_left() & (np.arange(64) >= 10)
    np.testing.assert_array_equal(r.valid, window)
    pts = r.points()
    assert pts.shape == (int(window.sum()), 3)
    np.testing.assert_allclose(pts[:, 2], fb / 10.0, rtol=1e-5)
    assert r.point_colors().shape == pts.shape
    orig = r.depth_original()
    assert orig.shape == (48, 64) and np.isfinite(orig).mean() > 0.5
    with pytest.raises(ValueError):
        r.depth[0, 0] = 1.0  # results are frozen


def test_size_checks(constant_model, toy_calibration):
    est = DepthEstimator(constant_model, toy_calibration)
    with pytest.raises(ImageError, match="left is 64x48 but right is 64x40"):
        est.predict(image(0), image(1, 40, 64))
    with pytest.raises(ImageError, match="calibration toy is for 64x48"):
        est.predict(image(0, 40, 64), image(1, 40, 64))


def test_non_finite_output_is_an_inference_error(model_factory):
    est = DepthEstimator(model_factory(nan=True))
    with pytest.raises(InferenceError, match="non-finite"):
        est.predict(image(0), image(1))


def test_max_disparity_invalidates(model_factory):
    est = DepthEstimator(model_factory(c=50.0, metadata={"max_disparity": "50"}), focal_px=100.0, baseline_mm=4.0)
    r = est.predict(image(0), image(1))
    assert not r.valid.any() and np.isnan(r.depth).all()
    assert any("max_disparity" in w for w in r.warnings)


def test_no_default_model(monkeypatch, tmp_path):
    from rresm_infer import session

    monkeypatch.setattr(session, "models_folder", lambda: tmp_path)
    with pytest.raises(ModelError, match="no default model is installed"):
        DepthEstimator()


def test_warmup_and_argument_checks(constant_model, toy_calibration):
    DepthEstimator(constant_model, toy_calibration, warmup=True)
    with pytest.raises(ValueError):
        DepthEstimator(constant_model, focal_px=100.0)
    with pytest.raises(ValueError):
        DepthEstimator(constant_model, scale=0)


def test_eight_threads_match_single_thread(red_model, toy_calibration):
    est = DepthEstimator(red_model, toy_calibration)
    pairs = [(image(10 + i), image(50 + i)) for i in range(16)]
    serial = [est.predict(l, r) for l, r in pairs]
    results = [None] * len(pairs)
    errors = []

    def work(tid):
        try:
            for i in range(tid, len(pairs), 8):
                results[i] = est.predict(*pairs[i])
        except Exception as e:  # surfaced below; a thread's exception would otherwise vanish
            errors.append(e)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for a, b in zip(serial, results):
        np.testing.assert_array_equal(a.disparity, b.disparity)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.rectified_left, b.rectified_left)
