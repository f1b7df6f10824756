"""int8 QDQ quantiser on a small conv stereo graph: contract kept, metadata marks the precision, outputs close."""
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

pytest.importorskip("onnxruntime.quantization")
from rresm_infer.quantize import calibration_pairs, quantize_file  # noqa: E402
from rresm_infer.session import StereoSession  # noqa: E402


def _conv_stereo(path):
    """disparity = 10 * sum_c conv(left) - conv(right), a stand-in with the real graph's contract and Conv nodes."""
    rng = np.random.default_rng(0)
    w1 = numpy_helper.from_array(rng.standard_normal((8, 3, 3, 3)).astype(np.float32) * 0.2, "w1")
    w2 = numpy_helper.from_array(rng.standard_normal((1, 8, 3, 3)).astype(np.float32) * 0.2, "w2")
    nodes = [
        helper.make_node("Concat", ["left", "right"], ["both"], axis=1),
        helper.make_node("Conv", ["both", "w1x"], ["f"], pads=[1, 1, 1, 1]),
        helper.make_node("Relu", ["f"], ["r"]),
        helper.make_node("Conv", ["r", "w2"], ["disparity"], pads=[1, 1, 1, 1]),
    ]
    w1x = numpy_helper.from_array(np.concatenate([numpy_helper.to_array(w1)] * 2, axis=1), "w1x")
    spec = lambda n, c: helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N", c, "H", "W"])  # noqa: E731
    graph = helper.make_graph(nodes, "toy", [spec("left", 3), spec("right", 3)], [spec("disparity", 1)], [w1x, w2])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    for k, v in {"model_name": "toy", "pad_multiple": "32", "max_disparity": "192", "input_color_order": "RGB",
                 "input_range": "0..1"}.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.save(model, str(path))
    return path


def test_calibration_pairs_are_rgb_unit_range():
    feeds = list(calibration_pairs(2, 32, 48))
    assert len(feeds) == 2
    for f in feeds:
        assert set(f) == {"left", "right"} and f["left"].shape == (1, 3, 32, 48) and f["left"].dtype == np.float32
        assert 0 <= f["left"].min() and f["left"].max() <= 1 and f["left"].std() > 0.01


def test_quantized_graph_keeps_contract_and_is_close(tmp_path):
    src = _conv_stereo(tmp_path / "fp32.onnx")
    dst = tmp_path / "int8.onnx"
    quantize_file(src, dst, pairs=3, size=(64, 96))
    model = onnx.load(str(dst))
    ops = {n.op_type for n in model.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["precision"] == "int8-qdq" and meta["pad_multiple"] == "32" and meta["model_name"] == "toy"
    # The 8 -> 1 output conv stays float (narrow convs: slow as QLinearConv and where 8 bits hurt); the 6 -> 8 one
    # reads its weights through a DequantizeLinear.
    assert meta["float_convs"] == "1"
    convs = {n.input[1]: n for n in model.graph.node if n.op_type == "Conv"}
    assert "w2" in convs and "w1x" not in convs
    assert any(n.op_type == "DequantizeLinear" and n.output[0] in convs for n in model.graph.node)
    session = StereoSession(dst, providers="cpu")  # the SDK's contract checks accept it
    feeds = next(calibration_pairs(1, 64, 96, seed=5))
    got = session.run(feeds["left"], feeds["right"])
    ref = ort.InferenceSession(str(src), providers=["CPUExecutionProvider"]).run(None, feeds)[0]
    assert got.shape == ref.shape
    assert np.abs(got - ref).mean() <= 0.05 * np.abs(ref).mean() + 1e-3
