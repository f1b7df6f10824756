import inspect
import re
import threading

import cv2
import numpy as np
import pytest

from conftest import make_model
from rresm_infer import DepthEstimator, StereoResult
from rresm_infer.errors import CalibrationError, ImageError, InferenceError, ModelError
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
    assert set(r.timings) == {"rectify", "field_stop", "alignment", "rows", "preprocess", "inference", "depth"}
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
    # Flat views: the refinement up to the input finds no evidence and leaves the network's disparity as it is.
    flat = np.full((48, 64, 3), 128, np.uint8)
    r = DepthEstimator(constant_model, scale=0.5, focal_px=500.0, baseline_mm=4.0).predict(flat, flat)
    assert r.levels == ((64, 48),)
    assert r.disparity.shape == (48, 64)
    np.testing.assert_allclose(r.disparity, 20.0)  # 10 px at half width = 20 px at full width
    np.testing.assert_allclose(r.depth[r.valid], 100.0)


def test_calibrated_pipeline(constant_model, toy_calibration):
    est = DepthEstimator(constant_model, toy_calibration)
    left, right = image(6), image(7)
    r = est.predict(left, right)
    assert est.rectifier((64, 48)) is est.rectifier((64, 48))  # built once per size, then reused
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


@pytest.fixture
def warmups(monkeypatch):
    """The (height, width) of every session warm-up, in order."""
    from rresm_infer.session import StereoSession

    seen = []
    real = StereoSession.warmup
    monkeypatch.setattr(StereoSession, "warmup", lambda self, h, w: seen.append((h, w)) or real(self, h, w))
    return seen


def test_warmup_uses_the_calibration_size(constant_model, toy_calibration, warmups):
    est = DepthEstimator(constant_model, toy_calibration, warmup=True)
    assert warmups == [(48, 64)] and list(est._rectifiers) == [(64, 48)]  # network run and maps built
    est.warmup()  # on request, later
    assert warmups == [(48, 64)] * 2
    with pytest.raises(ImageError, match="warm-up size is 64x40 but the calibration toy is for 64x48"):
        est.warmup((40, 64))


def test_warmup_without_a_size_is_left_to_the_first_pair(constant_model, toy_calibration, warmups, caplog):
    """SCARED's yaml records no image size: warmup=True must not fail; it says so and the first pair warms up.
    Only an explicit warmup() call without a size, which cannot do what it is asked, is an error."""
    import dataclasses
    import logging

    no_size = dataclasses.replace(toy_calibration, image_size=None)
    with caplog.at_level(logging.INFO, logger="rresm_infer"):
        est = DepthEstimator(constant_model, no_size, warmup=True)
        DepthEstimator(constant_model, warmup=True)
    assert warmups == [] and not est._rectifiers
    said = [r.getMessage() for r in caplog.records]
    assert any("warm-up left to the first pair: toy records no image size" in m for m in said)
    assert any("warm-up left to the first pair: no calibration was given" in m for m in said)
    with pytest.raises(CalibrationError, match="calibration toy has no image size; pass .height, width."):
        est.warmup()
    est.warmup((48, 64))
    assert warmups == [(48, 64)] and (64, 48) in est._rectifiers


def test_warmup_size_is_the_padded_network_size(constant_model, warmups):
    DepthEstimator(constant_model, warmup_size=(30, 50))  # implies warmup=True
    DepthEstimator(constant_model, warmup_size=(48, 64), scale=0.5)
    assert warmups == [(32, 56), (24, 32)]
    for bad in [(0, 64), (48,), (48.0, 64), "48x64"]:
        with pytest.raises(ValueError, match="height, width"):
            DepthEstimator(constant_model, warmup_size=bad)


def test_gpu_options_reach_the_session(constant_model, monkeypatch, tmp_path):
    from rresm_infer import session as session_mod

    import onnxruntime as ort

    calls = []
    real = ort.InferenceSession

    class OnTensorRT:  # a CPU session that reports TensorRT, as a GPU machine would
        def __init__(self, path, sess_options=None, providers=None, provider_options=None, **kwargs):
            calls.append((providers, provider_options))
            self._real = real(path, sess_options=sess_options, providers=["CPUExecutionProvider"])

        def get_providers(self):
            return ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]

        def __getattr__(self, name):
            return getattr(self._real, name)

    monkeypatch.setattr(session_mod.ort, "get_available_providers",
                        lambda: ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"])
    monkeypatch.setattr(session_mod.ort, "InferenceSession", OnTensorRT)
    est = DepthEstimator(constant_model, providers="tensorrt", trt_fp16_enable=False,
                         trt_engine_cache_path=tmp_path / "engines")
    ((providers, options),) = calls
    assert providers[0] == "TensorrtExecutionProvider"
    assert options[0]["trt_fp16_enable"] == "False" and options[0]["trt_engine_cache_path"] == str(tmp_path / "engines")
    assert est.session.io_binding  # on by default on the GPU providers


def test_io_binding_estimator_matches_plain(red_model, toy_calibration):
    left, right = image(8), image(9)
    plain = DepthEstimator(red_model, toy_calibration).predict(left, right)
    est = DepthEstimator(red_model, toy_calibration, io_binding=True)
    assert est.session.io_binding
    bound = est.predict(left, right)
    np.testing.assert_array_equal(bound.disparity, plain.disparity)
    np.testing.assert_array_equal(bound.depth, plain.depth)


def test_warmup_and_argument_checks(constant_model, toy_calibration):
    DepthEstimator(constant_model, toy_calibration, warmup=True)
    with pytest.raises(ValueError):
        DepthEstimator(constant_model, focal_px=100.0)
    with pytest.raises(ValueError):
        DepthEstimator(constant_model, scale=0)


def textured_pair(seed, h, w, disparity=6, dy=0):
    """A smooth random texture and the same scene shifted: features to track, a real (toy) stereo pair."""
    noise = np.random.default_rng(seed).random((h // 4 + 1, w // 4 + 1, 3)).astype(np.float32)
    left = (cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)
    m = np.float32([[1, 0, -disparity], [0, 1, dy]])
    return left, cv2.warpAffine(left, m, (w, h), borderMode=cv2.BORDER_REFLECT)


def test_eight_threads_match_single_thread(red_model, toy_calibration):
    """One estimator, 8 threads started together, 240 calls over 24 different pairs of two sizes (so rectifiers
    are built under contention), each thread in its own order: every result equals a fresh single-threaded one."""
    import dataclasses
    import random

    K = np.array([[120.0, 0, 63.5], [0, 120.0, 47.5], [0, 0, 1]])  # big enough frames for the alignment check
    calib = dataclasses.replace(toy_calibration, K1=K, K2=K, image_size=None)  # two image sizes, one calibration
    sizes = [(96, 128), (104, 136)]
    pairs = [textured_pair(i, *sizes[i % 2], dy=(3 if i % 5 == 0 else 0)) for i in range(24)]
    reference = DepthEstimator(red_model, calib)
    serial = [reference.predict(l, r) for l, r in pairs]
    assert any(s.alignment.misaligned for s in serial) and any(s.alignment.misaligned is False for s in serial)

    shared = DepthEstimator(red_model, calib)  # cold: no rectifier cached yet
    start = threading.Barrier(8)
    results: list[list[tuple[int, StereoResult]]] = [[] for _ in range(8)]
    errors = []

    def work(tid):
        order = [i for _ in range(10) for i in range(len(pairs))][tid::8]
        random.Random(tid).shuffle(order)
        try:
            start.wait()
            for i in order:
                results[tid].append((i, shared.predict(*pairs[i])))
        except Exception as e:  # surfaced below; a thread's exception would otherwise vanish
            errors.append(e)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert sum(len(r) for r in results) == 240
    for i, got in (item for per_thread in results for item in per_thread):
        want = serial[i]
        np.testing.assert_array_equal(got.disparity, want.disparity)
        np.testing.assert_array_equal(got.depth, want.depth)
        np.testing.assert_array_equal(got.valid, want.valid)
        np.testing.assert_array_equal(got.rectified_left, want.rectified_left)
        np.testing.assert_array_equal(got.rectified_right, want.rectified_right)
        np.testing.assert_array_equal(got.Q, want.Q)
        assert got.alignment == want.alignment and got.warnings == want.warnings


def test_scared_pipeline_with_constant_disparity(shared_data, model_factory):
    """Real calibration, real frames: d = 42.886 px everywhere must give Z = f*B/d = 4288.6/42.886 = 100 mm."""
    root = shared_data / "scared_d1k1_raw_rectified"
    fb = 1035.033325 * 4.143459  # P1 f and baseline, README values
    est = DepthEstimator(model_factory(c=42.886), root / "endoscope_calibration_RECONSTRUCTED.yaml", preset="full")
    r = est.predict(root / "raw" / "Left_Image.png", root / "raw" / "Right_Image.png")
    assert r.disparity.shape == (1024, 1280)
    np.testing.assert_allclose(r.disparity, 42.886, rtol=1e-6)
    np.testing.assert_allclose(r.depth[r.valid], fb / 42.886, rtol=1e-5)
    assert 0.9 < r.valid.mean() < 0.97  # the alpha=-1 border and the first 43 columns are invalid
    assert r.warnings == ()


def test_depth_original_reproduces_scared_ground_truth(shared_data):
    """SCARED GT depth (original left grid) -> points -> rectified depth by forward projection, computed here
    independently; depth_original() must map it back onto the GT."""
    from rresm_infer.calibration import StereoCalibration
    from rresm_infer.formats import read_uint16_png

    root = shared_data / "scared_d5k1_toolkit_depth"
    calib = StereoCalibration.from_file(root / "endoscope_calibration_RECONSTRUCTED.yaml")
    gt = read_uint16_png(root / "left_depthmap_51.png").astype(np.float64)
    rect = StereoRectifier(calib, (1280, 1024))
    v, u = np.nonzero(np.isfinite(gt))
    norm = cv2.undistortPoints(np.stack([u, v], 1).astype(np.float64).reshape(-1, 1, 2), calib.K1, calib.D1)
    z = gt[v, u]
    xyz = np.column_stack([norm[:, 0, 0] * z, norm[:, 0, 1] * z, z]) @ rect.R1.T
    f, cx, cy = rect.P1[0, 0], rect.P1[0, 2], rect.P1[1, 2]
    xr = np.rint(f * xyz[:, 0] / xyz[:, 2] + cx).astype(int)
    yr = np.rint(f * xyz[:, 1] / xyz[:, 2] + cy).astype(int)
    inside = (xr >= 0) & (xr < 1280) & (yr >= 0) & (yr < 1024)
    rect_depth = np.full((1024, 1280), np.inf)
    np.minimum.at(rect_depth, (yr[inside], xr[inside]), xyz[inside, 2])  # z-buffer: nearest surface wins
    rect_depth[np.isinf(rect_depth)] = np.nan
    back = rect.depth_to_original(rect_depth.astype(np.float32))
    both = np.isfinite(back) & np.isfinite(gt)
    assert both.mean() > 0.4  # GT covers 55 % of the image
    err = np.abs(back[both] - gt[both])
    # Exact up to float32 and nearest-pixel rounding; skipping the R1 rotation of Z would give ~0.15 mm.
    assert np.median(err) < 0.005 and np.percentile(err, 90) < 0.01


def test_small_images_are_enlarged_to_the_models_min_network_side(tmp_path):
    """A 64 x 48 pair with a model asking for 96 px: the network runs at 128 x 96 and its 10 px come back as 5."""
    model = make_model(tmp_path / "m.onnx", c=10.0, metadata={"min_network_side": "96"})
    r = DepthEstimator(model, focal_px=500.0, baseline_mm=4.0).predict(image(0), image(1))
    assert r.network_size == (128, 96) and r.disparity.shape == (48, 64)
    np.testing.assert_allclose(r.disparity, 5.0)
    off = DepthEstimator(model, focal_px=500.0, baseline_mm=4.0, min_network_side=0).predict(image(0), image(1))
    assert off.network_size == (64, 48)
    np.testing.assert_allclose(off.disparity, 10.0)


def test_small_disparities_run_again_enlarged_to_the_target(constant_model, caplog, tmp_path):
    """The constant model answers 10 px at any size. A target of 13 px runs the 64 x 48 pair again at 1.3x
    (83 x 62, padded to the graph's multiple and cropped back), whose 10 px come back as 10 * 64 / 83."""
    est = DepthEstimator(constant_model, focal_px=500.0, baseline_mm=4.0, target_disparity=13)
    with caplog.at_level("INFO", logger="rresm_infer"):
        r = est.predict(image(0), image(1))
    assert r.network_size == (83, 62) and r.disparity.shape == (48, 64)
    np.testing.assert_allclose(r.disparity, 10.0 * 64 / 83, rtol=1e-6)
    np.testing.assert_allclose(r.depth[:, 20:], 500.0 * 4.0 / (10.0 * 64 / 83), rtol=1e-5)
    assert "ran again at 83x62 (1.30x)" in caplog.text
    # At most 1.5x, and no second pass where the disparities already reach the target.
    assert DepthEstimator(constant_model, target_disparity=100.0).predict(image(0), image(1)).network_size == (96, 72)
    # Nor past 4x the input: a 16 x 12 pair enlarged to 64 x 48 for a model asking for 48 px has no room left.
    small = make_model(tmp_path / "small.onnx", c=10.0, metadata={"min_network_side": "48"})
    tiny = DepthEstimator(small, target_disparity=100.0).predict(image(0, 12, 16), image(1, 12, 16))
    assert tiny.network_size == (64, 48)
    np.testing.assert_allclose(tiny.disparity, 10.0 / 4)
    plain = DepthEstimator(constant_model, target_disparity=8.0).predict(image(0), image(1))
    assert plain.network_size == (64, 48)
    np.testing.assert_array_equal(plain.disparity, 10.0)
    for bad in (0, -3.0, True, "70", float("nan")):
        with pytest.raises(ValueError, match="target_disparity"):
            DepthEstimator(constant_model, target_disparity=bad)


def test_models_without_the_key_are_not_enlarged_and_bad_values_are_refused(constant_model, tmp_path):
    assert DepthEstimator(constant_model).min_network_side == 0
    with pytest.raises(ValueError):
        DepthEstimator(constant_model, min_network_side=-1)
    with pytest.raises(ModelError, match="min_network_side"):
        DepthEstimator(make_model(tmp_path / "bad.onnx", c=1.0, metadata={"min_network_side": "big"}))


def test_every_argument_has_a_line_in_the_args_block():
    block = DepthEstimator.__doc__.split("Args:")[1].split("\n\n")[0]
    documented = set(re.findall(r"^ {8}(\w+(?:, \w+)*):", block, flags=re.M))
    names = {n for line in documented for n in line.split(", ")}
    arguments = set(inspect.signature(DepthEstimator.__init__).parameters) - {"self"}
    assert arguments - names == set() and names - arguments == set()
