"""The GPU paths on a real GPU: CUDA with IO binding, TensorRT fp16 with an engine cache, against the CPU.

Skipped where this onnxruntime has no CUDA provider (the CPU-only CI); the plan they run is tested everywhere in
test_session.py. Run them on a GPU machine with `python -m pytest -q tests/test_gpu_paths.py`.
"""
import numpy as np
import onnxruntime as ort
import pytest

from rresm_infer import DepthEstimator
from rresm_infer.errors import ProviderError
from rresm_infer.session import StereoSession

pytestmark = pytest.mark.skipif(
    "CUDAExecutionProvider" not in ort.get_available_providers(), reason="this onnxruntime has no CUDA provider"
)


def pair(h=64, w=80):
    rng = np.random.default_rng(0)
    return rng.random((1, 3, h, w), dtype=np.float32), rng.random((1, 3, h, w), dtype=np.float32)


def cuda_session(path, **kwargs):
    try:
        return StereoSession(path, providers="cuda", **kwargs)
    except ProviderError as e:  # onnxruntime-gpu on a machine without a usable GPU
        pytest.skip(str(e))


def test_cuda_io_binding_matches_cpu(model_factory):
    path = model_factory(a=3.0, b=-2.0, c=0.5)
    s = cuda_session(path)
    assert s.providers[0] == "CUDAExecutionProvider" and s.io_binding and s._output_device[0] == "cuda"
    left, right = pair()
    s.warmup(64, 80)
    np.testing.assert_allclose(s.run(left, right), StereoSession(path, providers="cpu").run(left, right), atol=1e-5)


def test_cuda_estimator_warms_up_at_its_size(red_model):
    try:
        est = DepthEstimator(red_model, providers="cuda", warmup_size=(48, 64))
    except ProviderError as e:
        pytest.skip(str(e))
    image = np.random.default_rng(1).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    cpu = DepthEstimator(red_model, providers="cpu").predict(image, image)
    np.testing.assert_allclose(est.predict(image, image).disparity, cpu.disparity, atol=1e-4)


def test_tensorrt_fp16_with_engine_cache(model_factory, tmp_path):
    if "TensorrtExecutionProvider" not in ort.get_available_providers():
        pytest.skip("this onnxruntime has no TensorRT provider")
    path = model_factory(a=3.0, b=-2.0, c=0.5)
    cache = tmp_path / "trt"
    try:
        s = StereoSession(path, providers="tensorrt", trt_engine_cache_path=cache)
    except ProviderError as e:  # onnxruntime-gpu lists TensorRT even where its libraries are missing
        pytest.skip(str(e))
    left, right = pair()
    out = s.run(left, right)
    np.testing.assert_allclose(out, StereoSession(path, providers="cpu").run(left, right), atol=2e-2)  # fp16
    assert any(cache.iterdir()), "TensorRT wrote no engine into the cache folder"
