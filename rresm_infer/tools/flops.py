"""Multiply-add count of an ONNX graph at one input size, from the graph alone (no torch, no run).

FLOPs = 2 x multiply-adds of Conv, ConvTranspose, MatMul and Gemm: the ops that hold essentially all arithmetic
of a convolutional stereo network; element-wise ops, normalisations and softmax are not counted (the usual
convention, which makes "achieved GFLOP/s" comparable with a matmul's). A Conv or ConvTranspose with a constant
weight is counted by its nonzero weights: the same as the dense count for a trained layer, and for the export's
sub-pixel ConvTranspose (one Conv whose per-parity sub-kernels are zero-padded to a common window) the
transposed convolution's own multiply-adds, not the padding's.
Shapes come from shape inference after pinning the input dimensions (onnxruntime's symbolic inference, which
resolves the Reshape/Pad targets built from Shape ops; onnx's own as a fallback, which leaves some unresolved).
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from . import require_onnx

onnx = require_onnx()  # without it: ModuleNotFoundError naming the extra that brings it
numpy_helper, shape_inference = onnx.numpy_helper, onnx.shape_inference

COUNTED_OPS = ("Conv", "ConvTranspose", "MatMul", "Gemm")


def _pinned(model: onnx.ModelProto, dims: dict[str, int]) -> onnx.ModelProto:
    """The model with its symbolic input dims fixed and every intermediate shape inferred."""
    pinned = onnx.ModelProto()
    pinned.CopyFrom(model)
    for value in pinned.graph.input:
        for d in value.type.tensor_type.shape.dim:
            if d.dim_param in dims:
                d.dim_value = dims[d.dim_param]  # setting dim_value clears dim_param (a oneof)
    try:
        # onnxruntime's symbolic inference evaluates Shape -> Gather -> Concat chains that onnx's own inference
        # gives up on (the cost volume's pads, Mamba's sequence length): without it the 3-D part stays unknown.
        from onnxruntime.tools.symbolic_shape_infer import SymbolicShapeInference

        return SymbolicShapeInference.infer_shapes(pinned, auto_merge=True)
    except ImportError:
        return shape_inference.infer_shapes(pinned, data_prop=True)


def _shapes(model: onnx.ModelProto) -> dict[str, tuple[int, ...]]:
    out: dict[str, tuple[int, ...]] = {}
    for v in [*model.graph.value_info, *model.graph.input, *model.graph.output]:
        dims = v.type.tensor_type.shape.dim
        if dims and all(d.HasField("dim_value") for d in dims):
            out[v.name] = tuple(d.dim_value for d in dims)
    for t in model.graph.initializer:
        out[t.name] = tuple(t.dims)
    return out


def _node_flops(node: onnx.NodeProto, shapes: dict[str, tuple[int, ...]], attrs: dict,
                nonzero: dict[str, int]) -> int | None:
    """FLOPs of one node, or None where a shape is unknown. ``nonzero``: nonzero count of each constant weight."""
    ins = [shapes.get(i) for i in node.input]
    out = shapes.get(node.output[0])
    if node.op_type == "Conv":
        if out is None or ins[1] is None:
            return None
        w = ins[1]  # [Cout, Cin / group, k...]: each output position meets every (nonzero) weight once
        return 2 * int(np.prod((out[0], *out[2:]))) * nonzero.get(node.input[1], int(np.prod(w)))
    if node.op_type == "ConvTranspose":
        if ins[0] is None or ins[1] is None:
            return None
        w = ins[1]  # [Cin, Cout / group, k...]: each input position meets every (nonzero) weight once
        return 2 * int(np.prod((ins[0][0], *ins[0][2:]))) * nonzero.get(node.input[1], int(np.prod(w)))
    if node.op_type in ("MatMul", "Gemm"):
        if out is None or ins[0] is None:
            return None
        a = ins[0]
        k = a[0] if node.op_type == "Gemm" and attrs.get("transA", 0) else a[-1]
        return 2 * int(np.prod(out)) * int(k)
    return 0


def node_flops(model: onnx.ModelProto | str | Path, height: int, width: int, batch: int = 1) -> dict[str, tuple[str, int | None]]:
    """{node name: (op type, FLOPs or None where shapes stayed unknown)} for the counted ops."""
    if not isinstance(model, onnx.ModelProto):
        model = onnx.load(str(model))
    inferred = _pinned(model, {"N": batch, "H": height, "W": width})
    shapes = _shapes(inferred)
    weights = {n.input[1] for n in inferred.graph.node if n.op_type in ("Conv", "ConvTranspose") and len(n.input) > 1}
    nonzero = {t.name: int(np.count_nonzero(numpy_helper.to_array(t)))
               for t in inferred.graph.initializer if t.name in weights}
    out: dict[str, tuple[str, int | None]] = {}
    for node in inferred.graph.node:
        if node.op_type in COUNTED_OPS:
            attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
            out[node.name or node.output[0]] = (node.op_type, _node_flops(node, shapes, attrs, nonzero))
    return out


def count_flops(model: onnx.ModelProto | str | Path, height: int, width: int, batch: int = 1) -> dict:
    """{"total": FLOPs, "by_op": {op: FLOPs}, "unresolved": [node names whose shapes stayed unknown]}."""
    by_op: Counter[str] = Counter()
    unresolved: list[str] = []
    for name, (op, f) in node_flops(model, height, width, batch).items():
        if f is None:
            unresolved.append(name)
        else:
            by_op[op] += f
    return {"total": int(sum(by_op.values())), "by_op": dict(by_op), "unresolved": unresolved}
