import hashlib
import json
import threading

import numpy as np
import onnx
import pytest
from onnx import TensorProto

from rresm_infer import session as session_mod
from rresm_infer.errors import InferenceError, ModelError, ProviderError
from rresm_infer.session import StereoSession, resolve_providers, verify_against_card


def batch(seed, h=16, w=24):
    return np.random.default_rng(seed).random((1, 3, h, w), dtype=np.float32)


def test_runs_the_known_function(model_factory):
    s = StereoSession(model_factory(a=3.0, b=-2.0, c=0.5), providers="cpu")
    left, right = batch(0), batch(1)
    out = s.run(left, right)
    assert out.shape == (1, 1, 16, 24) and out.dtype == np.float32
    np.testing.assert_allclose(out[0, 0], 3.0 * left[0, 0] - 2.0 * right[0, 0] + 0.5, rtol=1e-6)
    assert s.providers == ("CPUExecutionProvider",)
    assert s.pad_multiple == 8 and s.max_disparity == 192
    assert s.model_name == "toy" and s.metadata["training_data"] == "none"


def test_auto_logs_the_providers(model_factory, caplog):
    caplog.set_level("INFO", logger="rresm_infer.session")
    s = StereoSession(model_factory(c=1.0), providers="auto")
    assert "CPUExecutionProvider" in s.providers
    assert any("CPUExecutionProvider" in r.getMessage() for r in caplog.records)


def _sessions() -> list:
    """StereoSession, and OpenVINOSession where OpenVINO is installed: both must refuse the same graphs alike."""
    try:
        import openvino  # noqa: F401
    except ImportError:
        return [StereoSession]
    from rresm_infer.openvino_session import OpenVINOSession

    return [StereoSession, OpenVINOSession]


@pytest.mark.parametrize("session_class", _sessions())
def test_bad_inputs_are_refused_before_the_runtime(model_factory, session_class):
    s = session_class(model_factory(c=1.0))
    with pytest.raises(InferenceError, match="multiples of 8"):
        s.run(batch(0, 15, 24), batch(1, 15, 24))
    with pytest.raises(InferenceError, match="float32"):
        s.run(batch(0).astype(np.float64), batch(1))
    with pytest.raises(InferenceError, match="differ"):
        s.run(batch(0), batch(1, 24, 24))


def test_warmup_runs(model_factory):
    StereoSession(model_factory(c=1.0)).warmup(32, 40)


# Graphs that break the contract, and what the one-line ModelError must say, for either runtime's session.
CONTRACT_CASES = [
    (dict(input_names=("l", "r")), "expected ['left', 'right']"),
    (dict(output_name="disp"), "expected 'disparity'"),
    (dict(output_rank=3), "rank 4"),
    (dict(input_type=TensorProto.DOUBLE), "float32"),
    (dict(metadata={"pad_multiple": None}), "pad_multiple is missing"),
    (dict(metadata={"max_disparity": "lots"}), "max_disparity must be an integer"),
    (dict(metadata={"pad_multiple": "0"}), "must be positive"),
    (dict(metadata={"input_color_order": "BGR"}), "input_color_order"),
]


@pytest.mark.parametrize("session_class", _sessions())
@pytest.mark.parametrize("kwargs, fragment", CONTRACT_CASES)
def test_contract_violations(model_factory, kwargs, fragment, session_class):
    path = model_factory(**kwargs)
    with pytest.raises(ModelError) as e:
        session_class(path)
    assert fragment in str(e.value)
    assert str(e.value).startswith(f"{path}: ") and "\n" not in str(e.value)


@pytest.mark.parametrize("session_class", _sessions())
def test_bad_files(tmp_path, model_factory, session_class):
    good = model_factory(c=1.0).read_bytes()
    for name, data in {"missing.onnx": None, "empty.onnx": b"", "truncated.onnx": good[: len(good) // 2],
                       "text.onnx": b"this is not an onnx model at all, just some text\n" * 4}.items():
        p = tmp_path / name
        if data is not None:
            p.write_bytes(data)
        with pytest.raises(ModelError) as e:
            session_class(p)
        assert str(e.value).startswith(f"{p}: ") and "\n" not in str(e.value), name


def test_explicit_cuda_without_cuda_is_a_provider_error(model_factory):
    import onnxruntime as ort

    if "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has CUDA")
    with pytest.raises(ProviderError, match="CUDAExecutionProvider is not available"):
        StereoSession(model_factory(c=1.0), providers="cuda")
    with pytest.raises(ProviderError, match="unknown provider"):
        resolve_providers("gpu")


CPU, CUDA, TRT = "CPUExecutionProvider", "CUDAExecutionProvider", "TensorrtExecutionProvider"
GPU_BUILD = [TRT, CUDA, CPU]  # what onnxruntime-gpu lists, TensorRT libraries installed or not


class Reporting:
    """A real CPU session that reports other providers: what onnxruntime does when it quietly falls back."""

    def __init__(self, session, providers):
        self._real, self._providers = session, list(providers)

    def get_providers(self):
        return self._providers

    def __getattr__(self, name):
        return getattr(self._real, name)


def fake_onnxruntime(monkeypatch, available=GPU_BUILD, reports=None, fail_on=()):
    """Fake a GPU build: available providers, and an InferenceSession that records its arguments, builds on CPU,
    raises RuntimeError when asked for a provider in ``fail_on``, and reports ``reports`` (default: what it got)."""
    import onnxruntime as ort

    calls = []
    real = ort.InferenceSession

    def make(path, sess_options=None, providers=None, provider_options=None, **kwargs):
        calls.append(dict(providers=list(providers), provider_options=provider_options, **kwargs))
        if any(p in fail_on for p in providers):
            raise RuntimeError("CUDA failure 100: no CUDA-capable device is detected")
        session = real(path, sess_options=sess_options, providers=[CPU])
        return Reporting(session, providers if reports is None else reports)

    monkeypatch.setattr(session_mod.ort, "get_available_providers", lambda: list(available))
    monkeypatch.setattr(session_mod.ort, "InferenceSession", make)
    return calls


def test_fallback_after_creation_is_a_provider_error(model_factory, monkeypatch):
    """onnxruntime may accept CUDA and still build the session on CPU (missing libcudnn): that must not pass."""
    fake_onnxruntime(monkeypatch, reports=[CPU])
    with pytest.raises(ProviderError, match="fell back to CPUExecutionProvider"):
        StereoSession(model_factory(c=1.0), providers="cuda")
    with pytest.raises(ProviderError, match="asked for TensorrtExecutionProvider but onnxruntime fell back to CUDA"):
        fake_onnxruntime(monkeypatch, reports=[CUDA, CPU])
        StereoSession(model_factory(c=1.0), providers="tensorrt")


def test_auto_takes_what_it_gets_and_logs_it(model_factory, monkeypatch, caplog):
    caplog.set_level("INFO", logger="rresm_infer.session")
    fake_onnxruntime(monkeypatch, reports=[CPU])
    assert StereoSession(model_factory(c=1.0), providers="auto").providers == (CPU,)
    assert any("running on CPUExecutionProvider" in r.getMessage() for r in caplog.records)


def test_accelerator_that_cannot_start(model_factory, monkeypatch, caplog):
    """No GPU on a GPU build: CUDA fails at creation. "auto" says so and runs on CPU; "cuda" is an error."""
    calls = fake_onnxruntime(monkeypatch, fail_on=(CUDA,))
    s = StereoSession(model_factory(c=1.0), providers="auto")
    assert s.providers == (CPU,) and not s.io_binding
    assert any("CUDAExecutionProvider could not start" in r.getMessage() and r.levelname == "WARNING"
               for r in caplog.records)
    assert [c["providers"] for c in calls] == [[CUDA, CPU], [CPU]]
    assert all(c["enable_fallback"] == 0 for c in calls)  # onnxruntime's own fallback prints to stdout
    with pytest.raises(ProviderError, match="CUDAExecutionProvider could not start .CUDA failure 100"):
        StereoSession(model_factory(c=1.0), providers="cuda")


def test_bad_model_with_cuda_available_is_a_model_error(tmp_path, monkeypatch):
    fake_onnxruntime(monkeypatch)
    bad = tmp_path / "text.onnx"
    bad.write_bytes(b"this is not an onnx model at all, just some text\n" * 4)
    with pytest.raises(ModelError, match="cannot load the model"):
        StereoSession(bad, providers="auto")


def test_resolve_providers_lists():
    assert resolve_providers("cpu") == ([CPU], [{}], CPU)
    assert resolve_providers(["cpu"]).providers == [CPU]
    auto = resolve_providers("auto")
    assert auto.required is None and auto.providers[-1] == CPU


def test_auto_is_cuda_never_tensorrt():
    plan = resolve_providers("auto", available=GPU_BUILD)
    assert plan.providers == [CUDA, CPU] and plan.required is None
    assert plan.provider_options[0]["cudnn_conv_algo_search"] == "EXHAUSTIVE"
    assert resolve_providers("auto", available=[TRT, CPU]).providers == [CPU]
    assert resolve_providers("auto", available=["AzureExecutionProvider", CPU]).providers == [CPU]


def test_cuda_plan():
    plan = resolve_providers("cuda", available=GPU_BUILD)
    assert plan.providers == [CUDA, CPU] and plan.required == CUDA
    assert plan.provider_options == [
        {"device_id": "0", "cudnn_conv_algo_search": "EXHAUSTIVE", "arena_extend_strategy": "kSameAsRequested"}, {}]


def test_tensorrt_plan_fp16_and_engine_cache(tmp_path):
    from pathlib import Path

    plan = resolve_providers("tensorrt", available=GPU_BUILD)
    assert plan.providers == [TRT, CUDA, CPU] and plan.required == TRT
    trt = plan.provider_options[0]
    default_cache = str(Path.home() / ".cache" / "rresm_infer" / "trt")
    assert trt["trt_fp16_enable"] == "True" and trt["trt_engine_cache_enable"] == "True"
    assert trt["trt_engine_cache_path"] == default_cache == trt["trt_timing_cache_path"]
    assert plan.provider_options[1]["cudnn_conv_algo_search"] == "EXHAUSTIVE"  # the CUDA fallback keeps its own
    custom = resolve_providers("tensorrt", trt_fp16_enable=False, trt_engine_cache_path=tmp_path / "engines",
                               available=GPU_BUILD).provider_options[0]
    assert custom["trt_fp16_enable"] == "False" and custom["trt_engine_cache_path"] == str(tmp_path / "engines")
    with pytest.raises(ProviderError, match="TensorrtExecutionProvider is not available"):
        resolve_providers("tensorrt", available=[CUDA, CPU])


def test_explicit_list_with_options():
    plan = resolve_providers([("cuda", {"device_id": 1}), "cpu"], available=GPU_BUILD)
    assert plan.providers == [CUDA, CPU] and plan.required == CUDA
    assert plan.provider_options[0]["device_id"] == "1"  # the caller's option wins ...
    assert plan.provider_options[0]["cudnn_conv_algo_search"] == "EXHAUSTIVE"  # ... over the SDK's, key by key


def test_session_hands_the_plan_to_onnxruntime(model_factory, monkeypatch, tmp_path):
    calls = fake_onnxruntime(monkeypatch)
    cache = tmp_path / "deep" / "trt"
    s = StereoSession(model_factory(c=1.0), providers="tensorrt", trt_fp16_enable=False, trt_engine_cache_path=cache)
    (call,) = calls
    assert call["providers"] == [TRT, CUDA, CPU]
    assert call["provider_options"] == resolve_providers(
        "tensorrt", trt_fp16_enable=False, trt_engine_cache_path=cache, available=GPU_BUILD).provider_options
    assert cache.is_dir()  # made before onnxruntime needs it
    assert s.providers[0] == TRT and s.io_binding and s._output_device == ("cuda", 0)


def test_io_binding_matches_plain_run(model_factory, monkeypatch):
    path = model_factory(a=3.0, b=-2.0, c=0.5)
    plain, bound = StereoSession(path, providers="cpu"), StereoSession(path, providers="cpu", io_binding=True)
    assert not plain.io_binding and bound.io_binding and bound._output_device == ("cpu", 0)
    used = []
    real = bound._session.run_with_iobinding
    monkeypatch.setattr(bound._session, "run_with_iobinding", lambda b, *a: used.append(b) or real(b, *a))
    for seed in range(3):
        left, right = batch(seed, 32, 40), batch(10 + seed, 32, 40)
        np.testing.assert_array_equal(bound.run(left, right), plain.run(left, right))
    np.testing.assert_array_equal(bound.run(batch(7)[:, :, ::-1], batch(8)), plain.run(batch(7)[:, :, ::-1], batch(8)))
    assert len(used) == 4
    with pytest.raises(InferenceError, match="multiples of 8"):
        bound.run(batch(0, 15, 24), batch(1, 15, 24))


def check_concurrent_runs_match_serial(s) -> None:
    """16 threads released together, one pair each: every result equals the serial one (either runtime's session;
    test_openvino_session uses it too)."""
    inputs = [(batch(i), batch(100 + i)) for i in range(16)]
    serial = [s.run(l, r) for l, r in inputs]
    results = [None] * len(inputs)
    start = threading.Barrier(len(inputs))

    def work(i):
        start.wait()
        results[i] = s.run(*inputs[i])

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(inputs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for a, b in zip(serial, results):
        np.testing.assert_array_equal(a, b)


def test_io_binding_concurrent_runs_match_serial(model_factory):
    check_concurrent_runs_match_serial(StereoSession(model_factory(a=2.0, b=1.0), intra_op_threads=1, io_binding=True))


def test_concurrent_runs_match_serial(model_factory):
    check_concurrent_runs_match_serial(StereoSession(model_factory(a=2.0, b=1.0), intra_op_threads=1))


def write_card(folder, onnx_path, sha=None, size=None):
    data = onnx_path.read_bytes()
    card = {"files": {onnx_path.name: {"sha256": sha or hashlib.sha256(data).hexdigest(),
                                       "bytes": len(data) if size is None else size}}}
    (folder / "rresm_default.json").write_text(json.dumps(card))


def test_default_model_missing_and_checksum(tmp_path, model_factory, monkeypatch):
    monkeypatch.setattr(session_mod, "models_folder", lambda: tmp_path)
    with pytest.raises(ModelError, match="no default model is installed"):
        session_mod.default_model_path()
    onnx_path = tmp_path / "rresm_default.onnx"
    onnx_path.write_bytes(model_factory(c=1.0).read_bytes())
    with pytest.raises(ModelError, match="model card is missing"):
        session_mod.default_model_path()
    write_card(tmp_path, onnx_path)
    assert session_mod.default_model_path() == onnx_path
    write_card(tmp_path, onnx_path, sha="0" * 64)
    with pytest.raises(ModelError, match="does not match the model card"):
        session_mod.default_model_path()
    write_card(tmp_path, onnx_path, size=12)
    with pytest.raises(ModelError, match="its card says 12"):
        verify_against_card(onnx_path, tmp_path / "rresm_default.json")


def test_models_folder_falls_back_to_repo():
    from pathlib import Path

    assert session_mod.models_folder().resolve() == (Path(__file__).parents[1] / "models").resolve()


def test_toy_model_is_valid_onnx(model_factory):
    m = onnx.load(str(model_factory(c=1.0)))
    assert {p.key for p in m.metadata_props} >= {"pad_multiple", "max_disparity", "input_color_order"}


def test_models_folder_from_an_installed_namespace_package(tmp_path):
    """Installed, ``rresm_infer.models`` is a package without __init__.py; the folder must still be found."""
    import subprocess
    import sys
    from pathlib import Path

    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "rresm_default.json").write_text("{}")
    repo = Path(__file__).parents[1]
    script = (f"import sys; sys.path.insert(0, {str(repo)!r}); import rresm_infer; "
              f"rresm_infer.__path__.append({str(tmp_path)!r}); "
              "from rresm_infer.session import models_folder; print(models_folder())")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert Path(out.stdout.strip()) == tmp_path / "models"
