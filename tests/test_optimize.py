"""Graph rewrites of rresm_infer.tools.optimize: each keeps onnxruntime's outputs (max |diff| <= 1e-4 on O(1) values)."""
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from rresm_infer.tools.optimize import (
    NARROW_TAPS_SUFFIX,
    fold_batchnorm_into_conv_transpose,
    optimize_file,
    rewrite_conv3d_depth_concat,
    rewrite_conv_transpose,
    rewrite_narrow_conv3d,
    rewrites_of,
)


def _model(kernel, stride, pad, out_pad, spatial, bias=False):
    rng = np.random.default_rng(0)
    nd = len(spatial)
    inits = [numpy_helper.from_array(rng.standard_normal((6, 4, *[kernel] * nd)).astype(np.float32), "w")]
    inputs = ["x", "w"]
    if bias:
        inits.append(numpy_helper.from_array(rng.standard_normal(4).astype(np.float32), "b"))
        inputs.append("b")
    node = helper.make_node("ConvTranspose", inputs, ["y"], name="up", kernel_shape=[kernel] * nd, strides=[stride] * nd,
                            pads=[pad] * 2 * nd, output_padding=[out_pad] * nd)
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 6, *["S"] * nd])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [None] * (nd + 2))], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def _conv_model(cout, cin, kernel, pads, bias, strides=(1, 1, 1), seed=0):
    rng = np.random.default_rng(seed)
    w = (rng.standard_normal((cout, cin, *kernel)) / np.sqrt(cin * np.prod(kernel))).astype(np.float32)
    inits, inputs = [numpy_helper.from_array(w, "w")], ["x", "w"]
    if bias:
        inits.append(numpy_helper.from_array(rng.standard_normal(cout).astype(np.float32), "b"))
        inputs.append("b")
    node = helper.make_node("Conv", inputs, ["y"], name="conv", kernel_shape=list(kernel), pads=list(pads), strides=list(strides))
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", cin, "D", "H", "W"])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [None] * 5)], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def _run(model, x):
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]


def _copy(model):
    copy = onnx.ModelProto()
    copy.CopyFrom(model)
    return copy


@pytest.mark.parametrize("bias", [False, True])
def test_3d_stride2_matches_conv_transpose(bias):
    model = _model(3, 2, 1, 1, (0, 0, 0), bias)
    x = np.random.default_rng(1).standard_normal((2, 6, 3, 5, 4)).astype(np.float32)
    ref = _run(model, x)
    rewritten, count = rewrite_conv_transpose(_copy(model))
    onnx.checker.check_model(rewritten)
    ops = [n.op_type for n in rewritten.graph.node]
    assert count == 1 and "ConvTranspose" not in ops
    assert ops.count("Conv") == 1
    got = _run(rewritten, x)
    assert got.shape == ref.shape == (2, 4, 6, 10, 8)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)


def test_2d_even_kernel_when_asked():
    model = _model(4, 2, 1, 0, (0, 0))
    x = np.random.default_rng(2).standard_normal((1, 6, 5, 7)).astype(np.float32)
    ref = _run(model, x)
    rewritten, count = rewrite_conv_transpose(model, min_rank=2)
    assert count == 1
    np.testing.assert_allclose(_run(rewritten, x), ref, rtol=1e-5, atol=1e-5)


def test_2d_left_alone_by_default_and_unsupported_geometry_kept():
    _, count = rewrite_conv_transpose(_model(4, 2, 1, 0, (0, 0)))
    assert count == 0
    _, count = rewrite_conv_transpose(_model(3, 2, 0, 0, (0, 0, 0)))  # output 2n + 1: not a pure interleave
    assert count == 0


@pytest.mark.parametrize("bias", [False, True])
def test_batchnorm_folded_into_conv_transpose_then_subpixel(bias):
    rng = np.random.default_rng(3)
    model = _model(3, 2, 1, 1, (0, 0, 0), bias)
    model.graph.node[0].output[0] = "t"
    for name, v in (("g", rng.random(4) + 0.5), ("be", rng.standard_normal(4)), ("mu", rng.standard_normal(4)),
                    ("var", rng.random(4) + 0.1)):
        model.graph.initializer.append(numpy_helper.from_array(v.astype(np.float32), name))
    model.graph.node.append(helper.make_node("BatchNormalization", ["t", "g", "be", "mu", "var"], ["y"], name="bn", epsilon=1e-5))
    x = np.random.default_rng(4).standard_normal((1, 6, 3, 4, 5)).astype(np.float32)
    ref = _run(model, x)
    folded, count = fold_batchnorm_into_conv_transpose(_copy(model))
    assert count == 1 and [n.op_type for n in folded.graph.node] == ["ConvTranspose"]
    np.testing.assert_allclose(_run(folded, x), ref, rtol=1e-5, atol=1e-4)
    rewritten, _ = rewrite_conv_transpose(folded)
    np.testing.assert_allclose(_run(rewritten, x), ref, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("cout,kernel,pads,bias", [
    (1, (3, 3, 3), (1, 1, 1, 1, 1, 1), False),  # the regression head's 16 -> 1
    (3, (3, 3, 3), (1, 1, 1, 1, 1, 1), True),
    (2, (3, 1, 3), (0, 0, 1, 2, 0, 1), True),  # asymmetric pads, a 1-tap axis
])
def test_narrow_conv3d_taps_match_conv(cout, kernel, pads, bias):
    model = _conv_model(cout, 6, kernel, pads, bias)
    x = np.random.default_rng(5).standard_normal((2, 6, 5, 7, 6)).astype(np.float32)
    ref = _run(model, x)
    rewritten, count = rewrite_narrow_conv3d(_copy(model))
    onnx.checker.check_model(rewritten)
    convs = [n for n in rewritten.graph.node if n.op_type == "Conv"]
    assert count == 1 and len(convs) == 1 and convs[0].name.endswith(NARROW_TAPS_SUFFIX)
    weights = {t.name: t for t in rewritten.graph.initializer}
    assert list(weights[convs[0].input[1]].dims[2:]) == [1, 1, kernel[2]]
    got = _run(rewritten, x)
    assert got.shape == ref.shape
    assert np.abs(got - ref).max() <= 1e-4


def test_narrow_rewrite_leaves_wide_strided_and_2d_convs():
    assert rewrite_narrow_conv3d(_conv_model(8, 6, (3, 3, 3), (1,) * 6, True))[1] == 0  # 8 outputs: not narrow
    assert rewrite_narrow_conv3d(_conv_model(1, 6, (3, 3, 3), (1,) * 6, True, strides=(2, 2, 2)))[1] == 0
    assert rewrite_narrow_conv3d(_conv_model(1, 6, (1, 1, 3), (0, 0, 1, 0, 0, 1), False))[1] == 0  # nothing to gain


@pytest.mark.parametrize("strides", [(1, 1, 1), (1, 2, 2)])
def test_depth_concat_matches_conv(strides):
    model = _conv_model(5, 8, (3, 3, 3), (1,) * 6, True, strides=strides)
    x = np.random.default_rng(6).standard_normal((1, 8, 4, 6, 7)).astype(np.float32)
    ref = _run(model, x)
    rewritten, count = rewrite_conv3d_depth_concat(_copy(model))
    onnx.checker.check_model(rewritten)
    assert count == 1 and {"Pad", "Slice", "Concat"} <= {n.op_type for n in rewritten.graph.node}
    assert np.abs(_run(rewritten, x) - ref).max() <= 1e-4
    assert rewrite_conv3d_depth_concat(_conv_model(5, 32, (3, 3, 3), (1,) * 6, True), max_in_channels=16)[1] == 0


def test_optimize_file_records_every_rewrite(tmp_path):
    model = _conv_model(1, 4, (3, 3, 3), (1,) * 6, False)
    onnx.save(model, str(tmp_path / "a.onnx"))
    assert optimize_file(tmp_path / "a.onnx", tmp_path / "b.onnx") == 1
    meta = {p.key: p.value for p in onnx.load(str(tmp_path / "b.onnx")).metadata_props}
    assert meta["graph_rewrites"] == "conv_transpose_batchnorm_folded:0,conv_transpose_subpixel:0,narrow_conv3d_taps:1"
    x = np.random.default_rng(7).standard_normal((1, 4, 3, 5, 6)).astype(np.float32)
    assert np.abs(_run(onnx.load(str(tmp_path / "b.onnx")), x) - _run(model, x)).max() <= 1e-4
    # A second run finds nothing to rewrite and keeps what the first one recorded.
    assert optimize_file(tmp_path / "b.onnx", tmp_path / "c.onnx") == 0
    assert rewrites_of(onnx.load(str(tmp_path / "c.onnx")))["narrow_conv3d_taps"] == 1
