"""int8 QDQ quantiser on a small conv stereo graph: contract kept, metadata marks the precision, outputs close."""
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

pytest.importorskip("onnxruntime.quantization")
from rresm_infer.tools.quantize import calibration_pairs, quantize_file  # noqa: E402
from rresm_infer.session import StereoSession  # noqa: E402


def _save_stereo_graph(path, name, nodes, initializers):
    """Save ``nodes`` as a graph with the RRESM contract (inputs left/right, output disparity, metadata)."""
    spec = lambda n, c: helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N", c, "H", "W"])  # noqa: E731
    graph = helper.make_graph(nodes, name, [spec("left", 3), spec("right", 3)], [spec("disparity", 1)], initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    for k, v in {"model_name": name, "pad_multiple": "32", "max_disparity": "192", "input_color_order": "RGB",
                 "input_range": "0..1"}.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.save(model, str(path))
    return path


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
    return _save_stereo_graph(path, "toy", nodes, [w1x, w2])


def test_calibration_pairs_are_rgb_unit_range():
    feeds = list(calibration_pairs(2, 32, 48))
    assert len(feeds) == 2
    for f in feeds:
        assert set(f) == {"left", "right"} and f["left"].shape == (1, 3, 32, 48) and f["left"].dtype == np.float32
        assert 0 <= f["left"].min() and f["left"].max() <= 1 and f["left"].std() > 0.01


def test_calibration_pairs_scale_the_camera_with_the_size():
    """A 48 px wide calibration pair is a SCARED frame (f 1035 px at 1280) resized: f = 1035 * 48 / 1280 px, so
    its disparities span what a real frame of that size gives (at f = 1035 they would be ~27x too large)."""
    from export.synthetic import render_pair

    feeds = next(calibration_pairs(1, 32, 48, seed=11))
    scaled = render_pair(11, 32, 48, focal_px=1035.0 * 48 / 1280)
    unscaled = render_pair(11, 32, 48)
    expected = np.transpose(scaled.right, (2, 0, 1))[None].astype(np.float32) / np.float32(255.0)
    np.testing.assert_array_equal(feeds["right"], expected)
    assert not np.array_equal(scaled.right, unscaled.right)
    # A real 48 px frame sees disparities of a few px; f = 1035 px would put them beyond the image width.
    assert scaled.disparity_left.max() < 48 / 4 and unscaled.disparity_left.max() > 48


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


def _conv3d_stereo(path):
    """A stand-in with the real graph's 3-D part: pair -> 2-D conv -> volume [N, 4, 4, ., .] -> 3-D convs with Relus ->
    a 8 -> 1 3-D conv -> mean over depth. Shapes are read off the input, so any size runs."""
    rng = np.random.default_rng(1)
    init = lambda name, *shape: numpy_helper.from_array(  # noqa: E731
        (rng.standard_normal(shape) / np.sqrt(np.prod(shape[1:]))).astype(np.float32), name)
    i64 = lambda name, v: numpy_helper.from_array(np.asarray(v, dtype=np.int64), name)  # noqa: E731
    inits = [init("w0", 16, 6, 3, 3), init("w1", 8, 4, 3, 3, 3), init("b1", 8), init("w2", 8, 8, 3, 3, 3),
             init("w3", 1, 8, 3, 3, 3), i64("vol", [0, 4, 4, 0, -1]), i64("s0", [0]), i64("s1", [1]), i64("ax1", [1])]
    nodes = [
        helper.make_node("Concat", ["left", "right"], ["both"], axis=1),
        helper.make_node("Conv", ["both", "w0"], ["f"], name="conv0", pads=[1] * 4),
        helper.make_node("Reshape", ["f", "vol"], ["v"], name="vol"),
        helper.make_node("Conv", ["v", "w1", "b1"], ["c1"], name="conv1", pads=[1] * 6),
        helper.make_node("Relu", ["c1"], ["r1"], name="relu1"),
        helper.make_node("Conv", ["r1", "w2"], ["c2"], name="conv2", pads=[1] * 6),
        helper.make_node("Relu", ["c2"], ["r2"], name="relu2"),
        helper.make_node("Conv", ["r2", "w3"], ["c3"], name="conv3", pads=[1] * 6),
        helper.make_node("ReduceMean", ["c3"], ["m"], name="mean", axes=[2], keepdims=0),
        helper.make_node("Slice", ["left", "s0", "s1", "ax1"], ["l1"], name="l1"),
        helper.make_node("Shape", ["l1"], ["shape"], name="shape"),
        helper.make_node("Reshape", ["m", "shape"], ["disparity"], name="out"),
    ]
    return _save_stereo_graph(path, "toy3d", nodes, inits)


def test_rewritten_3d_graph_quantises_with_relus_folded_and_narrow_taps_float(tmp_path):
    from rresm_infer.tools.optimize import NARROW_TAPS_SUFFIX, optimize_file

    src = _conv3d_stereo(tmp_path / "fp32.onnx")
    opt = tmp_path / "opt.onnx"
    assert optimize_file(src, opt) == 1  # the 8 -> 1 3-D conv becomes tap convolutions
    dst = tmp_path / "int8.onnx"
    quantize_file(opt, dst, pairs=2, size=(64, 96))
    model = onnx.load(str(dst))
    meta = {p.key: p.value for p in model.metadata_props}
    # 4 -> 8 and 8 -> 8 get their depth taps stacked, the stacking on uint8 codes; the narrow conv's taps stay float
    assert meta["depth_stacked_convs"] == "2 (2 on uint8)" and meta["float_convs"] == "1"
    onnx.checker.check_model(model)
    ops = [n.op_type for n in model.graph.node]
    assert "Relu" not in ops  # folded into the preceding Convs' uint8 ranges
    producer = {o: n for n in model.graph.node for o in n.output}
    for cat in (n for n in model.graph.node if n.op_type == "Concat" and n.name.endswith("_codes")):
        pad = producer[producer[cat.input[0]].input[0]]  # Concat <- Slice <- Pad <- QuantizeLinear
        assert pad.op_type == "Pad" and producer[pad.input[0]].op_type == "QuantizeLinear"
    inits = {t.name for t in model.graph.initializer}
    for n in model.graph.node:
        if n.op_type == "Conv":
            assert (n.input[1] in inits) == n.name.endswith(NARROW_TAPS_SUFFIX)  # only the taps read float weights
    feeds = next(calibration_pairs(1, 64, 96, seed=7))
    ref = ort.InferenceSession(str(src), providers=["CPUExecutionProvider"]).run(None, feeds)[0]
    got = StereoSession(dst, providers="cpu").run(feeds["left"], feeds["right"])
    assert got.shape == ref.shape
    assert np.abs(got - ref).mean() <= 0.05 * np.abs(ref).mean() + 1e-3


def test_calibration_method_is_recorded_and_checked(tmp_path):
    src = _conv_stereo(tmp_path / "fp32.onnx")
    dst = tmp_path / "int8.onnx"
    quantize_file(src, dst, pairs=2, size=(64, 96), calibration="moving-average")
    meta = {p.key: p.value for p in onnx.load(str(dst)).metadata_props}
    assert meta["calibration"] == "moving-average, 2 synthetic pairs 64x96"
    with pytest.raises(ValueError, match="unknown calibration 'kl'"):
        quantize_file(src, tmp_path / "x.onnx", pairs=1, size=(64, 96), calibration="kl")


def test_keep_float_presets_name_real_convs():
    """Each preset fragment matches Convs of the shipped graph (a renamed layer would silently quantise them)."""
    from rresm_infer.tools.quantize import KEEP_FLOAT_PRESETS, keep_float_fragments

    assert keep_float_fragments("high-res-features,/model/hfdo") == (*KEEP_FLOAT_PRESETS["high-res-features"], "/model/hfdo")
    assert keep_float_fragments("") == ()
    model = Path(__file__).resolve().parents[1] / "models" / "rresm_default.onnx"
    if not model.is_file():
        pytest.skip("no shipped model")
    convs = [n.name for n in onnx.load(str(model), load_external_data=False).graph.node if n.op_type == "Conv"]
    for fragment in KEEP_FLOAT_PRESETS["high-res-features"]:
        assert any(fragment in name for name in convs), fragment


def test_pointwise_3d_convs_that_feed_only_float_ops_stay_float():
    """A 1x1x1 Conv read only by float ops (MCA's normalisation) would be dequantised right after it: kept float.
    Not when a quantised op reads it, not for a 3x3x3 kernel, not for a 2-D 1x1 (encoder convs feeding residual
    Adds, which onnxruntime runs as QLinearAdd)."""
    from rresm_infer.tools.quantize import pointwise_into_float

    rng = np.random.default_rng(0)
    w = lambda name, *shape: numpy_helper.from_array(rng.standard_normal(shape).astype(np.float32), name)  # noqa: E731
    inits = [w("p3", 4, 4, 1, 1, 1), w("k3", 4, 4, 3, 3, 3), w("p2", 4, 4, 1, 1)]
    nodes = [
        helper.make_node("Conv", ["v", "p3"], ["a"], name="redir"),  # -> ReduceMean and Sub only: float
        helper.make_node("ReduceMean", ["a"], ["am"], axes=[4]),
        helper.make_node("Sub", ["a", "am"], ["ac"]),
        helper.make_node("Conv", ["v", "p3"], ["b"], name="to_relu"),  # -> Relu: quantised consumer
        helper.make_node("Relu", ["b"], ["br"]),
        helper.make_node("Conv", ["v", "k3"], ["c"], name="wide", pads=[1] * 6),  # 27 taps: int8 pays
        helper.make_node("ReduceMean", ["c"], ["cm"], axes=[4]),
        helper.make_node("Conv", ["img", "p2"], ["d"], name="pointwise_2d"),
        helper.make_node("ReduceMean", ["d"], ["dm"], axes=[3]),
        helper.make_node("Conv", ["v", "p3"], ["e"], name="to_stacking"),  # read by a quantised data-movement node
        helper.make_node("Slice", ["e", "s0", "s1"], ["es"], name="tap"),
    ]
    inits += [numpy_helper.from_array(np.array([0], np.int64), "s0"), numpy_helper.from_array(np.array([1], np.int64), "s1")]
    vi = lambda n, r: helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 4] + [2] * r)  # noqa: E731
    graph = helper.make_graph(nodes, "g", [vi("v", 3), vi("img", 2)],
                              [vi(n, 3) for n in ("ac", "br", "cm", "es")] + [vi("dm", 2)], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    assert pointwise_into_float(model, ("Conv", "Relu"), {"tap"}) == ["redir"]
