"""Instance norm as exported: equal to PyTorch's, and as exact in onnxruntime as in PyTorch on a large volume."""
import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper
import torch
import torch.nn.functional as F

from export.norm import InstanceNorm


def _volume() -> torch.Tensor:
    # The trained hourglass's MCA input size at 128 x 192, with per-channel offsets well above the spread.
    g = torch.Generator().manual_seed(0)
    return torch.randn(1, 4, 48, 32, 48, generator=g) * 0.5 + torch.linspace(-3, 30, 4).view(1, 4, 1, 1, 1)


def _reference(x: torch.Tensor) -> np.ndarray:
    x64 = x.double().numpy()
    mean, var = x64.mean(axis=(2, 3, 4), keepdims=True), x64.var(axis=(2, 3, 4), keepdims=True)
    return (x64 - mean) / np.sqrt(var + 1e-5)


def test_equals_torch_instance_norm_2d_and_3d():
    for shape in ((2, 3, 7, 9), (1, 2, 5, 6, 7)):
        x = torch.randn(*shape, dtype=torch.float64) * 3 + 5
        torch.testing.assert_close(InstanceNorm()(x), F.instance_norm(x, eps=1e-5), rtol=1e-10, atol=1e-10)


def test_exported_norm_is_as_exact_as_torch(tmp_path):
    x = _volume()
    path = tmp_path / "norm.onnx"
    torch.onnx.export(InstanceNorm().eval(), (x,), str(path), input_names=["x"], output_names=["y"], opset_version=17,
                      dynamo=False)
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"x": x.numpy()})[0]
    ref = _reference(x)
    assert np.abs(got - ref).max() < 2e-5
    # Control, so the bound means something: onnxruntime's own InstanceNormalization on the same volume.
    node = helper.make_node("InstanceNormalization", ["x", "s", "b"], ["y"], epsilon=1e-5)
    graph = helper.make_graph(
        [node], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, list(x.shape))],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
        [helper.make_tensor("s", TensorProto.FLOAT, [4], np.ones(4)), helper.make_tensor("b", TensorProto.FLOAT, [4], np.zeros(4))])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    kernel = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x.numpy()})[0]
    assert np.abs(kernel - ref).max() > 2e-5
