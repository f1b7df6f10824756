import threading

import cv2
import numpy as np
import pytest

from rresm_infer.calibration import StereoCalibration
from rresm_infer.errors import CalibrationError, ImageError
from rresm_infer.rectification import StereoRectifier

D1K1 = "scared_d1k1_raw_rectified"


@pytest.fixture
def scared(shared_data):
    root = shared_data / D1K1
    calib = StereoCalibration.from_file(root / "endoscope_calibration_RECONSTRUCTED.yaml")
    return root, StereoRectifier(calib, (1280, 1024), alpha=-1.0)


def test_reproduces_sttr_rectified_pair(scared):
    root, rect = scared
    left = cv2.imread(str(root / "raw" / "Left_Image.png"), cv2.IMREAD_COLOR)
    right = cv2.imread(str(root / "raw" / "Right_Image.png"), cv2.IMREAD_COLOR)
    rl, rr = rect.rectify(left, right)
    # README: STTR's images are this rectification cropped to columns 100..1179.
    ref_l = cv2.imread(str(root / "rectified_sttr" / "img_left_dataset_1_keyframe_1.png"), cv2.IMREAD_COLOR)
    ref_r = cv2.imread(str(root / "rectified_sttr" / "img_right_dataset_1_keyframe_1.png"), cv2.IMREAD_COLOR)
    assert ref_l.shape == (1024, 1080, 3)
    assert np.abs(rl[:, 100:1180].astype(int) - ref_l).mean() < 1.0
    assert np.abs(rr[:, 100:1180].astype(int) - ref_r).mean() < 1.0
    # A one-column shift must break the match: the test can tell a right answer from a near one.
    assert np.abs(rl[:, 101:1181].astype(int) - ref_l).mean() > 1.0


def test_projection_values_match_readme(scared):
    _, rect = scared
    assert rect.focal_px == pytest.approx(1035.033, abs=1e-3)
    assert rect.P1[0, 2] == pytest.approx(642.187, abs=1e-3)
    assert rect.P1[1, 2] == pytest.approx(520.725, abs=1e-3)
    assert rect.P2[0, 3] == pytest.approx(-4288.618, abs=1e-2)
    assert rect.baseline_mm == pytest.approx(4.1435, abs=1e-4)


def test_inverse_maps_round_trip(scared):
    """Original pixel -> rectified location -> forward map must give the original pixel back."""
    _, rect = scared
    inv_x, inv_y = rect.inverse_maps()
    fwd_x, fwd_y, _, _ = rect._rectify_maps()
    rng = np.random.default_rng(0)
    us, vs = rng.integers(50, 1230, 200), rng.integers(50, 970, 200)
    xr, yr = inv_x[vs, us], inv_y[vs, us]
    # Sample the forward map at the (fractional) rectified location by bilinear interpolation.
    back_x = cv2.remap(fwd_x, xr[None], yr[None], cv2.INTER_LINEAR)[0]
    back_y = cv2.remap(fwd_y, xr[None], yr[None], cv2.INTER_LINEAR)[0]
    assert np.abs(back_x - us).max() < 0.01
    assert np.abs(back_y - vs).max() < 0.01


def test_to_original_is_the_inverse_of_rectify(toy_calibration):
    rect = StereoRectifier(toy_calibration, (64, 48))
    # A smooth float image: rectify it, map it back, and compare inside the image (borders lose pixels).
    y, x = np.mgrid[0:48, 0:64].astype(np.float32)
    image = np.sin(x / 7.0) + np.cos(y / 5.0)
    m1x, m1y, _, _ = rect._rectify_maps()
    rectified = cv2.remap(image, m1x, m1y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    back = rect.to_original(rectified, cv2.INTER_LINEAR)
    inner = back[8:-8, 8:-8]
    assert np.isfinite(inner).all()
    assert np.abs(inner - image[8:-8, 8:-8]).max() < 0.02


def test_depth_to_original_rotates_z(toy_calibration):
    """A fronto-parallel plane in the rectified frame: Z in the original frame follows R1, computed by hand."""
    rect = StereoRectifier(toy_calibration, (64, 48))
    depth = np.full((48, 64), 50.0, dtype=np.float32)
    out = rect.depth_to_original(depth)
    inv_x, inv_y = rect.inverse_maps()
    v, u = 24, 32
    xr, yr = round(float(inv_x[v, u])), round(float(inv_y[v, u]))
    f, cx, cy = rect.P1[0, 0], rect.P1[0, 2], rect.P1[1, 2]
    ray = np.array([(xr - cx) / f, (yr - cy) / f, 1.0])
    expected = 50.0 * (rect.R1.T @ ray)[2]
    assert out[v, u] == pytest.approx(expected, rel=1e-6)


def test_size_mismatch_with_calibration(toy_calibration):
    with pytest.raises(ImageError, match="calibration was made for 64x48"):
        StereoRectifier(toy_calibration, (128, 96))
    rect = StereoRectifier(toy_calibration, (64, 48))
    with pytest.raises(ImageError, match="built for 64x48"):
        rect.rectify(np.zeros((48, 65, 3), np.uint8), np.zeros((48, 65, 3), np.uint8))


@pytest.mark.parametrize("size", [(32, 24), (128, 96), (64, 24)])
def test_size_mismatch_without_recorded_size_is_caught_by_the_principal_point(toy_calibration, size):
    """The SCARED yaml records no image size; a half- or double-size video must still not be rectified with it."""
    import dataclasses

    unsized = dataclasses.replace(toy_calibration, image_size=None)
    StereoRectifier(unsized, (64, 48))
    with pytest.raises(ImageError, match="principal point .* another image size") as e:
        StereoRectifier(unsized, size)
    assert str(e.value).startswith("toy: ")


def test_swapped_cameras_are_refused(toy_calibration):
    import dataclasses

    swapped = dataclasses.replace(toy_calibration, T=-toy_calibration.T)
    with pytest.raises(CalibrationError, match="swapped"):
        StereoRectifier(swapped, (64, 48))


def test_maps_built_once_under_concurrency(toy_calibration, monkeypatch):
    rect = StereoRectifier(toy_calibration, (64, 48))
    calls = []
    real = cv2.initUndistortRectifyMap
    monkeypatch.setattr(cv2, "initUndistortRectifyMap", lambda *a: calls.append(1) or real(*a))
    img = np.random.default_rng(1).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    outs = [None] * 8

    def work(i):
        outs[i] = rect.rectify(img, img)[0]

    threads = [threading.Thread(target=work, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 2  # one left and one right map, not one per thread
    assert all(np.array_equal(o, outs[0]) for o in outs)
