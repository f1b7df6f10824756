"""Graph rewrites that make an RRESM ONNX graph faster on onnxruntime's CPU provider, with the same outputs.

    python -m rresm_infer.tools.optimize IN.onnx OUT.onnx [--verify HxW]

What it rewrites, in order (each keeps the multiply-adds' operands, only the summation order differs: float
rounding, ~1e-6 relative; ``--verify`` prints the disparity difference):

1. BatchNormalization folded into the ConvTranspose before it (onnxruntime folds it into a Conv, not into a
   ConvTranspose, and after step 2 it would be one more pass over the up-sampled volume).
2. 3-D ``ConvTranspose`` as a sub-pixel Conv. onnxruntime's 3-D ConvTranspose goes through a generic col2im and
   runs at ~10-20 GFLOP/s on an AVX-512 Xeon, a fraction of its 3-D ``Conv``; the hourglass's last up-sampling
   (conv6) alone took ~13 % of a ``rresm_small`` pair at 512x640. A stride-2 transposed convolution is exactly 2^n
   ordinary convolutions with sub-kernels (one per output parity) whose outputs interleave; here the sub-kernels are
   zero-padded to one common window and written as one Conv with 2^n x Cout outputs (2.4x the multiply-adds of the
   2^n separate Convs, which in float ran within noise of it once their Concat is counted, and in int8 slower: one
   form serves both), then the interleave (a block Transpose and a DepthToSpace).
3. 3-D Convs with fewer than 8 outputs (the regression head's 16 -> 1) as one (1, 1, kw) Conv writing a block per
   (kd, kh) tap, Slices and a Sum: onnxruntime's 3-D Conv is im2col + GEMM, and with one output the 27x im2col was
   nearly all of its time (~7 GFLOP/s); the rewrite needs a 3x im2col (~1.7x faster on that node).

``rewrite_conv3d_depth_concat`` (stack a 3-D Conv's depth taps on channels) is for the int8 graph only and is applied
by ``rresm_infer.tools.quantize``; in float it is slower.

``export.export_onnx`` applies ``optimize_model`` to every graph it writes (the shipped model carries the rewrites,
recorded in its ``graph_rewrites`` metadata); this command is for graphs exported before that, and a second run
finds nothing to rewrite. Only numpy and onnx are needed (no torch); the runtime never rewrites a graph on its own,
so the graph that runs is always the file named.
"""
from __future__ import annotations

import argparse
import itertools
from collections.abc import Callable
from pathlib import Path

import numpy as np

from . import require_onnx

# Run as a command without onnx: one line naming the extra, exit 2 (imported: ModuleNotFoundError saying the same).
onnx = require_onnx("python -m rresm_infer.tools.optimize" if __name__ == "__main__" else None)
helper, numpy_helper = onnx.helper, onnx.numpy_helper


def _replace_nodes(graph: onnx.GraphProto, nodes: list[onnx.NodeProto], added: list[onnx.TensorProto]) -> None:
    """Make ``nodes`` the graph's nodes, with ``added`` initializers, dropping initializers nothing reads any more."""
    used = {i for n in nodes for i in n.input}
    keep = [t for t in [*graph.initializer, *added] if t.name in used]
    del graph.node[:]
    graph.node.extend(nodes)
    del graph.initializer[:]
    graph.initializer.extend(keep)


Replacement = tuple[list[onnx.NodeProto], list[onnx.TensorProto]]


def _rewrite_each(model: onnx.ModelProto, op_type: str,
                  replace: Callable[[onnx.NodeProto, np.ndarray, dict[str, onnx.TensorProto]], Replacement | None]
                  ) -> tuple[onnx.ModelProto, int]:
    """Offer every ``op_type`` node with a constant weight to ``replace``, which returns its (nodes, initializers)
    or None to keep it; returns (model, number replaced)."""
    graph = model.graph
    inits = {t.name: t for t in graph.initializer}
    new_nodes: list[onnx.NodeProto] = []
    added: list[onnx.TensorProto] = []
    count = 0
    for node in graph.node:
        w = inits.get(node.input[1]) if node.op_type == op_type and len(node.input) > 1 else None
        replacement = None if w is None else replace(node, numpy_helper.to_array(w), inits)
        if replacement is None:
            new_nodes.append(node)
            continue
        new_nodes += replacement[0]
        added += replacement[1]
        count += 1
    _replace_nodes(graph, new_nodes, added)
    return model, count


def _attrs(node: onnx.NodeProto) -> dict:
    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def _axis_taps(kernel: int, stride: int, pad: int, residue: int) -> tuple[list[tuple[int, int]], int]:
    """For outputs o = stride * j + residue along one axis: (tap k, input offset) pairs with y[j] += w[k] x[j + off].

    ConvTranspose maps input i and tap k to output o = stride * i - pad + k, so i = j + (residue + pad - k) / stride
    for the taps k that make that an integer. Returns the pairs and the smallest offset.
    """
    taps = [(k, (residue + pad - k) // stride) for k in range(kernel) if (residue + pad - k) % stride == 0]
    return taps, min(off for _, off in taps)


def _decomposable(node: onnx.NodeProto, weight: np.ndarray) -> bool:
    """Handled case: group 1, no dilation, each axis giving exactly stride x the input length, non-negative pads."""
    a = _attrs(node)
    nd = weight.ndim - 2
    strides = a.get("strides", [1] * nd)
    pads = a.get("pads", [0] * 2 * nd)
    out_pad = a.get("output_padding", [0] * nd)
    if a.get("group", 1) != 1 or any(d != 1 for d in a.get("dilations", [1] * nd)) or "output_shape" in a:
        return False
    if a.get("auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET") or pads[:nd] != pads[nd:]:
        return False
    if nd < 2 or strides[-1] != strides[-2]:  # DepthToSpace interleaves the last two axes with one block size
        return False
    for k, s, p, op in zip(weight.shape[2:], strides, pads[:nd], out_pad):
        # Output length s * (n - 1) - 2p + k + op must be s * n, so every parity has n outputs.
        if s < 2 or k - 2 * p + op != s:
            return False
        for r in range(s):
            taps, lo = _axis_taps(k, s, p, r)
            if not taps or lo > 0:  # a positive smallest offset would need a negative pad
                return False
    return True


def _subpixel_nodes(node: onnx.NodeProto, weight: np.ndarray, bias: str | None, prefix: str) -> tuple[list, list]:
    """Nodes and initialisers that compute ``node`` (a decomposable ConvTranspose) from one ordinary Conv, whose
    kernel spans every parity's taps (zeros where a parity has none) and writes all the parities' channel blocks,
    and the interleave."""
    a = _attrs(node)
    nd = weight.ndim - 2
    strides, pads = a["strides"], a.get("pads", [0] * 2 * nd)
    cout = weight.shape[1]
    x, y = node.input[0], node.output[0]
    nodes, inits = [], []
    residue_list = list(itertools.product(*(range(s) for s in strides)))
    taps_of = {r: [_axis_taps(k, s, p, ri) for k, s, p, ri in zip(weight.shape[2:], strides, pads[:nd], r)]
               for r in residue_list}
    # A common window per axis: the union of every parity's input offsets.
    los = [min(taps_of[r][i][1] for r in residue_list) for i in range(nd)]
    his = [max(off for r in residue_list for _, off in taps_of[r][i][0]) for i in range(nd)]
    size = [hi - lo + 1 for lo, hi in zip(los, his)]
    blocks = []
    for residues in residue_list:
        axes = [(taps, lo) for (taps, _), lo in zip(taps_of[residues], los)]
        sub = np.zeros((cout, weight.shape[0], *size), dtype=weight.dtype)  # Conv layout [Cout, Cin, t...]
        for combo in itertools.product(*(taps for taps, _ in axes)):
            src = (slice(None), slice(None), *(k for k, _ in combo))
            dst = (slice(None), slice(None), *(off - lo for (_, off), (_, lo) in zip(combo, axes)))
            sub[dst] = weight[src].T  # ConvTranspose stores [Cin, Cout], Conv wants [Cout, Cin]
        blocks.append(sub)
    begin = [-lo for lo in los]
    end = [t - 1 - b for t, b in zip(size, begin)]  # keeps each parity's output at the input length
    # Interleave [N, prod(s) * Cout, *n] into [N, Cout, *(s * n)]. The last two axes go through DepthToSpace, which
    # onnxruntime runs ~2x faster than the equivalent element-wise 8-D Transpose; the leading axes (D of a 3-D
    # volume) through a Transpose whose innermost H x W block stays contiguous, i.e. a strided block copy.
    #   [N, s_1..s_L, sh*sw, C, n_1..n_L, H, W] -> [N, C, n_1, s_1, .., n_L, s_L, sh*sw, H, W]
    #   -> [-1, sh*sw, H, W] -> DepthToSpace -> [N, C, s*n ...]
    lead = nd - 2
    p = lambda n: f"{prefix}_{n}"  # noqa: E731
    const = lambda n, v: inits.append(numpy_helper.from_array(np.asarray(v, dtype=np.int64), p(n)))  # noqa: E731
    const("mid", [*strides[:lead], strides[-2] * strides[-1], cout])
    const("cout", [cout])
    const("strides", strides)
    const("block", [-1, strides[-2] * strides[-1]])
    for n, v in (("zero", 0), ("one", 1), ("two", 2), ("hw", 2 + lead), ("end", 2 + nd)):
        const(n, [v])
    perm = [0, lead + 2] + [v for i in range(lead) for v in (lead + 3 + i, 1 + i)] + [lead + 1, nd + 2 + lead - 1, nd + 2 + lead]
    inits.append(numpy_helper.from_array(np.concatenate(blocks, axis=0), p("w")))
    inputs = [x, p("w")]
    if bias:  # the ConvTranspose bias, once per parity block
        nodes.append(helper.make_node("Tile", [bias, p("parities")], [p("bias")], name=p("bias")))
        const("parities", [len(residue_list)])
        inputs.append(p("bias"))
    nodes.append(helper.make_node("Conv", inputs, [p("cat")], name=p("cat"), kernel_shape=size, pads=begin + end))
    nodes += [
        helper.make_node("Shape", [x], [p("shape")]),
        helper.make_node("Slice", [p("shape"), p("zero"), p("one")], [p("n")]),
        helper.make_node("Slice", [p("shape"), p("two"), p("end")], [p("sp")]),
        helper.make_node("Slice", [p("shape"), p("hw"), p("end")], [p("hw_in")]),
        helper.make_node("Mul", [p("sp"), p("strides")], [p("sp_out")]),
        helper.make_node("Concat", [p("n"), p("mid"), p("sp")], [p("shape_mid")], axis=0),
        helper.make_node("Concat", [p("block"), p("hw_in")], [p("shape_block")], axis=0),
        helper.make_node("Concat", [p("n"), p("cout"), p("sp_out")], [p("shape_out")], axis=0),
        helper.make_node("Reshape", [p("cat"), p("shape_mid")], [p("mid_t")]),
        helper.make_node("Transpose", [p("mid_t")], [p("lead_done")], perm=perm),
        helper.make_node("Reshape", [p("lead_done"), p("shape_block")], [p("blocks")]),
        helper.make_node("DepthToSpace", [p("blocks")], [p("d2s")], blocksize=strides[-1], mode="DCR"),
        helper.make_node("Reshape", [p("d2s"), p("shape_out")], [y]),
    ]
    for n in nodes:  # named after their outputs, so a profile attributes them to the layer they came from
        n.name = n.name or n.output[0]
    return nodes, inits


SUBPIXEL_MARK = "_subpixel"  # in the names of every node a sub-pixel rewrite writes


def fold_batchnorm_into_conv_transpose(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    """Fold an inference BatchNormalization that is a ConvTranspose's only consumer into its weight and bias.

    onnxruntime folds BatchNormalization into a preceding Conv by itself but not into a ConvTranspose; once the
    ConvTranspose is rewritten as sub-pixel Convs the BatchNormalization sits behind the interleave, where it is one
    more pass over the up-sampled volume (and, in an int8 graph, a float op between two quantised ones).
    """
    graph = model.graph
    inits = {t.name: t for t in graph.initializer}
    consumers: dict[str, list] = {}
    for n in graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    outputs = {o.name for o in graph.output}
    drop, added, count = set(), [], 0
    for node in graph.node:
        if node.op_type != "ConvTranspose" or len(node.input) < 2 or node.input[1] not in inits:
            continue
        users = consumers.get(node.output[0], [])
        if len(users) != 1 or users[0].op_type != "BatchNormalization" or node.output[0] in outputs:
            continue
        bn = users[0]
        a = _attrs(bn)
        if a.get("training_mode", 0) or len(bn.output) > 1 or not all(i in inits for i in bn.input[1:5]):
            continue
        if _attrs(node).get("group", 1) != 1 or (len(node.input) > 2 and node.input[2] and node.input[2] not in inits):
            continue
        gamma, beta, mean, var = (numpy_helper.to_array(inits[i]).astype(np.float64) for i in bn.input[1:5])
        scale = gamma / np.sqrt(var + a.get("epsilon", 1e-5))
        w = numpy_helper.to_array(inits[node.input[1]])
        b = numpy_helper.to_array(inits[node.input[2]]) if len(node.input) > 2 and node.input[2] else np.zeros(w.shape[1])
        shape = (1, -1) + (1,) * (w.ndim - 2)
        prefix = node.name or node.output[0]
        added += [numpy_helper.from_array((w * scale.reshape(shape)).astype(w.dtype), f"{prefix}_bn_w"),
                  numpy_helper.from_array(((b - mean) * scale + beta).astype(w.dtype), f"{prefix}_bn_b")]
        del node.input[1:]
        node.input.extend([f"{prefix}_bn_w", f"{prefix}_bn_b"])
        node.output[0] = bn.output[0]
        drop.add(id(bn))
        count += 1
    _replace_nodes(graph, [n for n in graph.node if id(n) not in drop], added)
    return model, count


def rewrite_conv_transpose(model: onnx.ModelProto, min_rank: int = 3) -> tuple[onnx.ModelProto, int]:
    """Replace every decomposable ConvTranspose with >= ``min_rank`` spatial axes; returns (model, count).

    2-D ConvTranspose is left alone by default: onnxruntime runs it well enough (a few ms here).
    """
    def replace(node: onnx.NodeProto, weight: np.ndarray, inits: dict) -> Replacement | None:
        if weight.ndim - 2 < min_rank or not _decomposable(node, weight):
            return None
        bias = node.input[2] if len(node.input) > 2 and node.input[2] else None
        return _subpixel_nodes(node, weight, bias, f"{node.name or node.output[0]}{SUBPIXEL_MARK}")

    return _rewrite_each(model, "ConvTranspose", replace)


# Name suffix of the tap convolutions written by ``rewrite_narrow_conv3d``: their outputs are partial sums, not
# activations, so ``rresm_infer.tools.quantize`` keeps them float like the narrow convolution they replace.
NARROW_TAPS_SUFFIX = "_narrow_taps"
_END = np.iinfo(np.int64).max


def _narrow_decomposable(node: onnx.NodeProto, weight: np.ndarray, max_out_channels: int) -> bool:
    """3-D Conv, group 1, stride 1, no dilation, explicit pads, fewer than ``max_out_channels`` outputs, kd * kh > 1."""
    a = _attrs(node)
    if weight.ndim != 5 or weight.shape[0] >= max_out_channels or weight.shape[2] * weight.shape[3] < 2:
        return False
    if a.get("group", 1) != 1 or a.get("auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET"):
        return False
    return all(v == 1 for v in a.get("strides", [1] * 3)) and all(v == 1 for v in a.get("dilations", [1] * 3))


def _narrow_nodes(node: onnx.NodeProto, weight: np.ndarray, bias: np.ndarray | None, prefix: str) -> tuple[list, list]:
    """Nodes and initialisers computing ``node`` as one (1, 1, kw) Conv with a Cout-block per (kd, kh) tap + shifted Sum.

    y[d, h] = sum_{a, b} u_ab[d + a, h + b] with u_ab = conv_(1,1,kw)(x, w[:, :, a, b]) on x padded like the original
    (the D and H pads go to the tap conv, which then writes Dp x Hp positions); the Slices pick each tap's shifted window.
    """
    cout, _, kd, kh, kw = weight.shape
    pads = _attrs(node).get("pads", [0] * 6)
    taps = [(i, j) for i in range(kd) for j in range(kh)]
    w2 = np.concatenate([weight[:, :, i:i + 1, j:j + 1, :] for i, j in taps], axis=0)  # [kd*kh*Cout, Cin, 1, 1, kw]
    inits = [numpy_helper.from_array(w2, f"{prefix}_w")]
    u = f"{prefix}{NARROW_TAPS_SUFFIX}"
    nodes = [helper.make_node("Conv", [node.input[0], f"{prefix}_w"], [u], name=u, kernel_shape=[1, 1, kw], pads=pads,
                              strides=[1, 1, 1], dilations=[1, 1, 1], group=1)]
    parts = []
    for t, (i, j) in enumerate(taps):
        name = f"{prefix}_tap{i}{j}"
        const = lambda n, v: inits.append(numpy_helper.from_array(np.asarray(v, dtype=np.int64), f"{name}_{n}"))  # noqa: E731
        const("starts", [t * cout, i, j])
        const("ends", [(t + 1) * cout, i - (kd - 1) if i < kd - 1 else _END, j - (kh - 1) if j < kh - 1 else _END])
        const("axes", [1, 2, 3])
        nodes.append(helper.make_node("Slice", [u, f"{name}_starts", f"{name}_ends", f"{name}_axes"], [name], name=name))
        parts.append(name)
    if bias is not None:
        inits.append(numpy_helper.from_array(bias.reshape(1, cout, 1, 1, 1), f"{prefix}_bias"))
        parts.append(f"{prefix}_bias")
    nodes.append(helper.make_node("Sum", parts, [node.output[0]], name=f"{prefix}_sum"))
    return nodes, inits


def rewrite_narrow_conv3d(model: onnx.ModelProto, max_out_channels: int = 8) -> tuple[onnx.ModelProto, int]:
    """Replace every 3-D Conv with fewer than ``max_out_channels`` outputs by tap convolutions; returns (model, count).

    Why: onnxruntime's CPU 3-D Conv is an im2col (K = Cin * kd * kh * kw) plus a GEMM; with one output channel the
    GEMM is a thin matrix-vector product and the 27x im2col is nearly all of the time (the regression head's 16 -> 1
    conv ran at ~7 GFLOP/s beside ~50-90 for the 16-output convs). A (1, 1, kw) Conv writing one Cout block per
    (kd, kh) tap needs a 3x im2col and a GEMM with kd*kh*Cout rows; the Slices and one Sum on Cout-channel maps are
    cheap when Cout is small. Same products, summed in another order (float rounding only).
    """
    def replace(node: onnx.NodeProto, weight: np.ndarray, inits: dict) -> Replacement | None:
        if not _narrow_decomposable(node, weight, max_out_channels):
            return None
        b = inits.get(node.input[2]) if len(node.input) > 2 and node.input[2] else None
        if len(node.input) > 2 and node.input[2] and b is None:  # a computed bias: leave the node alone
            return None
        bias = None if b is None else numpy_helper.to_array(b)
        return _narrow_nodes(node, weight, bias, node.name or node.output[0])

    return _rewrite_each(model, "Conv", replace)


# Name suffixes of the nodes written by ``rewrite_conv3d_depth_concat`` (``rresm_infer.tools.quantize`` quantises the Slices
# and the Concat, so the stacking runs on uint8, and leaves the Pad float).
DEPTH_PAD_SUFFIX, DEPTH_TAP_SUFFIX, DEPTH_CONCAT_SUFFIX = "_depth_pad", "_depth_tap", "_depth_concat"


def rewrite_conv3d_depth_concat(model: onnx.ModelProto, max_in_channels: int = 16) -> tuple[onnx.ModelProto, int]:
    """Rewrite 3-D Convs with <= ``max_in_channels`` inputs as a depth-tap Concat and a (1, kh, kw) Conv.

    y = conv_(kd,kh,kw)(x) = conv_(1,kh,kw)(concat_c(x_pad[d + 0], ..., x_pad[d + kd - 1])): the kd depth-shifted
    copies of the D-padded input stacked on channels, the weight's depth taps moved to its input channels.

    For the int8 graph, not the float one: onnxruntime's QLinearConv (MLAS's indirect symmetric kernel on VNNI)
    walks one pointer per kernel tap and output voxel; with 8 or 16 input channels each pointer feeds only 2-4 VNNI
    dot products and the 27-tap 3-D convs on the full-resolution cost volume (16 -> 16 regression head, 8 -> 16
    first aggregation conv) ran at a fraction of the deeper ones' rate, slower than their float version. Stacking
    the depth taps gives 9 pointers of 3x the channels. In float (im2col + SGEMM) it only adds the copies.
    Only stride 1 and no dilation along D; group 1.
    """
    def replace(node: onnx.NodeProto, weight: np.ndarray, inits: dict) -> Replacement | None:
        a = _attrs(node)
        if (weight.ndim != 5 or weight.shape[1] > max_in_channels or weight.shape[2] < 2
                or a.get("group", 1) != 1 or a.get("auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET")
                or a.get("strides", [1] * 3)[0] != 1 or a.get("dilations", [1] * 3)[0] != 1):
            return None
        return _depth_concat_nodes(node, weight, a)

    return _rewrite_each(model, "Conv", replace)


def _depth_concat_nodes(node: onnx.NodeProto, weight: np.ndarray, a: dict) -> Replacement:
    """Pad along D (if padded), kd depth-shifted Slices, their Concat on channels and the (1, kh, kw) Conv."""
    new_nodes: list[onnx.NodeProto] = []
    added: list[onnx.TensorProto] = []
    cout, cin, kd, kh, kw = weight.shape
    pads = a.get("pads", [0] * 6)
    prefix = node.name or node.output[0]

    def c(n: str, v: list[int]) -> str:
        added.append(numpy_helper.from_array(np.asarray(v, dtype=np.int64), f"{prefix}_{n}"))
        return f"{prefix}_{n}"

    x = node.input[0]
    if pads[0] or pads[3]:
        xp = f"{prefix}{DEPTH_PAD_SUFFIX}"
        new_nodes.append(helper.make_node("Pad", [x, c("depth_pads", [0, 0, pads[0], 0, 0, 0, 0, pads[3], 0, 0])], [xp],
                                          name=xp, mode="constant"))
        x = xp
    taps, axis = [], c("tap_axis", [2])
    for i in range(kd):
        t = f"{prefix}{DEPTH_TAP_SUFFIX}{i}"
        end = i - (kd - 1) if i < kd - 1 else _END
        inputs = [x, c(f"tap{i}_start", [i]), c(f"tap{i}_end", [end]), axis]
        new_nodes.append(helper.make_node("Slice", inputs, [t], name=t))
        taps.append(t)
    cat = f"{prefix}{DEPTH_CONCAT_SUFFIX}"
    new_nodes.append(helper.make_node("Concat", taps, [cat], name=cat, axis=1))
    w2 = np.concatenate([weight[:, :, i:i + 1] for i in range(kd)], axis=1)  # [Cout, kd * Cin, 1, kh, kw]
    added.append(numpy_helper.from_array(w2, f"{prefix}_depth_w"))
    new_nodes.append(helper.make_node("Conv", [cat, f"{prefix}_depth_w", *node.input[2:]], list(node.output),
                                      name=node.name, kernel_shape=[1, kh, kw],
                                      pads=[0, pads[1], pads[2], 0, pads[4], pads[5]],
                                      strides=[1, *a.get("strides", [1] * 3)[1:]],
                                      dilations=[1, *a.get("dilations", [1] * 3)[1:]]))
    return new_nodes, added


REWRITES_KEY = "graph_rewrites"  # metadata: "name:count,..." summed over every run the graph went through


def rewrites_of(model: onnx.ModelProto) -> dict[str, int]:
    """The rewrite counts recorded in ``model``'s metadata (empty for a graph no rewrite has touched)."""
    value = next((e.value for e in model.metadata_props if e.key == REWRITES_KEY), "")
    return {k: int(v) for k, v in (item.split(":") for item in value.split(",") if item)}


def optimize_model(model: onnx.ModelProto) -> tuple[onnx.ModelProto, dict[str, int]]:
    """All rewrites, in order; returns the model and the number of nodes each rewrite replaced in this run.

    The model's ``graph_rewrites`` metadata adds this run's counts to those it already carried, so a graph rewritten
    at export and again by hand still says what was done to it.
    """
    counts = {}
    model, counts["conv_transpose_batchnorm_folded"] = fold_batchnorm_into_conv_transpose(model)
    model, counts["conv_transpose_subpixel"] = rewrite_conv_transpose(model)
    model, counts["narrow_conv3d_taps"] = rewrite_narrow_conv3d(model)
    total = rewrites_of(model)
    for k, v in counts.items():
        total[k] = total.get(k, 0) + v
    for entry in [e for e in model.metadata_props if e.key == REWRITES_KEY]:
        model.metadata_props.remove(entry)
    model.metadata_props.append(onnx.StringStringEntryProto(
        key=REWRITES_KEY, value=",".join(f"{k}:{v}" for k, v in total.items())))
    return model, counts


def optimize_file(src: str | Path, dst: str | Path) -> int:
    """Rewrite ``src`` into ``dst`` (metadata kept, ``graph_rewrites`` updated); returns the number of nodes rewritten
    in this run."""
    model, counts = optimize_model(onnx.load(str(src)))
    onnx.checker.check_model(model)
    onnx.save(model, str(dst))
    return sum(counts.values())


def max_difference(a: str | Path, b: str | Path, height: int, width: int, seed: int = 0) -> float:
    """max |disparity(a) - disparity(b)| in px on one random pair, both on onnxruntime's CPU provider."""
    import onnxruntime as ort

    rng = np.random.default_rng(seed)
    feeds = {k: rng.random((1, 3, height, width), dtype=np.float32) for k in ("left", "right")}
    outs = [ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).run(None, feeds)[0] for p in (a, b)]
    return float(np.abs(outs[0] - outs[1]).max())


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src")
    p.add_argument("dst")
    p.add_argument("--verify", metavar="HxW", help="compare both graphs on a random pair of this size")
    args = p.parse_args(argv)
    count = optimize_file(args.src, args.dst)
    recorded = rewrites_of(onnx.load(args.dst, load_external_data=False))
    print(f"wrote {args.dst}: {count} nodes rewritten in this run; graph_rewrites now {recorded}")
    if args.verify:
        h, w = (int(v) for v in args.verify.lower().split("x"))
        print(f"max |disparity difference| at {h}x{w}: {max_difference(args.src, args.dst, h, w):.2e} px")


if __name__ == "__main__":
    main()
