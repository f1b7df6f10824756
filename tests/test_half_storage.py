"""Float16 storage of a graph's initializers: what is stored, what runs, and that the shipped checkpoint resumes."""
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from rresm_infer.tools.half_storage import METADATA_KEY, MIN_ELEMENTS, half_storage


def _matmul_graph(weights: dict[str, np.ndarray]) -> onnx.ModelProto:
    """y = ((x @ big) + bias) @ huge: one initializer of each kind half_storage must tell apart."""
    nodes = [helper.make_node("MatMul", ["x", "big"], ["a"]), helper.make_node("Add", ["a", "bias"], ["b"]),
             helper.make_node("MatMul", ["b", "huge"], ["y"])]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [2, 64])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [2, 32])],
                              [numpy_helper.from_array(v, k) for k, v in weights.items()])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


@pytest.fixture
def weights():
    rng = np.random.default_rng(3)
    huge = rng.standard_normal((32, 32)).astype(np.float32)
    huge[0, 0] = 1e5  # beyond float16's range: this tensor must stay float32
    return {"big": rng.standard_normal((64, 32)).astype(np.float32) / 8,  # 2048 elements
            "bias": rng.standard_normal(32).astype(np.float32),  # small: stays float32
            "huge": huge}


def test_large_initializers_are_float16_and_cast_back(weights):
    model, count = half_storage(_matmul_graph(weights))
    assert count == 1
    stored = {t.name: t for t in model.graph.initializer}
    assert stored["big_float16"].data_type == TensorProto.FLOAT16 and "big" not in stored
    assert stored["bias"].data_type == TensorProto.FLOAT and stored["huge"].data_type == TensorProto.FLOAT
    assert np.array_equal(numpy_helper.to_array(stored["big_float16"]), weights["big"].astype(np.float16))
    cast = model.graph.node[0]
    assert (cast.op_type, list(cast.input), list(cast.output)) == ("Cast", ["big_float16"], ["big"])
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta[METADATA_KEY].startswith(f"float16 (1 initializers of >= {MIN_ELEMENTS} elements")
    onnx.checker.check_model(model, full_check=True)
    assert half_storage(model)[1] == 0  # a second run finds nothing to convert


def test_onnxruntime_computes_in_float32_with_the_rounded_weights(weights):
    """The graph's output is float64 maths on the float16-rounded weights to float32 rounding, not float16 maths."""
    model, _ = half_storage(_matmul_graph(weights))
    x = np.random.default_rng(4).standard_normal((2, 64)).astype(np.float32)
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    y = session.run(None, {"x": x})[0]
    big = weights["big"].astype(np.float16).astype(np.float64)
    reference = (x.astype(np.float64) @ big + weights["bias"]) @ weights["huge"].astype(np.float64)
    assert y.dtype == np.float32
    np.testing.assert_allclose(y, reference, rtol=1e-5, atol=1e-2)  # |y| reaches 1e5 through the huge weight
    unrounded = (x.astype(np.float64) @ weights["big"] + weights["bias"]) @ weights["huge"].astype(np.float64)
    assert np.abs(unrounded - reference).max() > 1e-2  # the rounding is visible, so the check above means something


def test_shipped_checkpoint_is_float16_and_resumes(tmp_path):
    torch = pytest.importorskip("torch", reason="the training side needs torch (the export extra)")
    from export.average_checkpoints import half_precision, main as average_main
    from export.config import get_config
    from export.train import build_model, load_checkpoint

    torch.manual_seed(0)
    model = build_model("rresm_small")
    full = {"config": model.config.to_dict(), "state_dict": model.state_dict(), "step": 7, "optimizer": {}}
    torch.save(full, tmp_path / "a.pt")
    average_main([str(tmp_path / "m.pt"), str(tmp_path / "a.pt"), "--half"])
    half = load_checkpoint(tmp_path / "m.pt")
    assert "optimizer" not in half and half["step"] == 7
    floats = {k: v for k, v in half["state_dict"].items() if v.is_floating_point()}
    assert floats and all(v.dtype == torch.float16 for v in floats.values())
    assert (tmp_path / "m.pt").stat().st_size < 0.55 * (tmp_path / "a.pt").stat().st_size
    resumed = build_model(half)  # the float16 tensors load into float32 parameters
    for name, value in resumed.state_dict().items():
        original = full["state_dict"][name]
        if value.is_floating_point():
            assert value.dtype == torch.float32
            assert torch.equal(value, original.half().float())
        else:
            assert torch.equal(value, original)
    assert half_precision(half)["state_dict"].keys() == full["state_dict"].keys()
    assert get_config("rresm_small").to_dict() == half["config"]
