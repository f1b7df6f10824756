"""The OpenVINO path: same disparities in f32, bf16 within 0.1 px (the contract and bad-file cases run on both
sessions in test_session.py)."""
import sys
from pathlib import Path

import numpy as np
import pytest

from rresm_infer.errors import ProviderError
from rresm_infer.session import open_session

ov = pytest.importorskip("openvino", reason="OpenVINO is not installed (the dev extra installs it)")

from rresm_infer.openvino_session import OpenVINOSession  # noqa: E402
from test_session import check_concurrent_runs_match_serial  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sample"
HAS_BF16 = "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")


def batch(seed, h=16, w=24):
    return np.random.default_rng(seed).random((1, 3, h, w), dtype=np.float32)


def test_runs_the_known_function(model_factory):
    s = OpenVINOSession(model_factory(a=3.0, b=-2.0, c=0.5))
    left, right = batch(0), batch(1)
    out = s.run(left, right)
    assert out.shape == (1, 1, 16, 24) and out.dtype == np.float32
    np.testing.assert_allclose(out[0, 0], 3.0 * left[0, 0] - 2.0 * right[0, 0] + 0.5, rtol=1e-5, atol=1e-6)
    assert s.pad_multiple == 8 and s.max_disparity == 192
    assert s.model_name == "toy" and s.metadata["training_data"] == "none"
    assert s.providers[0].startswith("OpenVINO-") and s.providers[0].endswith("-CPU-f32")


def test_open_session_dispatches_on_the_provider(model_factory):
    path = model_factory(c=1.0)
    assert isinstance(open_session(path, "openvino"), OpenVINOSession)
    assert type(open_session(path, "cpu")).__name__ == "StereoSession"
    with pytest.raises(ProviderError, match="io_binding"):
        open_session(path, "openvino", io_binding=True)
    assert isinstance(open_session(path, "openvino", io_binding=False, trt_fp16_enable=True), OpenVINOSession)
    with pytest.raises(ProviderError, match="trt_engine_cache_path"):
        open_session(path, "openvino", trt_engine_cache_path="/tmp/x")
    with pytest.raises(ProviderError, match="unknown OpenVINO precision"):
        OpenVINOSession(path, precision="fp8")


def test_missing_openvino_is_one_line_with_the_fix(model_factory, monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino now raises ImportError
    with pytest.raises(ProviderError) as e:
        open_session(model_factory(c=1.0), "openvino")
    assert "pip install 'rresm-infer[openvino]'" in str(e.value) and "\n" not in str(e.value)


def test_concurrent_runs_match_serial_and_reuse_requests(model_factory):
    s = OpenVINOSession(model_factory(a=2.0, b=1.0))
    check_concurrent_runs_match_serial(s)  # 16 threads released together
    ((compiled, requests),) = s._compiled.values()  # one shape, one compile
    assert 1 <= requests.qsize() <= 16  # requests are pooled, at most one per concurrent caller


def test_compiled_shapes_are_bounded_least_recently_used_first(model_factory, monkeypatch):
    from rresm_infer import openvino_session

    monkeypatch.setattr(openvino_session, "MAX_COMPILED_SHAPES", 2)
    s = OpenVINOSession(model_factory(a=1.0))
    for h in (8, 16, 8, 24):  # 8 is used again before 24 arrives, so 16 is the one dropped
        left = batch(h, h, 16)
        np.testing.assert_allclose(s.run(left, batch(1, h, 16))[0, 0], left[0, 0], rtol=1e-6)
    assert [shape[2] for shape in s._compiled] == [8, 24]


def test_shipped_model_matches_onnxruntime_on_the_sample():
    """f32 through OpenVINO gives onnxruntime's disparities (measured on the float16-stored graph: mean 7e-6 px,
    99th percentile 3e-5 px; 2 of 290 k pixels by up to 0.47 px, where the refinement's soft-argmin is steep over a
    nearly flat cost); bf16 is a different precision, still within 0.1 px."""
    from rresm_infer import DepthEstimator

    calib = SAMPLE / "endoscope_calibration.yaml"
    pair = (SAMPLE / "left.png", SAMPLE / "right.png")
    ref = DepthEstimator(calibration=calib, providers="cpu").predict(*pair)
    estimator = DepthEstimator(calibration=calib, providers="openvino")
    assert estimator.model_path.name == "rresm_default.onnx"  # model=None: the one shipped graph, for every runtime
    f32 = estimator.predict(*pair)
    diff = np.abs(f32.disparity - ref.disparity)[ref.valid]
    assert diff.mean() < 1e-3 and np.percentile(diff, 99) < 1e-3 and np.mean(diff > 0.05) < 1e-4
    assert np.array_equal(f32.valid, ref.valid) or np.mean(f32.valid != ref.valid) < 1e-4
    if HAS_BF16:
        bf16 = DepthEstimator(calibration=calib, providers="openvino-bf16").predict(*pair)
        change = np.abs(bf16.disparity - ref.disparity)[ref.valid].mean()
        assert 1e-3 < change < 0.1, change  # really bf16, and still close


def test_real_pairs_change_by_runtime(shared_data):
    """The README's precision figures: OpenVINO f32 equals onnxruntime on the real pairs; bf16 moves them by
    0.033 px on Middlebury and 0.056 px on SCARED d1k1 (the 14,325-step weights; 0.065 / 0.133 on the 5500-step
    ones before the regression tail was carried centred on its mean), within issue 5's 0.1 px."""
    from rresm_infer.session import default_model_path
    from rresm_infer.tools.quantize import disparity_change

    model = default_model_path()
    f32 = disparity_change(model, model, shared_data, providers="openvino")
    # The photometric refinement's soft-argmin is steep where a cost is nearly flat: a few pixels of 1.2 M differ
    # by up to 0.18 px (SCARED d1k1) while the mean stays at 1e-4 px.
    assert f32 and all(r["mean_px"] < 1e-3 and r["p99_px"] < 2e-3 and r["max_px"] < 0.5 for r in f32), f32
    if HAS_BF16:
        bf16 = disparity_change(model, model, shared_data, providers="openvino-bf16")
        assert all(0.01 < r["mean_px"] <= 0.1 for r in bf16), bf16


def test_default_model_on_openvino_is_the_shipped_graph_with_float16_storage():
    """OpenVINO reads the shipped graph's float16 initializers through their Casts and computes in float32: its
    disparity is onnxruntime's (the pair-level parity test above), and the graph is the file the card checks."""
    from rresm_infer.session import DEFAULT_MODEL_FILE, default_model_path

    path = default_model_path()  # verify_against_card runs inside: sha256 and size of this file
    assert path.name == DEFAULT_MODEL_FILE
    s = OpenVINOSession(path)
    assert s.metadata["initializer_storage"].startswith("float16")
    assert "conv_transpose_subpixel" in s.metadata["graph_rewrites"]