"""Group-wise correlation volume against a naive per-pixel loop."""
import torch

from export.cost_volume import build_gwc_volume


def naive_gwc(left, right, max_disp, groups):
    n, c, h, w = left.shape
    out = torch.zeros(n, groups, max_disp, h, w, dtype=left.dtype)
    cg = c // groups
    for g in range(groups):
        for d in range(max_disp):
            for y in range(h):
                for x in range(w):
                    if x < d:
                        continue  # no match inside the image: zero
                    lf = left[:, g * cg : (g + 1) * cg, y, x]
                    rf = right[:, g * cg : (g + 1) * cg, y, x - d]
                    out[:, g, d, y, x] = (lf * rf).sum(1) / cg
    return out


def test_matches_naive_reference_including_the_left_border():
    torch.manual_seed(0)
    left, right = torch.randn(2, 12, 3, 9, dtype=torch.float64), torch.randn(2, 12, 3, 9, dtype=torch.float64)
    vol = build_gwc_volume(left, right, max_disp=6, groups=4)
    ref = naive_gwc(left, right, 6, 4)
    assert vol.shape == (2, 4, 6, 3, 9)
    assert torch.allclose(vol, ref, atol=1e-12)
    assert (vol[:, :, 5, :, :5] == 0).all()  # x < d


def test_disparities_wider_than_the_image():
    torch.manual_seed(1)
    left, right = torch.randn(1, 4, 2, 3, dtype=torch.float64), torch.randn(1, 4, 2, 3, dtype=torch.float64)
    assert torch.allclose(build_gwc_volume(left, right, 5, 2), naive_gwc(left, right, 5, 2))


def test_int8_graph_dequantises_each_feature_map_once(tmp_path):
    """In a QDQ graph the left features must reach the D products from one float op, not from a DequantizeLinear:
    onnxruntime gives every consumer of a DequantizeLinear its own copy (D dequantisations of the feature map)."""
    import numpy as np
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    class Volume(torch.nn.Module):
        def forward(self, left, right):
            return build_gwc_volume(left, right, max_disp=6, groups=4)

    path = tmp_path / "cv.onnx"
    torch.onnx.export(Volume(), (torch.randn(1, 12, 5, 9), torch.randn(1, 12, 5, 9)), str(path),
                      input_names=["left", "right"], output_names=["cv"], opset_version=17, dynamo=False)
    model = onnx.load(str(path))
    g = model.graph
    scale, zero = 0.05, 128
    g.initializer.extend([numpy_helper.from_array(np.array(scale, np.float32), "s"),
                          numpy_helper.from_array(np.array(zero, np.uint8), "z")])
    for name in ("left", "right"):  # uint8 codes in, dequantised as the quantiser writes it
        g.node.insert(0, helper.make_node("DequantizeLinear", [f"{name}_q", "s", "z"], [name]))
    del g.input[:]
    g.input.extend(helper.make_tensor_value_info(f"{n}_q", TensorProto.UINT8, [1, 12, 5, 9]) for n in ("left", "right"))
    onnx.save(model, str(path))
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
    options.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    lq, rq = (rng.integers(0, 256, (1, 12, 5, 9), dtype=np.uint8) for _ in range(2))
    got = session.run(None, {"left_q": lq, "right_q": rq})[0]
    left, right = (torch.from_numpy((q.astype(np.float64) - zero) * scale) for q in (lq, rq))
    assert np.allclose(got, naive_gwc(left, right, 6, 4).numpy(), atol=1e-5)
    optimized = onnx.load(str(tmp_path / "optimized.onnx"))
    assert sum(n.op_type == "DequantizeLinear" for n in optimized.graph.node) == 2
