"""Sub-pixel rewrite of 3-D ConvTranspose: same outputs as onnxruntime's own ConvTranspose, other nodes untouched."""
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from rresm_infer.optimize import rewrite_conv_transpose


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


def _run(model, x):
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]


@pytest.mark.parametrize("bias", [False, True])
def test_3d_stride2_matches_conv_transpose(bias):
    model = _model(3, 2, 1, 1, (0, 0, 0), bias)
    x = np.random.default_rng(1).standard_normal((2, 6, 3, 5, 4)).astype(np.float32)
    ref = _run(model, x)
    copy = onnx.ModelProto()
    copy.CopyFrom(model)
    rewritten, count = rewrite_conv_transpose(copy)
    onnx.checker.check_model(rewritten)
    assert count == 1 and "ConvTranspose" not in {n.op_type for n in rewritten.graph.node}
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
